//! Reading metric depth maps named by manifests: NumPy `.npy` (float32 / float64 / uint16 in
//! millimetres, H x W, C order) or 16-bit grayscale PNG in millimetres. Depth is camera-frame
//! z in metres; 0 means "no depth". 65535 in millimetre formats is also "no depth"
//! (7-Scenes' convention).

use crate::io::error::ReadError;
use crate::io::image::{png_error_kind, read_bytes};

/// A depth map in metres, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

/// Reads the depth map at `path` (local or object-store URL); fails as
/// [`read_bytes`] and [`depth_from_bytes`] do.
pub fn read_depth(path: &str) -> Result<DepthMap, ReadError> {
    let bytes =
        read_bytes(path).map_err(|e| e.map_message(|m| m.replace("image `", "depth map `")))?;
    depth_from_bytes(&bytes, path)
}

/// The pixel of a `from.0` x `from.1` map under the centre of pixel (u, r) of a `to.0` x `to.1`
/// map over the same image (a stretch, no crop): how `eval` and `report` meet ground truth at
/// another resolution (nearest neighbour).
pub fn pixel_under_centre(
    u: usize,
    r: usize,
    to: (usize, usize),
    from: (usize, usize),
) -> (usize, usize) {
    let su = ((u as f64 + 0.5) * from.0 as f64 / to.0 as f64) as usize;
    let sr = ((r as f64 + 0.5) * from.1 as f64 / to.1 as f64) as usize;
    (su.min(from.0 - 1), sr.min(from.1 - 1))
}

/// [`read_depth`] on a file's bytes (e.g. from an object store); `path` names it in errors.
/// Bytes that are neither format, a bad or truncated header and data cut short are
/// [`Corrupt`](crate::io::ReadErrorKind::Corrupt) (a PNG decoder's error as the source); an
/// array that is not H x W, a dtype, a Fortran order or a PNG colour type or bit depth it does
/// not read is [`Shape`](crate::io::ReadErrorKind::Shape).
pub fn depth_from_bytes(bytes: &[u8], path: &str) -> Result<DepthMap, ReadError> {
    let in_file = |e: ReadError| {
        e.at(path)
            .map_message(|m| format!("depth map `{path}`: {m}"))
    };
    if bytes.starts_with(b"\x93NUMPY") {
        parse_npy(bytes).map_err(in_file)
    } else if bytes.starts_with(b"\x89PNG") {
        parse_png_mm(bytes).map_err(in_file)
    } else {
        Err(ReadError::corrupt(
            path,
            format!("depth map `{path}` is neither a .npy nor a PNG file"),
        ))
    }
}

fn mm_to_m(v: u16) -> f32 {
    if v == u16::MAX {
        0.0
    } else {
        v as f32 / 1000.0
    }
}

/// The parsers' errors name no file (the caller adds it).
fn corrupt(msg: impl Into<String>) -> ReadError {
    ReadError::corrupt("", msg)
}

fn shape(msg: impl Into<String>) -> ReadError {
    ReadError::shape("", msg)
}

