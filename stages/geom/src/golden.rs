//! Golden-file access for the tests: the reference tensors under `tests/golden/` (or
//! `$OTT3R_GOLDEN`, same layout as `shared/golden/`). A missing or unreadable file panics with
//! its path, so a broken checkout never passes quietly.
//!
//! The safetensors reader here is the tests' own (F32 / F64 widened to f64, I64, BOOL / U8),
//! so that this crate's golden tests build without `ott3r-nn` and burn; the project's reader
//! for weights is `ott3r_nn::safetensors`.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// Root of the golden data: `$OTT3R_GOLDEN`, else the repo copy, since users' clones have no
/// `../shared`.
pub(crate) fn golden_file(rel: &str) -> PathBuf {
    let root = std::env::var_os("OTT3R_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden").into());
    root.join(rel)
}

/// Largest absolute elementwise difference.
pub(crate) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Element types the golden files use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Dtype {
    F32,
    F64,
    I64,
    Bool,
    U8,
}

impl Dtype {
    fn parse(s: &str) -> Option<(Dtype, usize)> {
        Some(match s {
            "F32" => (Dtype::F32, 4),
            "F64" => (Dtype::F64, 8),
            "I64" => (Dtype::I64, 8),
            "BOOL" => (Dtype::Bool, 1),
            "U8" => (Dtype::U8, 1),
            _ => return None,
        })
    }
}

/// Why a golden file or one of its tensors cannot be read; the message starts with the file.
#[derive(Debug)]
pub(crate) enum GoldenError {
    /// The file cannot be read.
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The header is not JSON.
    Header {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// The file or a tensor is not what the reader takes (the words say what).
    Bad { path: PathBuf, why: String },
}

impl std::fmt::Display for GoldenError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GoldenError::Io { path, source } => write!(f, "{}: {source}", path.display()),
            GoldenError::Header { path, source } => {
                write!(f, "{}: header: {source}", path.display())
            }
            GoldenError::Bad { path, why } => write!(f, "{}: {why}", path.display()),
        }
    }
}

impl std::error::Error for GoldenError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            GoldenError::Io { source, .. } => Some(source),
            GoldenError::Header { source, .. } => Some(source),
            GoldenError::Bad { .. } => None,
        }
    }
}

#[derive(Debug)]
struct Entry {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Range<usize>,
}

/// One golden safetensors file, read whole (the files are small).
#[derive(Debug)]
pub(crate) struct SafeTensors {
    path: PathBuf,
    data: Vec<u8>,
    tensors: BTreeMap<String, Entry>,
}

