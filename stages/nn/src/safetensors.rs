//! Safetensors files: the `safetensors` crate (the format's reference implementation) parses and
//! validates the header over the file's bytes, mapped or in memory, and serialises what is
//! written; this module keeps the bytes where they are (one shared mapping or buffer, no copy
//! per tensor), decodes the dtypes the model needs (F32, F16, BF16, F64 to `f32`/`f64`; I64/I32
//! kept as integers) and says what is wrong with a refused file in words that name the tensor.
//!
//! Format: an 8-byte little-endian `u64` header length `n`, then `n` bytes of JSON
//! `{name: {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, "__metadata__": {..}}`,
//! then the raw little-endian tensor bytes; offsets are relative to the end of the header. The
//! crate takes the format's strict form: the tensors' bytes follow one another from the start
//! of the data section to the end of the file, and `__metadata__` maps strings to strings.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ::safetensors::tensor::{SafeTensors as Format, TensorInfo, View};
use ::safetensors::SafeTensorError;
use thiserror::Error;

/// Why a safetensors file could not be read or written.
#[derive(Debug, Error)]
pub enum SafetensorsError {
    #[error("cannot read safetensors file {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("corrupt or truncated safetensors file {path}: {reason}")]
    Corrupt { path: PathBuf, reason: String },
    #[error("safetensors file {path}: tensor `{name}` has unsupported dtype {dtype}")]
    UnsupportedDtype {
        path: PathBuf,
        name: String,
        dtype: String,
    },
    #[error("safetensors file {path}: no tensor named `{name}`")]
    Missing { path: PathBuf, name: String },
    /// Tensors that do not make a file (values that do not fill their shape, a header over the
    /// format's limit); `path` is where they were going.
    #[error("cannot write safetensors file {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: SafeTensorError,
    },
}

/// Element type of one stored tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    /// One byte per element, non-zero = true.
    Bool,
    U8,
}

impl Dtype {
    /// The crate's dtype, where it is one of ours.
    fn from_format(d: ::safetensors::Dtype) -> Option<Self> {
        use ::safetensors::Dtype as F;
        Some(match d {
            F::F32 => Self::F32,
            F::F16 => Self::F16,
            F::BF16 => Self::BF16,
            F::F64 => Self::F64,
            F::I64 => Self::I64,
            F::I32 => Self::I32,
            F::BOOL => Self::Bool,
            F::U8 => Self::U8,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 => 1,
            Self::F16 | Self::BF16 => 2,
            Self::F32 | Self::I32 => 4,
            Self::F64 | Self::I64 => 8,
        }
    }
}

/// Where a file's bytes are: read into memory, or mapped from the file.
#[derive(Debug)]
enum Backing {
    Owned(Vec<u8>),
    /// [`SafeTensors::read`]: the file's pages are loaded when a tensor is read and dropped
    /// again by [`RawTensor::release`], so loading a multi-GB checkpoint into parameters
    /// never holds the file and the parameters at once.
    Mapped(memmap2::Mmap),
}

impl Backing {
    fn bytes(&self) -> &[u8] {
        match self {
            Backing::Owned(v) => v,
            Backing::Mapped(m) => m,
        }
    }
}

/// One tensor of a file: shape, dtype and where its little-endian bytes are. The bytes stay
/// in the file's single shared buffer or mapping (no per-tensor copy).
#[derive(Debug, Clone)]
pub struct RawTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    data: Arc<Backing>,
    range: Range<usize>,
}

