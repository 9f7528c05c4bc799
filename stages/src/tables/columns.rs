//! Small helpers for reading and writing the Arrow columns our tables share (typed column
//! lookup with a named error, camera-to-world pose columns, little-endian float blobs).

use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, FixedSizeListBuilder, Float64Array, Float64Builder,
    RecordBatch,
};
use arrow::datatypes::{DataType, Field};
use pipeline::stage::{StageError, StageResult};

use ott3r_geom::CamToWorld;

/// Column `name` of `b` as `T`; `what` names the table in the error.
pub fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str, what: &str) -> StageResult<&'a T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| {
            StageError::new(format!(
                "{what}: column `{name}` is missing or has the wrong type"
            ))
        })
}

/// The Arrow type of a pose column: 12 Float64, `[R | t]` row-major, camera-to-world.
pub fn pose_type() -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float64, false)), 12)
}

/// A non-null pose column.
pub fn pose_column(poses: impl Iterator<Item = CamToWorld>) -> ArrayRef {
    let mut b = FixedSizeListBuilder::new(Float64Builder::new(), 12)
        .with_field(Arc::new(Field::new("item", DataType::Float64, false)));
    for p in poses {
        b.values().append_slice(&p.to_row());
        b.append(true);
    }
    Arc::new(b.finish())
}

/// Row `i` of a pose column (None when null).
pub fn pose_at(a: &FixedSizeListArray, i: usize, what: &str) -> StageResult<Option<CamToWorld>> {
    if !a.is_valid(i) {
        return Ok(None);
    }
    let v = a
        .values()
        .as_any()
        .downcast_ref::<Float64Array>()
        .ok_or_else(|| StageError::new(format!("{what}: pose column must hold Float64 values")))?;
    let off = a.value_offset_at(i);
    let mut p = [0.0; 12];
    p.copy_from_slice(&v.values()[off..off + 12]);
    Ok(Some(CamToWorld::from_row(&p)))
}

/// f32 values as little-endian bytes.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    let mut out = Vec::with_capacity(v.len() * 4);
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
    out
}

/// Little-endian bytes back to f32 values; `None` when the length is not a multiple of 4.
pub fn bytes_f32(b: &[u8]) -> Option<Vec<f32>> {
    if !b.len().is_multiple_of(4) {
        return None;
    }
    Some(
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    )
}

/// Bit-packs a mask: pixel i is bit `i % 8` (LSB first) of byte `i / 8`.
pub fn pack_bits(mask: &[bool]) -> Vec<u8> {
    let mut out = vec![0u8; mask.len().div_ceil(8)];
    for (i, &m) in mask.iter().enumerate() {
        if m {
            out[i / 8] |= 1 << (i % 8);
        }
    }
    out
}

/// Inverse of [`pack_bits`] for `n` pixels; `None` when `bytes` is too short.
pub fn unpack_bits(bytes: &[u8], n: usize) -> Option<Vec<bool>> {
    if bytes.len() < n.div_ceil(8) {
        return None;
    }
    Some((0..n).map(|i| bytes[i / 8] >> (i % 8) & 1 == 1).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bits_and_floats_round_trip() {
        let m: Vec<bool> = (0..37).map(|i| i % 3 == 0 || i == 36).collect();
        let p = pack_bits(&m);
        assert_eq!(p.len(), 5);
        assert_eq!(p[0], 0b0100_1001);
        assert_eq!(unpack_bits(&p, 37).unwrap(), m);
        assert!(unpack_bits(&p[..4], 37).is_none());
        let v = [1.5f32, -0.0, f32::MAX, 1e-30];
        assert_eq!(bytes_f32(&f32_bytes(&v)).unwrap(), v);
        assert!(bytes_f32(&[0, 1, 2]).is_none());
    }
}