impl SafeTensors {
    /// Reads and validates the file: each tensor's byte range lies inside the data block and
    /// holds exactly `product(shape) * dtype size` bytes, so the accessors cannot read out of
    /// bounds.
    pub(crate) fn open(path: impl AsRef<Path>) -> Result<Self, GoldenError> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| GoldenError::Io {
            path: path.clone(),
            source,
        })?;
        let bad = |why: String| GoldenError::Bad {
            path: path.clone(),
            why,
        };
        let n = bytes
            .get(..8)
            .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
            .ok_or_else(|| bad("shorter than its header length".into()))?;
        let end = usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_add(8))
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| bad(format!("header length {n} past the end")))?;
        let header: serde_json::Value =
            serde_json::from_slice(&bytes[8..end]).map_err(|source| GoldenError::Header {
                path: path.clone(),
                source,
            })?;
        let header = header
            .as_object()
            .ok_or_else(|| bad("header is not an object".into()))?;
        let data = bytes[end..].to_vec();
        let mut tensors = BTreeMap::new();
        for (name, v) in header {
            if name == "__metadata__" {
                continue;
            }
            let bad_t = |why: &str| bad(format!("tensor '{name}': {why}"));
            let (dtype, size) = v["dtype"]
                .as_str()
                .and_then(Dtype::parse)
                .ok_or_else(|| bad_t("unsupported or missing dtype"))?;
            let ints = |key: &str| -> Option<Vec<usize>> {
                v[key]
                    .as_array()?
                    .iter()
                    .map(|x| x.as_u64().and_then(|x| usize::try_from(x).ok()))
                    .collect()
            };
            let shape = ints("shape").ok_or_else(|| bad_t("bad shape"))?;
            let [b, e] = ints("data_offsets")
                .and_then(|o| <[usize; 2]>::try_from(o).ok())
                .ok_or_else(|| bad_t("bad data_offsets"))?;
            let want = shape
                .iter()
                .try_fold(size, |acc, &d| acc.checked_mul(d))
                .ok_or_else(|| bad_t("byte count overflows"))?;
            if b > e || e > data.len() || e - b != want {
                return Err(bad_t(&format!(
                    "offsets {b}..{e} do not hold {want} bytes in a {}-byte block",
                    data.len()
                )));
            }
            tensors.insert(
                name.clone(),
                Entry {
                    dtype,
                    shape,
                    bytes: b..e,
                },
            );
        }
        Ok(SafeTensors {
            path,
            data,
            tensors,
        })
    }

    /// Tensor names, sorted.
    pub(crate) fn names(&self) -> Vec<&str> {
        self.tensors.keys().map(String::as_str).collect()
    }

    /// An error about this file.
    fn bad(&self, why: String) -> GoldenError {
        GoldenError::Bad {
            path: self.path.clone(),
            why,
        }
    }

    fn entry(&self, name: &str) -> Result<&Entry, GoldenError> {
        self.tensors
            .get(name)
            .ok_or_else(|| self.bad(format!("no tensor '{name}'")))
    }

    /// The bytes of a tensor whose dtype is one of `want`.
    fn typed(&self, name: &str, want: &[Dtype]) -> Result<(Dtype, &[u8]), GoldenError> {
        let t = self.entry(name)?;
        if want.contains(&t.dtype) {
            Ok((t.dtype, &self.data[t.bytes.clone()]))
        } else {
            Err(self.bad(format!(
                "tensor '{name}' is {:?}, expected one of {want:?}",
                t.dtype
            )))
        }
    }

    /// Shape of a tensor (empty for a 0-d scalar).
    pub(crate) fn shape(&self, name: &str) -> Result<Vec<usize>, GoldenError> {
        Ok(self.entry(name)?.shape.clone())
    }

    /// Floating-point tensor as f64, row-major; F32 is widened exactly.
    pub(crate) fn f64s(&self, name: &str) -> Result<Vec<f64>, GoldenError> {
        let (dtype, b) = self.typed(name, &[Dtype::F32, Dtype::F64])?;
        Ok(if dtype == Dtype::F32 {
            b.chunks_exact(4)
                .map(|c| f64::from(f32::from_le_bytes(c.try_into().expect("4 bytes"))))
                .collect()
        } else {
            b.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect()
        })
    }

    /// A 0-d (or one-element) floating-point tensor.
    pub(crate) fn scalar(&self, name: &str) -> Result<f64, GoldenError> {
        match self.f64s(name)?.as_slice() {
            [x] => Ok(*x),
            v => Err(self.bad(format!(
                "tensor '{name}' has {} elements, expected a scalar",
                v.len()
            ))),
        }
    }

    /// I64 tensor, row-major.
    pub(crate) fn i64s(&self, name: &str) -> Result<Vec<i64>, GoldenError> {
        let (_, b) = self.typed(name, &[Dtype::I64])?;
        Ok(b.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// BOOL (or U8) tensor, row-major; any non-zero byte is true.
    pub(crate) fn bools(&self, name: &str) -> Result<Vec<bool>, GoldenError> {
        let (_, b) = self.typed(name, &[Dtype::Bool, Dtype::U8])?;
        Ok(b.iter().map(|&x| x != 0).collect())
    }
}

/// Opens `metrics/<name>.safetensors`.
pub(crate) fn open(name: &str) -> SafeTensors {
    let path = golden_file(&format!("metrics/{name}.safetensors"));
    SafeTensors::open(&path)
        .unwrap_or_else(|e| panic!("golden file {} unreadable: {e}", path.display()))
}

/// `metrics/manifest.json`: shapes, scalar arguments and robustness notes of the golden calls.
pub(crate) fn manifest() -> serde_json::Value {
    let path = golden_file("metrics/manifest.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("golden manifest {} unreadable: {e}", path.display()));
    serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("golden manifest {} is not JSON: {e}", path.display()))
}

/// `manifest.scalar_arguments.<func>` as `(output name, arguments)` pairs.
pub(crate) fn scalar_arguments(func: &str) -> Vec<(String, serde_json::Value)> {
    let m = manifest();
    let args = m["scalar_arguments"][func]
        .as_object()
        .unwrap_or_else(|| panic!("manifest has no scalar_arguments.{func}"));
    args.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}

/// An optional float argument (`null` or absent -> `None`).
pub(crate) fn opt_f32(args: &serde_json::Value, key: &str) -> Option<f32> {
    args.get(key).and_then(|v| v.as_f64()).map(|x| x as f32)
}

/// A required float argument.
pub(crate) fn req_f32(args: &serde_json::Value, key: &str) -> f32 {
    opt_f32(args, key).unwrap_or_else(|| panic!("manifest arguments {args} lack '{key}'"))
}

/// A required integer argument.
pub(crate) fn req_usize(args: &serde_json::Value, key: &str) -> usize {
    args.get(key)
        .and_then(|v| v.as_u64())
        .and_then(|v| usize::try_from(v).ok())
        .unwrap_or_else(|| panic!("manifest arguments {args} lack integer '{key}'"))
}

/// An optional tensor-name argument (`null` -> `None`).
pub(crate) fn opt_name(args: &serde_json::Value, key: &str) -> Option<String> {
    args.get(key).and_then(|v| v.as_str()).map(str::to_owned)
}

pub(crate) fn shape(st: &SafeTensors, name: &str) -> Vec<usize> {
    st.shape(name).unwrap_or_else(|e| panic!("{e}"))
}

pub(crate) fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    st.f64s(name).unwrap_or_else(|e| panic!("{e}"))
}