impl RawTensor {
    /// The raw little-endian bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.data.bytes()[self.range.clone()]
    }

    /// Tells the OS the tensor's pages of a mapped file are no longer needed, once its values
    /// were copied out: they leave this process's resident memory (and are read from the file
    /// again if the tensor is read again). A no-op for a file read into memory. Pages shared
    /// with a neighbouring tensor are dropped too and simply faulted in again.
    pub fn release(&self) {
        #[cfg(unix)]
        if let Backing::Mapped(m) = self.data.as_ref() {
            if !self.range.is_empty() {
                // SAFETY: the mapping is private and read-only, so MADV_DONTNEED discards no
                // data: a later read of these bytes faults the file's content in again. No
                // reference into the range outlives this call's caller's use of `bytes()`.
                let _ = unsafe {
                    m.unchecked_advise_range(
                        memmap2::UncheckedAdvice::DontNeed,
                        self.range.start,
                        self.range.len(),
                    )
                };
            }
        }
    }

    /// Decode to `f32` (F16/BF16/F64 are converted; integers are cast).
    pub fn to_f32(&self) -> Vec<f32> {
        let b = self.bytes();
        match self.dtype {
            Dtype::F32 => b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::F16 => b
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            Dtype::BF16 => b
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => self.to_f64().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// Decode to `f64`.
    pub fn to_f64(&self) -> Vec<f64> {
        let b = self.bytes();
        match self.dtype {
            Dtype::F64 => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            Dtype::I64 => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::I32 => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::Bool | Dtype::U8 => b.iter().map(|&x| f64::from(x)).collect(),
            _ => self.to_f32().into_iter().map(f64::from).collect(),
        }
    }

    /// Number of elements (product of the shape).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Why the crate refused `bytes`, in words that name the tensor where one is at fault (the
/// crate's own message where these do not find what it found).
fn refusal(bytes: &[u8], e: &SafeTensorError) -> String {
    let len = bytes.len();
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    match (e, n) {
        (SafeTensorError::HeaderTooSmall, _) | (_, None) => {
            format!("file is {len} bytes, shorter than the 8-byte header length")
        }
        (SafeTensorError::HeaderTooLarge | SafeTensorError::InvalidHeaderLength, Some(n)) => {
            if n.saturating_add(8) > len as u64 {
                format!("header length {n} exceeds the file size {len}")
            } else {
                format!("header length {n}: {e}")
            }
        }
        (SafeTensorError::InvalidHeader(u), _) => format!("header is not valid JSON: {u}"),
        (SafeTensorError::InvalidHeaderDeserialization(j), _) if j.is_data() => {
            format!("header does not describe tensors: {j}")
        }
        (SafeTensorError::InvalidHeaderDeserialization(j), _) => {
            format!("header is not valid JSON: {j}")
        }
        (_, Some(n)) => {
            // The crate read the header before it checked the layout: it lies in the file.
            let end = usize::try_from(n).ok().and_then(|n| n.checked_add(8));
            end.and_then(|end| layout_problem(bytes.get(8..end)?, len.checked_sub(end)?))
                .unwrap_or_else(|| e.to_string())
        }
    }
}

/// The first tensor, in the order of their data offsets (the crate's), whose bytes are not
/// where or as many as they must be, or the bytes left over after the last one; `None` when
/// the layout holds.
fn layout_problem(header: &[u8], body_len: usize) -> Option<String> {
    #[derive(serde::Deserialize)]
    struct Layout {
        #[serde(rename = "__metadata__")]
        _metadata: Option<serde::de::IgnoredAny>,
        #[serde(flatten)]
        tensors: BTreeMap<String, TensorInfo>,
    }
    let layout: Layout = serde_json::from_slice(header).ok()?;
    let mut tensors: Vec<(String, TensorInfo)> = layout.tensors.into_iter().collect();
    tensors.sort_by_key(|(_, t)| t.data_offsets);
    let mut end = 0;
    for (name, t) in &tensors {
        let (b, e) = t.data_offsets;
        let (shape, dtype) = (&t.shape, t.dtype);
        let bad = |what: String| Some(format!("tensor `{name}`: {what}"));
        if b > e || e > body_len {
            return bad(format!(
                "data_offsets [{b}, {e}] exceed the data section ({body_len} bytes): file truncated?"
            ));
        }
        if b != end {
            return bad(format!(
                "data_offsets [{b}, {e}] do not start where the tensor before ends ({end})"
            ));
        }
        // Checked as the crate counts: a crafted shape must not wrap around to the stored bytes.
        let Some(bits) = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.bitsize()))
        else {
            return bad(format!("shape {shape:?} of {dtype} overflows"));
        };
        if bits % 8 != 0 || e - b != bits / 8 {
            return bad(format!(
                "{} bytes stored but shape {shape:?} of {dtype} needs {}",
                e - b,
                bits.div_ceil(8)
            ));
        }
        end = e;
    }
    (end != body_len).then(|| {
        format!("the tensors hold {end} of the {body_len} bytes after the header: file not written whole?")
    })
}

