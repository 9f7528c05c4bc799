//! A minimal safetensors reader, written by hand so the golden tests need no extra crate.
//!
//! Layout: an 8-byte little-endian header length `n`, then `n` bytes of JSON
//! `{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {..}}`, then the raw
//! little-endian tensor bytes; offsets are relative to the start of that data block.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Element types this reader understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F64,
    I64,
    Bool,
    U8,
}

impl Dtype {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "F32" => Dtype::F32,
            "F64" => Dtype::F64,
            "I64" => Dtype::I64,
            "BOOL" => Dtype::Bool,
            "U8" => Dtype::U8,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::Bool | Dtype::U8 => 1,
        }
    }
}

#[derive(Debug, Clone)]
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    begin: usize,
    end: usize,
}

/// A whole safetensors file held in memory (golden files are small).
#[derive(Debug, Clone)]
pub struct SafeTensors {
    path: PathBuf,
    data: Vec<u8>,
    entries: BTreeMap<String, Entry>,
    metadata: BTreeMap<String, String>,
}

impl SafeTensors {
    /// Reads and validates the file: every tensor's byte range must lie inside the data block
    /// and match `product(shape) * dtype size`, so later accessors cannot read out of bounds.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, String> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::from_bytes(path, bytes)
    }

    /// Parses an in-memory file; `path` is only used in error messages.
    pub fn from_bytes(path: PathBuf, bytes: Vec<u8>) -> Result<Self, String> {
        let p = path.display().to_string();
        if bytes.len() < 8 {
            return Err(format!("{p}: file shorter than the 8-byte header length"));
        }
        let mut len8 = [0u8; 8];
        len8.copy_from_slice(&bytes[..8]);
        let n = usize::try_from(u64::from_le_bytes(len8))
            .map_err(|_| format!("{p}: header length does not fit in memory"))?;
        let header_end = 8usize
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| format!("{p}: header length {n} exceeds the file size"))?;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..header_end])
            .map_err(|e| format!("{p}: header is not JSON: {e}"))?;
        let obj = header
            .as_object()
            .ok_or_else(|| format!("{p}: header is not a JSON object"))?;
        let data_len = bytes.len() - header_end;
        let mut entries = BTreeMap::new();
        let mut metadata = BTreeMap::new();
        for (name, v) in obj {
            if name == "__metadata__" {
                if let Some(m) = v.as_object() {
                    for (k, val) in m {
                        let s = val
                            .as_str()
                            .map(str::to_owned)
                            .unwrap_or_else(|| val.to_string());
                        metadata.insert(k.clone(), s);
                    }
                }
                continue;
            }
            let bad = |what: &str| format!("{p}: tensor '{name}': {what}");
            let dtype_s = v
                .get("dtype")
                .and_then(|d| d.as_str())
                .ok_or_else(|| bad("missing dtype"))?;
            let dtype = Dtype::parse(dtype_s)
                .ok_or_else(|| bad(&format!("unsupported dtype {dtype_s}")))?;
            let shape = v
                .get("shape")
                .and_then(|s| s.as_array())
                .ok_or_else(|| bad("missing shape"))?
                .iter()
                .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| bad("shape is not a list of non-negative integers"))?;
            let offs = v
                .get("data_offsets")
                .and_then(|s| s.as_array())
                .filter(|a| a.len() == 2)
                .ok_or_else(|| bad("missing data_offsets [begin, end]"))?;
            let off = |i: usize| offs[i].as_u64().and_then(|x| usize::try_from(x).ok());
            let (begin, end) = match (off(0), off(1)) {
                (Some(b), Some(e)) => (b, e),
                _ => return Err(bad("data_offsets are not non-negative integers")),
            };
            let count = shape
                .iter()
                .try_fold(1usize, |a, &d| a.checked_mul(d))
                .ok_or_else(|| bad("shape overflows"))?;
            let want = count
                .checked_mul(dtype.size())
                .ok_or_else(|| bad("size overflows"))?;
            if begin > end || end > data_len || end - begin != want {
                return Err(bad(&format!(
                    "data_offsets [{begin}, {end}] do not fit shape {shape:?} {dtype_s} in a \
                     {data_len}-byte data block"
                )));
            }
            entries.insert(
                name.clone(),
                Entry {
                    dtype,
                    shape,
                    begin: header_end + begin,
                    end: header_end + end,
                },
            );
        }
        Ok(SafeTensors {
            path,
            data: bytes,
            entries,
            metadata,
        })
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.entries.keys().map(String::as_str).collect()
    }

    /// The `__metadata__` map (values that are not strings are kept as JSON text).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    fn entry(&self, name: &str) -> Result<&Entry, String> {
        self.entries
            .get(name)
            .ok_or_else(|| format!("{}: no tensor '{name}'", self.path.display()))
    }

    /// Shape of a tensor (empty for a 0-d scalar).
    pub fn shape(&self, name: &str) -> Result<Vec<usize>, String> {
        Ok(self.entry(name)?.shape.clone())
    }

    /// Element type of a tensor.
    pub fn dtype(&self, name: &str) -> Result<Dtype, String> {
        Ok(self.entry(name)?.dtype)
    }

    fn raw(&self, name: &str) -> Result<(&Entry, &[u8]), String> {
        let e = self.entry(name)?;
        Ok((e, &self.data[e.begin..e.end]))
    }

    fn wrong(&self, name: &str, e: &Entry, want: &str) -> String {
        format!(
            "{}: tensor '{name}' is {:?}, expected {want}",
            self.path.display(),
            e.dtype
        )
    }

    /// Floating-point tensor as f64, row-major; F32 is widened exactly.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, String> {
        let (e, b) = self.raw(name)?;
        match e.dtype {
            Dtype::F32 => Ok(b
                .chunks_exact(4)
                .map(|c| f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])))
                .collect()),
            Dtype::F64 => Ok(b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()),
            _ => Err(self.wrong(name, e, "F32 or F64")),
        }
    }

    /// A 0-d (or one-element) floating-point tensor.
    pub fn scalar(&self, name: &str) -> Result<f64, String> {
        let v = self.f64s(name)?;
        match v.as_slice() {
            [x] => Ok(*x),
            _ => Err(format!(
                "{}: tensor '{name}' has {} elements, expected a scalar",
                self.path.display(),
                v.len()
            )),
        }
    }

    /// I64 tensor, row-major.
    pub fn i64s(&self, name: &str) -> Result<Vec<i64>, String> {
        let (e, b) = self.raw(name)?;
        match e.dtype {
            Dtype::I64 => Ok(b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                .collect()),
            _ => Err(self.wrong(name, e, "I64")),
        }
    }

    /// BOOL (or U8) tensor, row-major; any non-zero byte is true.
    pub fn bools(&self, name: &str) -> Result<Vec<bool>, String> {
        let (e, b) = self.raw(name)?;
        match e.dtype {
            Dtype::Bool | Dtype::U8 => Ok(b.iter().map(|&x| x != 0).collect()),
            _ => Err(self.wrong(name, e, "BOOL or U8")),
        }
    }

    /// U8 (or BOOL) tensor, row-major.
    pub fn u8s(&self, name: &str) -> Result<Vec<u8>, String> {
        let (e, b) = self.raw(name)?;
        match e.dtype {
            Dtype::Bool | Dtype::U8 => Ok(b.to_vec()),
            _ => Err(self.wrong(name, e, "U8 or BOOL")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Builds a file by hand so the reader is tested against the format, not against itself.
    fn write_file(path: &Path) {
        let mut data = Vec::new();
        for x in [1.5f32, -2.0, 3.25] {
            data.extend_from_slice(&x.to_le_bytes());
        }
        let f64_begin = data.len();
        for x in [0.1f64, 2e300] {
            data.extend_from_slice(&x.to_le_bytes());
        }
        let i_begin = data.len();
        for x in [-7i64, 1 << 40] {
            data.extend_from_slice(&x.to_le_bytes());
        }
        let b_begin = data.len();
        data.extend_from_slice(&[1, 0, 1, 1]);
        let s_begin = data.len();
        data.extend_from_slice(&42.0f64.to_le_bytes());
        let end = data.len();
        let header = format!(
            r#"{{"__metadata__":{{"info":"tiny"}},"a":{{"dtype":"F32","shape":[3],"data_offsets":[0,{f64_begin}]}},"b":{{"dtype":"F64","shape":[2,1],"data_offsets":[{f64_begin},{i_begin}]}},"i":{{"dtype":"I64","shape":[2],"data_offsets":[{i_begin},{b_begin}]}},"m":{{"dtype":"BOOL","shape":[2,2],"data_offsets":[{b_begin},{s_begin}]}},"s":{{"dtype":"F64","shape":[],"data_offsets":[{s_begin},{end}]}}}}"#
        );
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&data);
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn reads_hand_written_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tiny.safetensors");
        write_file(&path);
        let st = SafeTensors::open(&path).unwrap();
        assert_eq!(st.names(), vec!["a", "b", "i", "m", "s"]);
        assert_eq!(st.metadata().get("info").map(String::as_str), Some("tiny"));
        assert_eq!(st.f64s("a").unwrap(), vec![1.5, -2.0, 3.25]);
        assert_eq!(st.shape("b").unwrap(), vec![2, 1]);
        assert_eq!(st.f64s("b").unwrap(), vec![0.1, 2e300]);
        assert_eq!(st.i64s("i").unwrap(), vec![-7, 1 << 40]);
        assert_eq!(st.bools("m").unwrap(), vec![true, false, true, true]);
        assert_eq!(st.shape("s").unwrap(), Vec::<usize>::new());
        assert_eq!(st.scalar("s").unwrap(), 42.0);
        // Errors name the file and the tensor.
        let e = st.i64s("a").unwrap_err();
        assert!(e.contains("tiny.safetensors") && e.contains("'a'"), "{e}");
        let e = st.f64s("nope").unwrap_err();
        assert!(
            e.contains("tiny.safetensors") && e.contains("'nope'"),
            "{e}"
        );
    }

    #[test]
    fn rejects_bad_offsets_and_truncation() {
        let header = r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,16]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&[0u8; 16]);
        let e = SafeTensors::from_bytes("x.st".into(), bytes).unwrap_err();
        assert!(e.contains("x.st") && e.contains("'a'"), "{e}");
        let e = SafeTensors::from_bytes("y.st".into(), vec![255, 0, 0, 0, 0, 0, 0, 0]).unwrap_err();
        assert!(e.contains("y.st"), "{e}");
        assert!(SafeTensors::from_bytes("z.st".into(), vec![1, 2]).is_err());
    }
}