/// An F32 tensor; the reader widens to f64 exactly, so narrowing back is exact too.
pub(crate) fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
    f64s(st, name).into_iter().map(|x| x as f32).collect()
}

/// A (..., 3) F32 tensor as points.
pub(crate) fn vec3s(st: &SafeTensors, name: &str) -> Vec<[f32; 3]> {
    let v = f32s(st, name);
    assert_eq!(v.len() % 3, 0, "{name}: not a (..., 3) tensor");
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

pub(crate) fn bools(st: &SafeTensors, name: &str) -> Vec<bool> {
    st.bools(name).unwrap_or_else(|e| panic!("{e}"))
}

/// Exact boolean equality, reporting the count and the first mismatching indices.
pub(crate) fn assert_bools_eq(got: &[bool], want: &[bool], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let bad: Vec<usize> = (0..got.len()).filter(|&i| got[i] != want[i]).collect();
    assert!(
        bad.is_empty(),
        "{what}: {} of {} booleans differ, first at flat indices {:?}",
        bad.len(),
        got.len(),
        &bad[..bad.len().min(10)]
    );
}

/// Largest absolute difference; NaN must meet NaN (and is then not a difference).
pub(crate) fn max_abs_diff(got: &[f64], want: &[f64], what: &str) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut m = 0.0f64;
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        if g.is_nan() || w.is_nan() {
            assert!(g.is_nan() && w.is_nan(), "{what}[{i}]: got {g}, want {w}");
            continue;
        }
        m = m.max((g - w).abs());
    }
    m
}

/// Row-major 4x4 matrices from a flat `(..., 4, 4)` tensor.
pub(crate) fn mat4s_f32(v: &[f32]) -> Vec<[[f32; 4]; 4]> {
    assert_eq!(v.len() % 16, 0);
    v.chunks_exact(16)
        .map(|c| [0, 1, 2, 3].map(|i| [0, 1, 2, 3].map(|j| c[i * 4 + j])))
        .collect()
}

/// Largest |a - b| / max(1, |b|): absolute for entries of order one, relative beyond.
pub(crate) fn max_scaled_diff(got: &[f64], want: &[f64], what: &str) -> f64 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / w.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// Rotation about a unit axis by `angle` radians (Rodrigues).
pub(crate) fn rot(axis: [f64; 3], angle: f64) -> nalgebra::Matrix3<f64> {
    nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis)),
        angle,
    )
    .into_inner()
}