/// All tensors of one file, by name (sorted).
#[derive(Debug, Clone)]
pub struct SafeTensors {
    pub path: PathBuf,
    pub tensors: BTreeMap<String, RawTensor>,
    /// The `__metadata__` map (values that are not strings kept as JSON text).
    pub metadata: BTreeMap<String, String>,
}

impl SafeTensors {
    /// Read and validate a whole file. Every inconsistency (short header, bad JSON,
    /// offsets past the end, byte count not matching shape × dtype) is an error naming the file.
    ///
    /// The file is memory-mapped, not read: a tensor's pages are loaded when it is decoded and
    /// can be dropped with [`RawTensor::release`]. As with any mapped file, a checkpoint
    /// truncated by another process while it is being loaded ends the process (SIGBUS);
    /// replacing it by a rename, as writers of checkpoints do, is safe.
    pub fn read(path: impl AsRef<Path>) -> Result<Self, SafetensorsError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| SafetensorsError::Io {
            path: path.clone(),
            source,
        };
        let file = std::fs::File::open(&path).map_err(io)?;
        // An empty file cannot be mapped; it is read (and refused by `parse` as too short).
        if file.metadata().map_err(io)?.len() == 0 {
            return Self::parse(Vec::new(), path);
        }
        // SAFETY: a read-only private mapping; see the doc above for a file truncated meanwhile.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io)?;
        Self::parse_backing(Backing::Mapped(map), path)
    }

    /// [`SafeTensors::read`] into memory (no mapping): the loader before mapping, kept for
    /// the memory benchmark's baseline.
    pub fn read_owned(path: impl AsRef<Path>) -> Result<Self, SafetensorsError> {
        let path = path.as_ref().to_path_buf();
        let data = std::fs::read(&path).map_err(|source| SafetensorsError::Io {
            path: path.clone(),
            source,
        })?;
        Self::parse(data, path)
    }

    /// Parse an in-memory file; `path` is only used in error messages.
    pub fn parse(data: Vec<u8>, path: PathBuf) -> Result<Self, SafetensorsError> {
        Self::parse_backing(Backing::Owned(data), path)
    }

    fn parse_backing(backing: Backing, path: PathBuf) -> Result<Self, SafetensorsError> {
        let data = Arc::new(backing);
        let bytes = data.bytes();
        let (n, header) = Format::read_metadata(bytes).map_err(|e| SafetensorsError::Corrupt {
            reason: refusal(bytes, &e),
            path: path.clone(),
        })?;
        // After the crate's checks every tensor's bytes lie in the data section, exactly as many
        // as its shape and dtype need.
        let body_start = 8 + n;
        let mut tensors = BTreeMap::new();
        let infos: BTreeMap<String, &TensorInfo> = header.tensors().into_iter().collect();
        for (name, info) in infos {
            let dtype = Dtype::from_format(info.dtype).ok_or_else(|| {
                SafetensorsError::UnsupportedDtype {
                    path: path.clone(),
                    name: name.clone(),
                    dtype: info.dtype.to_string(),
                }
            })?;
            let (b, e) = info.data_offsets;
            tensors.insert(
                name,
                RawTensor {
                    dtype,
                    shape: info.shape.clone(),
                    data: Arc::clone(&data),
                    range: body_start + b..body_start + e,
                },
            );
        }
        let metadata = header.metadata().clone().unwrap_or_default();
        Ok(Self {
            path,
            tensors,
            metadata: metadata.into_iter().collect(),
        })
    }

    /// Look up one tensor by name.
    pub fn get(&self, name: &str) -> Result<&RawTensor, SafetensorsError> {
        self.tensors
            .get(name)
            .ok_or_else(|| SafetensorsError::Missing {
                path: self.path.clone(),
                name: name.to_string(),
            })
    }
}

