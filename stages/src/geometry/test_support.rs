//! Golden-file access for the geometry tests: `tests/golden/metrics/` (or `$OTT3R_GOLDEN`).
//! A missing or unreadable file panics with its path, so a broken checkout never passes quietly.

use crate::metrics::safetensors::SafeTensors;

/// Opens `metrics/<name>.safetensors`.
pub(super) fn open(name: &str) -> SafeTensors {
    let path = crate::metrics::golden_file(&format!("metrics/{name}.safetensors"));
    SafeTensors::open(&path)
        .unwrap_or_else(|e| panic!("golden file {} unreadable: {e}", path.display()))
}

/// `metrics/manifest.json`: shapes, scalar arguments and robustness notes of the golden calls.
pub(super) fn manifest() -> serde_json::Value {
    let path = crate::metrics::golden_file("metrics/manifest.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("golden manifest {} unreadable: {e}", path.display()));
    serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("golden manifest {} is not JSON: {e}", path.display()))
}

/// `manifest.scalar_arguments.<func>` as `(output name, arguments)` pairs.
pub(super) fn scalar_arguments(func: &str) -> Vec<(String, serde_json::Value)> {
    let m = manifest();
    let args = m["scalar_arguments"][func]
        .as_object()
        .unwrap_or_else(|| panic!("manifest has no scalar_arguments.{func}"));
    args.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
}

/// An optional float argument (`null` or absent -> `None`).
pub(super) fn opt_f32(args: &serde_json::Value, key: &str) -> Option<f32> {
    args.get(key).and_then(|v| v.as_f64()).map(|x| x as f32)
}

/// A required float argument.
pub(super) fn req_f32(args: &serde_json::Value, key: &str) -> f32 {
    opt_f32(args, key).unwrap_or_else(|| panic!("manifest arguments {args} lack '{key}'"))
}

/// A required integer argument.
pub(super) fn req_usize(args: &serde_json::Value, key: &str) -> usize {
    args.get(key)
        .and_then(|v| v.as_u64())
        .and_then(|v| usize::try_from(v).ok())
        .unwrap_or_else(|| panic!("manifest arguments {args} lack integer '{key}'"))
}

/// An optional tensor-name argument (`null` -> `None`).
pub(super) fn opt_name(args: &serde_json::Value, key: &str) -> Option<String> {
    args.get(key).and_then(|v| v.as_str()).map(str::to_owned)
}

pub(super) fn shape(st: &SafeTensors, name: &str) -> Vec<usize> {
    st.shape(name).unwrap_or_else(|e| panic!("{e}"))
}

pub(super) fn f64s(st: &SafeTensors, name: &str) -> Vec<f64> {
    st.f64s(name).unwrap_or_else(|e| panic!("{e}"))
}

/// An F32 tensor; the reader widens to f64 exactly, so narrowing back is exact too.
pub(super) fn f32s(st: &SafeTensors, name: &str) -> Vec<f32> {
    f64s(st, name).into_iter().map(|x| x as f32).collect()
}

/// A (..., 3) F32 tensor as points.
pub(super) fn vec3s(st: &SafeTensors, name: &str) -> Vec<[f32; 3]> {
    let v = f32s(st, name);
    assert_eq!(v.len() % 3, 0, "{name}: not a (..., 3) tensor");
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

pub(super) fn bools(st: &SafeTensors, name: &str) -> Vec<bool> {
    st.bools(name).unwrap_or_else(|e| panic!("{e}"))
}

/// Exact boolean equality, reporting the count and the first mismatching indices.
pub(super) fn assert_bools_eq(got: &[bool], want: &[bool], what: &str) {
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
pub(super) fn max_abs_diff(got: &[f64], want: &[f64], what: &str) -> f64 {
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