fn parse_npy(b: &[u8]) -> Result<DepthMap, ReadError> {
    let (hlen, start) = match b.get(6) {
        Some(1) if b.len() >= 10 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        Some(2) | Some(3) if b.len() >= 12 => {
            (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
        }
        _ => return Err(corrupt("unsupported .npy version or truncated header")),
    };
    let header = b
        .get(start..start + hlen)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| corrupt("truncated or non-UTF-8 .npy header"))?;
    let field = |key: &str| -> Option<&str> {
        let i = header.find(&format!("'{key}'"))?;
        Some(header[i + key.len() + 2..].trim_start_matches([':', ' ']))
    };
    let descr = field("descr")
        .and_then(|s| s.strip_prefix('\''))
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| corrupt("no `descr` in header"))?;
    if field("fortran_order").is_some_and(|s| s.starts_with("True")) {
        return Err(shape(
            "Fortran-order arrays are not supported; save it C-ordered",
        ));
    }
    let shape_s = field("shape")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| corrupt("no `shape` in header"))?;
    let dims: Vec<usize> = shape_s
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| corrupt(format!("bad shape `({shape_s})`")))
        })
        .collect::<Result<_, _>>()?;
    let (h, w) = match dims[..] {
        [h, w] | [h, w, 1] | [1, h, w] => (h, w),
        _ => return Err(shape(format!("shape ({shape_s}) is not H x W"))),
    };
    let data = &b[start + hlen..];
    let n = h * w;
    let metres: Vec<f32> = match descr {
        "<f4" => take(data, n, 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        "<f8" => take(data, n, 8)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
            .collect(),
        "<u2" => take(data, n, 2)?
            .chunks_exact(2)
            .map(|c| mm_to_m(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
        other => {
            return Err(shape(format!(
                "dtype `{other}` is not supported (float32, float64 metres or uint16 millimetres)"
            )))
        }
    };
    Ok(DepthMap {
        width: w as u32,
        height: h as u32,
        metres: sanitize(metres),
    })
}

fn take(data: &[u8], n: usize, size: usize) -> Result<&[u8], ReadError> {
    data.get(..n * size).ok_or_else(|| {
        corrupt(format!(
            "holds {} bytes of data, {} needed",
            data.len(),
            n * size
        ))
    })
}

/// NaN, infinite and negative depths are "no depth".
fn sanitize(mut v: Vec<f32>) -> Vec<f32> {
    for d in &mut v {
        if !d.is_finite() || *d < 0.0 {
            *d = 0.0;
        }
    }
    v
}

fn parse_png_mm(b: &[u8]) -> Result<DepthMap, ReadError> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(b));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut r = dec.read_info().map_err(|e| {
        ReadError::new(png_error_kind(&e), "", format!("unreadable PNG ({e})")).with_source(e)
    })?;
    let info = r.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(shape(format!(
            "PNG depth must be 16-bit grayscale millimetres, found {:?} {:?}",
            info.color_type, info.bit_depth
        )));
    }
    let (w, h) = (info.width, info.height);
    let size = r
        .output_buffer_size()
        .ok_or_else(|| shape("PNG too large"))?;
    let mut buf = vec![0u8; size];
    r.next_frame(&mut buf).map_err(|e| {
        ReadError::new(png_error_kind(&e), "", format!("corrupt PNG data ({e})")).with_source(e)
    })?;
    let metres = buf
        .chunks_exact(2)
        .take((w * h) as usize)
        .map(|c| mm_to_m(u16::from_be_bytes([c[0], c[1]])))
        .collect();
    Ok(DepthMap {
        width: w,
        height: h,
        metres,
    })
}

/// A float32 array as a NumPy `.npy` (v1.0, little-endian, C order).
pub fn npy_f32(shape: (usize, usize), data: &[f32]) -> Vec<u8> {
    crate::io::npz::NpyArray::f32("depth", &[shape.0, shape.1], data).to_npy()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_and_png_depth_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.npy");
        std::fs::write(&p, npy_f32((2, 3), &[1.0, 2.0, f32::NAN, -1.0, 0.0, 3.5])).unwrap();
        let d = read_depth(p.to_str().unwrap()).unwrap();
        assert_eq!((d.width, d.height), (3, 2));
        assert_eq!(d.metres, vec![1.0, 2.0, 0.0, 0.0, 0.0, 3.5]);

        let q = dir.path().join("d.png");
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, 2, 1);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            let mut w = e.write_header().unwrap();
            w.write_image_data(&[0x04, 0xD2, 0xFF, 0xFF]).unwrap(); // 1234 mm, 65535 = none
        }
        std::fs::write(&q, out).unwrap();
        let d = read_depth(q.to_str().unwrap()).unwrap();
        assert_eq!(d.metres, vec![1.234, 0.0]);

        std::fs::write(&q, b"\x89PNG garbage").unwrap();
        let e = read_depth(q.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("d.png") && e.contains("unreadable PNG"), "{e}");
        let e = read_depth("/nonexistent/x.npy").unwrap_err().to_string();
        assert!(
            e.contains("depth map `/nonexistent/x.npy` does not exist"),
            "{e}"
        );
    }
}

