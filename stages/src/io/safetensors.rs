//! Typed accessors for the golden safetensors files the stages' and the end-to-end tests read: f64
//! views of F32 / F64 tensors, I64, BOOL / U8 masks, scalars, with errors ([`TensorError`]) that
//! name the file and the tensor. Parsing and validation (header, offsets, byte counts against shape x
//! dtype) are `ott3r_nn::safetensors`', the one reader of the project.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub use ott3r_nn::safetensors::Dtype;
use ott3r_nn::safetensors::{RawTensor, SafetensorsError};

/// Why a file or one of its tensors cannot be read as asked.
#[derive(Debug, thiserror::Error)]
pub enum TensorError {
    /// The file cannot be read or parsed.
    #[error(transparent)]
    File(#[from] SafetensorsError),
    #[error("{}: no tensor '{name}'", path.display())]
    Missing { path: PathBuf, name: String },
    #[error("{}: tensor '{name}' is {dtype:?}, expected one of {want:?}", path.display())]
    Dtype {
        path: PathBuf,
        name: String,
        dtype: Dtype,
        want: Vec<Dtype>,
    },
    #[error("{}: tensor '{name}' has {len} elements, expected a scalar", path.display())]
    NotScalar {
        path: PathBuf,
        name: String,
        len: usize,
    },
}

/// A parsed file.
#[derive(Debug)]
pub struct SafeTensors(ott3r_nn::safetensors::SafeTensors);

impl SafeTensors {
    /// Reads and validates the file: every tensor's byte range lies inside the data block and
    /// matches `product(shape) * dtype size`, so the accessors cannot read out of bounds.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, TensorError> {
        Ok(Self(ott3r_nn::safetensors::SafeTensors::read(path)?))
    }

    /// Parses an in-memory file; `path` is only used in error messages.
    pub fn from_bytes(path: PathBuf, bytes: Vec<u8>) -> Result<Self, TensorError> {
        Ok(Self(ott3r_nn::safetensors::SafeTensors::parse(
            bytes, path,
        )?))
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        self.0.tensors.keys().map(String::as_str).collect()
    }

    /// The `__metadata__` map (values that are not strings are kept as JSON text).
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.0.metadata
    }

    fn entry(&self, name: &str) -> Result<&RawTensor, TensorError> {
        self.0
            .tensors
            .get(name)
            .ok_or_else(|| TensorError::Missing {
                path: self.0.path.clone(),
                name: name.to_string(),
            })
    }

    /// Shape of a tensor (empty for a 0-d scalar).
    pub fn shape(&self, name: &str) -> Result<Vec<usize>, TensorError> {
        Ok(self.entry(name)?.shape.clone())
    }

    /// Element type of a tensor.
    pub fn dtype(&self, name: &str) -> Result<Dtype, TensorError> {
        Ok(self.entry(name)?.dtype)
    }

    /// The tensor, if its dtype is one of `want`.
    fn typed(&self, name: &str, want: &[Dtype]) -> Result<&RawTensor, TensorError> {
        let t = self.entry(name)?;
        if want.contains(&t.dtype) {
            Ok(t)
        } else {
            Err(TensorError::Dtype {
                path: self.0.path.clone(),
                name: name.to_string(),
                dtype: t.dtype,
                want: want.to_vec(),
            })
        }
    }

    /// Floating-point tensor as f64, row-major; F32 is widened exactly.
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>, TensorError> {
        Ok(self.typed(name, &[Dtype::F32, Dtype::F64])?.to_f64())
    }

    /// A 0-d (or one-element) floating-point tensor.
    pub fn scalar(&self, name: &str) -> Result<f64, TensorError> {
        let v = self.f64s(name)?;
        match v.as_slice() {
            [x] => Ok(*x),
            _ => Err(TensorError::NotScalar {
                path: self.0.path.clone(),
                name: name.to_string(),
                len: v.len(),
            }),
        }
    }

    /// I64 tensor, row-major.
    pub fn i64s(&self, name: &str) -> Result<Vec<i64>, TensorError> {
        let b = self.typed(name, &[Dtype::I64])?.bytes();
        Ok(b.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// BOOL (or U8) tensor, row-major; any non-zero byte is true.
    pub fn bools(&self, name: &str) -> Result<Vec<bool>, TensorError> {
        Ok(self.u8s(name)?.into_iter().map(|x| x != 0).collect())
    }

    /// U8 (or BOOL) tensor, row-major.
    pub fn u8s(&self, name: &str) -> Result<Vec<u8>, TensorError> {
        Ok(self
            .typed(name, &[Dtype::Bool, Dtype::U8])?
            .bytes()
            .to_vec())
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
        let e = st.i64s("a").unwrap_err().to_string();
        assert!(e.contains("tiny.safetensors") && e.contains("'a'"), "{e}");
        let e = st.f64s("nope").unwrap_err().to_string();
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
        let e = SafeTensors::from_bytes("x.st".into(), bytes)
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.st") && e.contains("`a`"), "{e}");
        let e = SafeTensors::from_bytes("y.st".into(), vec![255, 0, 0, 0, 0, 0, 0, 0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("y.st"), "{e}");
        assert!(SafeTensors::from_bytes("z.st".into(), vec![1, 2]).is_err());
        // A shape whose byte count overflows must not wrap around to the stored bytes.
        let header =
            r#"{"a":{"dtype":"F64","shape":[4611686018427387904,4],"data_offsets":[0,0]}}"#;
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        let e = SafeTensors::from_bytes("w.st".into(), bytes)
            .unwrap_err()
            .to_string();
        assert!(e.contains("w.st") && e.contains("overflows"), "{e}");
    }
}
