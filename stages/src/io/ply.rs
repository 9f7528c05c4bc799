//! Binary little-endian PLY point clouds (what MeshLab, CloudCompare, Open3D and
//! Gaussian-splatting tools read): `x y z` float, optional `red green blue` uchar, then any
//! number of float scalar properties (e.g. `confidence`).

use crate::io::error::ReadError;

/// Why [`write_ply`] wrote nothing: a per-vertex column whose length is not the point count.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlyError {
    #[error("{colors} colours for {points} points")]
    Colors { colors: usize, points: usize },
    #[error("scalar `{name}` has {values} values for {points} points")]
    Scalar {
        name: String,
        values: usize,
        points: usize,
    },
}

/// Writes vertices with optional colours and per-vertex float scalars.
pub fn write_ply(
    points: &[[f32; 3]],
    colors: Option<&[[u8; 3]]>,
    scalars: &[(&str, &[f32])],
) -> Result<Vec<u8>, PlyError> {
    let n = points.len();
    if let Some(c) = colors.filter(|c| c.len() != n) {
        return Err(PlyError::Colors {
            colors: c.len(),
            points: n,
        });
    }
    if let Some((name, v)) = scalars.iter().find(|(_, v)| v.len() != n) {
        return Err(PlyError::Scalar {
            name: name.to_string(),
            values: v.len(),
            points: n,
        });
    }
    let names: Vec<&str> = scalars.iter().map(|(n, _)| *n).collect();
    let header = ply_header(n, colors.is_some(), &names);
    let stride = 12 + if colors.is_some() { 3 } else { 0 } + 4 * scalars.len();
    let mut out = Vec::with_capacity(header.len() + n * stride);
    out.extend_from_slice(header.as_bytes());
    let mut vals = Vec::with_capacity(scalars.len());
    for i in 0..n {
        vals.clear();
        vals.extend(scalars.iter().map(|(_, v)| v[i]));
        push_vertex(&mut out, points[i], colors.map(|c| c[i]), &vals);
    }
    Ok(out)
}

/// The header of a binary little-endian PLY of `n` vertices: `x y z` float, `red green blue`
/// uchar when `colors`, then one float property per name. Written apart from the vertices so
/// a cloud can be streamed whose size is known only at the end.
pub fn ply_header(n: usize, colors: bool, scalars: &[&str]) -> String {
    let mut header = format!("ply\nformat binary_little_endian 1.0\ncomment written by ott3r {}\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n", env!("CARGO_PKG_VERSION"));
    if colors {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    for name in scalars {
        header.push_str(&format!("property float {name}\n"));
    }
    header.push_str("end_header\n");
    header
}

/// One vertex in the layout [`ply_header`] declares.
pub fn push_vertex(out: &mut Vec<u8>, p: [f32; 3], color: Option<[u8; 3]>, scalars: &[f32]) {
    for c in p {
        out.extend_from_slice(&c.to_le_bytes());
    }
    if let Some(c) = color {
        out.extend_from_slice(&c);
    }
    for v in scalars {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Header lines, the vertex count and the body's offset of a PLY file's bytes (for tests and
/// tools). A header that does not parse (no `end_header`, not text, no vertex count) is
/// [`Corrupt`](crate::io::error::ReadErrorKind::Corrupt), with no path (the reader is handed bytes).
pub fn read_ply_header(b: &[u8]) -> Result<(Vec<String>, usize, usize), ReadError> {
    let end = b
        .windows(11)
        .position(|w| w == b"end_header\n")
        .ok_or_else(|| ReadError::corrupt("", "no end_header"))?
        + 11;
    let text = std::str::from_utf8(&b[..end])
        .map_err(|e| ReadError::corrupt("", "header is not text").with_source(e))?;
    let lines: Vec<String> = text.lines().map(str::to_string).collect();
    let n = lines
        .iter()
        .find_map(|l| l.strip_prefix("element vertex "))
        .and_then(|s| s.trim().parse().ok())
        .ok_or_else(|| ReadError::corrupt("", "no vertex count"))?;
    Ok((lines, n, end))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::error::ReadErrorKind;

    #[test]
    fn ply_header_and_body_sizes() {
        let p = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let b = write_ply(
            &p,
            Some(&[[255, 0, 0], [0, 255, 0]]),
            &[("confidence", &[0.5, 1.0])],
        )
        .unwrap();
        let (lines, n, off) = read_ply_header(&b).unwrap();
        assert_eq!(n, 2);
        assert!(
            lines.contains(&"property uchar red".to_string())
                && lines.contains(&"property float confidence".to_string())
        );
        assert_eq!(b.len() - off, 2 * (12 + 3 + 4));
        assert_eq!(
            f32::from_le_bytes(b[off + 19 + 4..off + 19 + 8].try_into().unwrap()),
            5.0
        );
        assert!(write_ply(&p, None, &[("c", &[1.0])])
            .unwrap_err()
            .to_string()
            .contains("`c` has 1 values"));
    }

    #[test]
    fn a_bad_header_is_corrupt_with_the_old_message() {
        use std::error::Error as _;
        let e = read_ply_header(b"ply\nformat binary_little_endian 1.0\n").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, ""));
        assert_eq!(e.to_string(), "no end_header");
        assert!(e.source().is_none());
        let e = read_ply_header(b"ply\n\xff\nend_header\n").unwrap_err();
        assert_eq!(
            (e.kind(), e.to_string()),
            (ReadErrorKind::Corrupt, "header is not text".into())
        );
        assert!(e.source().is_some_and(|s| s.is::<std::str::Utf8Error>()));
        let e = read_ply_header(b"ply\nelement vertex x\nend_header\n").unwrap_err();
        assert_eq!(
            (e.kind(), e.to_string()),
            (ReadErrorKind::Corrupt, "no vertex count".into())
        );
        assert_eq!(e.message(), "no vertex count");
    }
}