/// Tensor data to be written: f32, f64 or i64 values with a shape.
#[derive(Debug, Clone)]
pub enum WriteData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
}

impl WriteData {
    pub fn values(&self) -> Values<'_> {
        match self {
            WriteData::F32(v) => Values::F32(v),
            WriteData::F64(v) => Values::F64(v),
            WriteData::I64(v) => Values::I64(v),
        }
    }
}

/// Borrowed values of one tensor to write.
#[derive(Debug, Clone, Copy)]
pub enum Values<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
    I64(&'a [i64]),
}

/// One tensor as the crate's serialiser takes it: its little-endian bytes are made when it is
/// written, one tensor at a time.
struct Out<'a> {
    shape: &'a [usize],
    values: Values<'a>,
}

impl View for Out<'_> {
    fn dtype(&self) -> ::safetensors::Dtype {
        match self.values {
            Values::F32(_) => ::safetensors::Dtype::F32,
            Values::F64(_) => ::safetensors::Dtype::F64,
            Values::I64(_) => ::safetensors::Dtype::I64,
        }
    }

    fn shape(&self) -> &[usize] {
        self.shape
    }

    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Owned(match self.values {
            Values::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Values::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Values::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        })
    }

    fn data_len(&self) -> usize {
        match self.values {
            Values::F32(v) => 4 * v.len(),
            Values::F64(v) => 8 * v.len(),
            Values::I64(v) => 8 * v.len(),
        }
    }
}