/// Which [`ReadErrorKind`](crate::io::ReadErrorKind) each failure of the depth readers is, with
/// the file and the error underneath.
#[cfg(test)]
mod read_errors {
    use std::error::Error as _;

    use super::*;
    use crate::io::npz::NpyArray;
    use crate::io::ReadErrorKind;

    /// A 2 x 1 PNG of `color` at `depth`.
    fn png(color: png::ColorType, depth: png::BitDepth, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, 2, 1);
            e.set_color(color);
            e.set_depth(depth);
            let mut w = e.write_header().unwrap();
            w.write_image_data(data).unwrap();
        }
        out
    }

    #[test]
    fn a_missing_depth_map_is_not_found_with_its_path_and_the_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing.npy");
        let p = p.to_str().unwrap();
        let e = read_depth(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::NotFound, p));
        assert_eq!(e.to_string(), format!("depth map `{p}` does not exist"));
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        assert_eq!(io.map(|io| io.kind()), Some(std::io::ErrorKind::NotFound));
    }

    #[test]
    fn garbage_and_truncated_depth_maps_are_corrupt() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let p = p.to_str().unwrap();
        // A PNG signature, then garbage: the PNG decoder's error underneath.
        std::fs::write(p, b"\x89PNG garbage").unwrap();
        let e = read_depth(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, p));
        let png_e = e
            .source()
            .and_then(|s| s.downcast_ref::<png::DecodingError>());
        let png_e = png_e.expect("the PNG decoder's error");
        assert_eq!(
            e.to_string(),
            format!("depth map `{p}`: unreadable PNG ({png_e})")
        );
        // A .npy whose data stops short.
        let npy = npy_f32((2, 3), &[1.0; 6]);
        let e = depth_from_bytes(&npy[..npy.len() - 4], "d.npy").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, "d.npy"));
        assert!(e.source().is_none());
        assert_eq!(
            e.to_string(),
            "depth map `d.npy`: holds 20 bytes of data, 24 needed"
        );
        // A .npy cut inside its header.
        let e = depth_from_bytes(&npy[..12], "d.npy").unwrap_err();
        assert_eq!(e.kind(), ReadErrorKind::Corrupt);
        assert_eq!(
            e.to_string(),
            "depth map `d.npy`: truncated or non-UTF-8 .npy header"
        );
        // Neither format (wrong magic).
        let e = depth_from_bytes(b"P6 not a depth map", "d.ppm").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, "d.ppm"));
        assert_eq!(
            e.to_string(),
            "depth map `d.ppm` is neither a .npy nor a PNG file"
        );
    }

    #[test]
    fn a_depth_map_of_the_wrong_shape_or_dtype_is_shape() {
        // Three dimensions that are not H x W.
        let npy = NpyArray::f32("d", &[2, 2, 2], &[1.0; 8]).to_npy();
        let e = depth_from_bytes(&npy, "d.npy").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Shape, "d.npy"));
        assert!(e.source().is_none());
        assert_eq!(
            e.to_string(),
            "depth map `d.npy`: shape (2, 2, 2) is not H x W"
        );
        // A dtype it does not read.
        let npy = NpyArray::u32("d", &[1, 2], &[1, 2]).to_npy();
        let e = depth_from_bytes(&npy, "d.npy").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Shape, "d.npy"));
        assert_eq!(
            e.to_string(),
            "depth map `d.npy`: dtype `<u4` is not supported (float32, float64 metres or \
             uint16 millimetres)"
        );
        // An 8-bit PNG, read from a file: the file's path.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d8.png");
        let p = p.to_str().unwrap();
        std::fs::write(
            p,
            png(png::ColorType::Grayscale, png::BitDepth::Eight, &[1, 2]),
        )
        .unwrap();
        let e = read_depth(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Shape, p));
        assert_eq!(
            e.to_string(),
            format!(
                "depth map `{p}`: PNG depth must be 16-bit grayscale millimetres, found \
                 Grayscale Eight"
            )
        );
    }
}
