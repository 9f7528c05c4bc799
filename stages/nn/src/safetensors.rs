//! Minimal safetensors reader and writer.
//!
//! Format: an 8-byte little-endian `u64` header length `n`, then `n` bytes of JSON
//! `{name: {"dtype": "F32", "shape": [..], "data_offsets": [begin, end]}, "__metadata__": {..}}`,
//! then the raw little-endian tensor bytes; offsets are relative to the end of the header.
//!
//! Hand-written so that the crate needs no extra dependency; only the dtypes the model
//! needs are decoded (F32, F16, BF16, F64 to `f32`/`f64`; I64/I32 kept as integers).

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "F32" => Self::F32,
            "F16" => Self::F16,
            "BF16" => Self::BF16,
            "F64" => Self::F64,
            "I64" => Self::I64,
            "I32" => Self::I32,
            "BOOL" => Self::Bool,
            "U8" => Self::U8,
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

    fn name(self) -> &'static str {
        match self {
            Self::F32 => "F32",
            Self::F16 => "F16",
            Self::BF16 => "BF16",
            Self::F64 => "F64",
            Self::I64 => "I64",
            Self::I32 => "I32",
            Self::Bool => "BOOL",
            Self::U8 => "U8",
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
        let corrupt = |reason: String| SafetensorsError::Corrupt {
            path: path.clone(),
            reason,
        };
        if bytes.len() < 8 {
            return Err(corrupt(format!(
                "file is {} bytes, shorter than the 8-byte header length",
                bytes.len()
            )));
        }
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let body_start = 8usize
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| {
                corrupt(format!(
                    "header length {n} exceeds the file size {}",
                    bytes.len()
                ))
            })?;
        let header: serde_json::Value = serde_json::from_slice(&bytes[8..body_start])
            .map_err(|e| corrupt(format!("header is not valid JSON: {e}")))?;
        let obj = header
            .as_object()
            .ok_or_else(|| corrupt("header is not a JSON object".into()))?;
        let body_len = bytes.len() - body_start;
        let mut tensors = BTreeMap::new();
        let mut metadata = BTreeMap::new();
        for (name, info) in obj {
            if name == "__metadata__" {
                for (k, v) in info.as_object().into_iter().flatten() {
                    metadata.insert(
                        k.clone(),
                        v.as_str().map_or_else(|| v.to_string(), str::to_owned),
                    );
                }
                continue;
            }
            let bad = |what: &str| corrupt(format!("tensor `{name}`: {what}"));
            let dtype_s = info
                .get("dtype")
                .and_then(|v| v.as_str())
                .ok_or_else(|| bad("missing dtype"))?;
            let dtype =
                Dtype::parse(dtype_s).ok_or_else(|| SafetensorsError::UnsupportedDtype {
                    path: path.clone(),
                    name: name.clone(),
                    dtype: dtype_s.to_string(),
                })?;
            let shape: Vec<usize> = info
                .get("shape")
                .and_then(|v| v.as_array())
                .ok_or_else(|| bad("missing shape"))?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<_>>()
                .ok_or_else(|| bad("shape is not a list of non-negative integers"))?;
            let offs = info
                .get("data_offsets")
                .and_then(|v| v.as_array())
                .filter(|a| a.len() == 2)
                .and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)))
                .ok_or_else(|| bad("missing or malformed data_offsets"))?;
            let (b, e) = offs;
            if b > e || e > body_len {
                return Err(bad(&format!(
                    "data_offsets [{b}, {e}] exceed the data section ({body_len} bytes): file truncated?"
                )));
            }
            // Checked: a crafted shape must not wrap around to the stored byte count.
            let need = shape
                .iter()
                .try_fold(dtype.size(), |a, &d| a.checked_mul(d))
                .ok_or_else(|| bad(&format!("shape {shape:?} of {} overflows", dtype.name())))?;
            if e - b != need {
                return Err(bad(&format!(
                    "{} bytes stored but shape {:?} of {} needs {need}",
                    e - b,
                    shape,
                    dtype.name(),
                )));
            }
            tensors.insert(
                name.clone(),
                RawTensor {
                    dtype,
                    shape,
                    data: Arc::clone(&data),
                    range: body_start + b..body_start + e,
                },
            );
        }
        Ok(Self {
            path,
            tensors,
            metadata,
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

/// Write tensors (name, shape, data) as a safetensors file, in the given order.
pub fn write_safetensors(
    path: impl AsRef<Path>,
    tensors: &[(String, Vec<usize>, WriteData)],
) -> Result<(), SafetensorsError> {
    let path = path.as_ref();
    let mut header = serde_json::Map::new();
    let mut body: Vec<u8> = Vec::new();
    for (name, shape, data) in tensors {
        let begin = body.len();
        let dtype = match data {
            WriteData::F32(v) => {
                v.iter()
                    .for_each(|x| body.extend_from_slice(&x.to_le_bytes()));
                "F32"
            }
            WriteData::F64(v) => {
                v.iter()
                    .for_each(|x| body.extend_from_slice(&x.to_le_bytes()));
                "F64"
            }
            WriteData::I64(v) => {
                v.iter()
                    .for_each(|x| body.extend_from_slice(&x.to_le_bytes()));
                "I64"
            }
        };
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [begin, body.len()]}),
        );
    }
    let mut head = serde_json::to_vec(&serde_json::Value::Object(header)).expect("json");
    // Pad the header with spaces so the data section is 8-byte aligned (as the reference writer does).
    while !(8 + head.len()).is_multiple_of(8) {
        head.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + head.len() + body.len());
    out.extend_from_slice(&(head.len() as u64).to_le_bytes());
    out.extend_from_slice(&head);
    out.extend_from_slice(&body);
    std::fs::write(path, out).map_err(|source| SafetensorsError::Io {
        path: path.to_path_buf(),
        source,
    })
}