/// A safetensors file of `tensors` (name, shape, values) in memory, serialised by the crate
/// (tensors ordered by dtype, then name; the data section 8-byte aligned). `path` is only used
/// in the error, which says which tensor's values do not fill its shape.
pub fn to_bytes<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a [usize], Values<'a>)>,
    path: &Path,
) -> Result<Vec<u8>, SafetensorsError> {
    ::safetensors::serialize(
        tensors
            .into_iter()
            .map(|(name, shape, values)| (name, Out { shape, values })),
        None,
    )
    .map_err(|source| SafetensorsError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Write tensors (name, shape, data) as a safetensors file ([`to_bytes`]).
pub fn write_safetensors(
    path: impl AsRef<Path>,
    tensors: &[(String, Vec<usize>, WriteData)],
) -> Result<(), SafetensorsError> {
    let path = path.as_ref();
    let bytes = to_bytes(
        tensors
            .iter()
            .map(|(name, shape, data)| (name.as_str(), shape.as_slice(), data.values())),
        path,
    )?;
    std::fs::write(path, bytes).map_err(|source| SafetensorsError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file of `header` (JSON) and `body` bytes, parsed; the error's message on failure.
    fn parse(header: &str, body: &[u8]) -> Result<SafeTensors, String> {
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(body);
        SafeTensors::parse(bytes, "t.safetensors".into()).map_err(|e| e.to_string())
    }

    #[test]
    fn written_files_read_back_with_their_dtypes_shapes_and_values() {
        let tensors = [
            (
                "b".to_string(),
                vec![2, 2],
                WriteData::F64(vec![0.5, -1.0, 2e300, 0.0]),
            ),
            (
                "a".to_string(),
                vec![3],
                WriteData::F32(vec![1.5, -2.0, 3.25]),
            ),
            ("i".to_string(), vec![], WriteData::I64(vec![-7])),
            ("e".to_string(), vec![0, 4], WriteData::F32(vec![])),
        ];
        let bytes = to_bytes(
            tensors
                .iter()
                .map(|(n, s, d)| (n.as_str(), s.as_slice(), d.values())),
            Path::new("mem"),
        )
        .unwrap();
        // The data section starts 8-byte aligned.
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!((8 + n) % 8, 0);
        let st = SafeTensors::parse(bytes, "mem".into()).unwrap();
        assert_eq!(st.tensors.len(), 4);
        assert_eq!(st.get("a").unwrap().dtype, Dtype::F32);
        assert_eq!(st.get("a").unwrap().to_f32(), vec![1.5, -2.0, 3.25]);
        assert_eq!(st.get("b").unwrap().shape, vec![2, 2]);
        assert_eq!(st.get("b").unwrap().to_f64(), vec![0.5, -1.0, 2e300, 0.0]);
        assert_eq!(st.get("i").unwrap().to_f64(), vec![-7.0]);
        assert_eq!(st.get("e").unwrap().numel(), 0);
        let e = st.get("z").unwrap_err().to_string();
        assert!(e.contains("no tensor named `z`"), "{e}");
    }

    #[test]
    fn values_that_do_not_fill_their_shape_are_not_written() {
        let e = to_bytes(
            [("a", &[2usize, 2][..], Values::F32(&[1.0, 2.0, 3.0]))],
            Path::new("out.safetensors"),
        )
        .unwrap_err();
        assert!(matches!(e, SafetensorsError::Write { .. }), "{e}");
        assert!(e
            .to_string()
            .contains("cannot write safetensors file out.safetensors"));
    }

    #[test]
    fn metadata_strings_are_kept() {
        let st = parse(
            r#"{"__metadata__":{"format":"pt"},"a":{"dtype":"U8","shape":[2],"data_offsets":[0,2]}}"#,
            &[1, 0],
        )
        .unwrap();
        assert_eq!(st.metadata.get("format").map(String::as_str), Some("pt"));
        assert_eq!(st.get("a").unwrap().dtype, Dtype::U8);
    }

    /// Each refusal names the file and, where one tensor is at fault, that tensor.
    #[test]
    fn refused_layouts_name_the_tensor() {
        let a = |offs: &str, dtype: &str, shape: &str| {
            format!(r#"{{"a":{{"dtype":"{dtype}","shape":{shape},"data_offsets":{offs}}}}}"#)
        };
        for (header, body, want) in [
            (a("[0,16]", "F32", "[3]"), 16, "tensor `a`: 16 bytes stored but shape [3] of F32 needs 12"),
            (a("[0,12]", "F32", "[3]"), 8, "tensor `a`: data_offsets [0, 12] exceed the data section (8 bytes): file truncated?"),
            (a("[4,16]", "F32", "[3]"), 16, "tensor `a`: data_offsets [4, 16] do not start where the tensor before ends (0)"),
            (a("[0,12]", "F32", "[3]"), 20, "the tensors hold 12 of the 20 bytes after the header"),
            (a("[0,0]", "F64", "[4611686018427387904,4]"), 0, "tensor `a`: shape [4611686018427387904, 4] of F64 overflows"),
            (a("[0,4]", "I8", "[4]"), 4, "tensor `a` has unsupported dtype I8"),
            (a("[0,4]", "F128", "[4]"), 4, "header does not describe tensors: unknown variant `F128`"),
            (r#"{"__metadata__":{"step":4}}"#.to_string(), 0, "header does not describe tensors"),
            ("{not json".to_string(), 0, "header is not valid JSON: key must be a string"),
        ] {
            let e = parse(&header, &vec![0; body]).unwrap_err();
            assert!(e.contains("t.safetensors") && e.contains(want), "{header}: {e}");
        }
        let e = SafeTensors::parse(vec![200, 0, 0, 0, 0, 0, 0, 0, b'{'], "t".into())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("header length 200 exceeds the file size 9"),
            "{e}"
        );
    }
}
