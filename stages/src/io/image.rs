//! Reading images named by manifests: local paths or object-store URLs (`s3://...`).

use std::collections::HashMap;
use std::sync::Mutex;

use pipeline::store::Store;

use crate::io::error::{ReadError, ReadErrorKind};

/// Opens a store per URL base (`s3://bucket`) once per process.
fn store_for(url: &str) -> Result<(Store, String), ReadError> {
    static STORES: Mutex<Option<HashMap<String, Store>>> = Mutex::new(None);
    let (scheme, rest) = url
        .split_once("://")
        .ok_or_else(|| ReadError::io(url, format!("`{url}` is not a URL")))?;
    let (bucket, key) = rest
        .split_once('/')
        .ok_or_else(|| ReadError::io(url, format!("`{url}` names no object")))?;
    let base = format!("{scheme}://{bucket}");
    let mut g = STORES
        .lock()
        .map_err(|_| ReadError::io(url, "store cache poisoned"))?;
    let map = g.get_or_insert_with(HashMap::new);
    if !map.contains_key(&base) {
        let store =
            Store::open(&base).map_err(|e| ReadError::io(url, e.to_string()).with_source(e))?;
        map.insert(base.clone(), store);
    }
    Ok((map[&base].clone(), key.to_string()))
}

/// The whole file. `path` as a table names it: relative paths are files of the workdir
/// (`pipeline::filehash::resolve`). A file or object that is not there is
/// [`NotFound`](ReadErrorKind::NotFound), any other failure [`Io`](ReadErrorKind::Io); both
/// name the resolved path.
pub fn read_bytes(path: &str) -> Result<Vec<u8>, ReadError> {
    let path = &pipeline::filehash::resolve(path);
    if path.contains("://") {
        let (store, key) = store_for(path)?;
        return match store
            .get(&key)
            .map_err(|e| ReadError::io(path, e.to_string()).with_source(e))?
        {
            Some(b) => Ok(b.to_vec()),
            None => Err(ReadError::not_found(
                path,
                format!("image `{path}` does not exist"),
            )),
        };
    }
    std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            ReadError::not_found(path, format!("image `{path}` does not exist")).with_source(e)
        } else {
            ReadError::io(path, format!("cannot read `{path}`: {e}")).with_source(e)
        }
    })
}

/// Width and height from the image header (PNG, JPEG, WebP, ... ; no decode). A header that
/// does not parse (or stops short) is [`Corrupt`](ReadErrorKind::Corrupt), one that says the
/// image is empty [`Shape`](ReadErrorKind::Shape).
pub fn image_size(path: &str) -> Result<(u32, u32), ReadError> {
    let path = &pipeline::filehash::resolve(path);
    let size = if path.contains("://") {
        let b = read_bytes(path)?;
        imagesize::blob_size(&b)
    } else {
        if !std::path::Path::new(path).is_file() {
            return Err(ReadError::not_found(
                path,
                format!("image `{path}` does not exist"),
            ));
        }
        imagesize::size(path)
    };
    match size {
        Ok(s) if s.width > 0 && s.height > 0 => Ok((s.width as u32, s.height as u32)),
        Ok(_) => Err(ReadError::shape(
            path,
            format!("`{path}`: the header says the image is empty"),
        )),
        Err(e) => {
            // A header cut short reads as an unexpected end of file: that is the file's fault.
            let kind = match &e {
                imagesize::ImageError::IoError(io) => match io.kind() {
                    std::io::ErrorKind::UnexpectedEof => ReadErrorKind::Corrupt,
                    std::io::ErrorKind::NotFound => ReadErrorKind::NotFound,
                    _ => ReadErrorKind::Io,
                },
                _ => ReadErrorKind::Corrupt,
            };
            let msg = format!("`{path}` is not a readable image ({e})");
            Err(ReadError::new(kind, path, msg).with_source(e))
        }
    }
}

/// The kind of a PNG decoder's error: a file over the decoder's memory limit decodes but is
/// too large to hold; anything else (a bad chunk, data cut short) is the file's corruption.
pub(crate) fn png_error_kind(e: &png::DecodingError) -> ReadErrorKind {
    match e {
        png::DecodingError::LimitsExceeded => ReadErrorKind::Shape,
        _ => ReadErrorKind::Corrupt,
    }
}

/// An 8-bit RGB image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Rgb8 {
    /// The colour for pixel (u, r) of a `w` x `h` map computed from this image: the nearest
    /// source pixel (the maps may be at another resolution; the resize stretches, no crop).
    pub fn nearest(&self, u: usize, r: usize, w: usize, h: usize) -> [u8; 3] {
        let su = (u * self.width as usize / w.max(1)).min(self.width as usize - 1);
        let sr = (r * self.height as usize / h.max(1)).min(self.height as usize - 1);
        let o = 3 * (sr * self.width as usize + su);
        [self.data[o], self.data[o + 1], self.data[o + 2]]
    }
}

/// Pixels for [`encode_png`], row-major.
pub enum PngPixels<'a> {
    Gray8(&'a [u8]),
    /// 16-bit grey (e.g. depth in millimetres); written big-endian, as PNG stores samples.
    Gray16(&'a [u16]),
    Rgb8(&'a [u8]),
}

/// Why [`encode_png`] made no file.
#[derive(Debug, thiserror::Error)]
pub enum PngError {
    /// The pixel buffer's length is not `w` x `h` samples of its kind.
    #[error("encode_png: pixel buffer does not match {width}x{height}")]
    Size { width: u32, height: u32 },
    /// The encoder's own failure (its message, the error kept as the source).
    #[error("{0}")]
    Encode(#[source] png::EncodingError),
}

/// A PNG file of `w` x `h` pixels.
pub fn encode_png(w: u32, h: u32, px: PngPixels<'_>) -> Result<Vec<u8>, PngError> {
    let n = w as usize * h as usize;
    let (color, depth, bytes): (png::ColorType, png::BitDepth, std::borrow::Cow<[u8]>) = match px {
        PngPixels::Gray8(v) if v.len() == n => {
            (png::ColorType::Grayscale, png::BitDepth::Eight, v.into())
        }
        PngPixels::Gray16(v) if v.len() == n => (
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
            v.iter()
                .flat_map(|x| x.to_be_bytes())
                .collect::<Vec<u8>>()
                .into(),
        ),
        PngPixels::Rgb8(v) if v.len() == 3 * n => {
            (png::ColorType::Rgb, png::BitDepth::Eight, v.into())
        }
        _ => {
            return Err(PngError::Size {
                width: w,
                height: h,
            })
        }
    };
    let mut out = Vec::new();
    {
        let mut e = png::Encoder::new(&mut out, w, h);
        e.set_color(color);
        e.set_depth(depth);
        let mut wr = e.write_header().map_err(PngError::Encode)?;
        wr.write_image_data(&bytes).map_err(PngError::Encode)?;
    }
    Ok(out)
}

/// Decodes a PNG (grey, grey+alpha, RGB or RGBA, 8 or 16 bit) or JPEG image to 8-bit RGB.
pub fn decode_rgb(path: &str) -> Result<Rgb8, ReadError> {
    let bytes = read_bytes(path)?;
    decode_rgb_bytes(&bytes, path)
}

/// [`decode_rgb`] on a file's bytes; `path` names it in errors. Bytes that are neither format
/// or do not decode are [`Corrupt`](ReadErrorKind::Corrupt) (the decoder's error as the
/// source); an image too large to hold or of a channel count it does not take is
/// [`Shape`](ReadErrorKind::Shape).
pub fn decode_rgb_bytes(bytes: &[u8], path: &str) -> Result<Rgb8, ReadError> {
    if bytes.starts_with(b"\xFF\xD8") {
        return decode_jpeg(bytes).map_err(|e| {
            e.at(path)
                .map_message(|m| format!("`{path}` is not a readable JPEG ({m})"))
        });
    }
    if !bytes.starts_with(b"\x89PNG") {
        return Err(ReadError::corrupt(
            path,
            format!("`{path}` is neither a PNG nor a JPEG image"),
        ));
    }
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut r = dec.read_info().map_err(|e| {
        let msg = format!("`{path}` is not a readable PNG ({e})");
        ReadError::new(png_error_kind(&e), path, msg).with_source(e)
    })?;
    let size = r
        .output_buffer_size()
        .ok_or_else(|| ReadError::shape(path, format!("`{path}`: image too large")))?;
    let mut buf = vec![0u8; size];
    let info = r.next_frame(&mut buf).map_err(|e| {
        let msg = format!("`{path}`: corrupt PNG data ({e})");
        ReadError::new(png_error_kind(&e), path, msg).with_source(e)
    })?;
    let (w, h) = (info.width, info.height);
    let px = (w * h) as usize;
    let data = match info.color_type.samples() {
        1 => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        2 => buf[..2 * px]
            .chunks_exact(2)
            .flat_map(|c| [c[0], c[0], c[0]])
            .collect(),
        3 => buf[..3 * px].to_vec(),
        4 => buf[..4 * px]
            .chunks_exact(4)
            .flat_map(|c| [c[0], c[1], c[2]])
            .collect(),
        n => {
            return Err(ReadError::shape(
                path,
                format!("`{path}`: {n} channels are not supported"),
            ))
        }
    };
    Ok(Rgb8 {
        width: w,
        height: h,
        data,
    })
}

/// The JPEG's pixels; errors name no file (the caller adds it).
fn decode_jpeg(bytes: &[u8]) -> Result<Rgb8, ReadError> {
    let mut d = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(bytes));
    let data = d
        .decode()
        .map_err(|e| ReadError::corrupt("", e.to_string()).with_source(e))?;
    let info = d
        .info()
        .ok_or_else(|| ReadError::corrupt("", "no image header"))?;
    let (w, h) = (info.width as u32, info.height as u32);
    let px = (w * h) as usize;
    let data = match data.len() / px.max(1) {
        3 => data,
        1 => data.iter().flat_map(|&g| [g, g, g]).collect(),
        4 => data
            .chunks_exact(4)
            .flat_map(|c| [c[0], c[1], c[2]])
            .collect(),
        _ => {
            return Err(ReadError::corrupt(
                "",
                format!("{} bytes for {w}x{h} pixels", data.len()),
            ))
        }
    };
    Ok(Rgb8 {
        width: w,
        height: h,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> String {
        format!("{}/../data/fixtures/{name}", env!("CARGO_MANIFEST_DIR"))
    }

    #[test]
    fn jpeg_and_png_decode_to_rgb() {
        // data/fixtures/gradient.jpg: (8x, 10y, 128) over 32 x 24, quality 95 (Pillow decodes
        // pixel (0, 0) as (0, 2, 125) and (31, 23) as (247, 228, 133)).
        let j = decode_rgb(&fixture("gradient.jpg")).unwrap();
        assert_eq!((j.width, j.height, j.data.len()), (32, 24, 32 * 24 * 3));
        let at = |x: usize, y: usize| &j.data[3 * (y * 32 + x)..3 * (y * 32 + x) + 3];
        for (got, want) in [(at(0, 0), [0u8, 2, 125]), (at(31, 23), [247, 228, 133])] {
            assert!(
                got.iter()
                    .zip(want)
                    .all(|(&a, b)| (a as i32 - b as i32).abs() <= 3),
                "{got:?} vs {want:?}"
            );
        }
        let g = decode_rgb(&fixture("gray.jpg")).unwrap();
        assert_eq!(g.data.len(), 32 * 24 * 3);
        assert!(g.data.chunks_exact(3).all(|c| c[0] == c[1] && c[1] == c[2]));
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.jpg");
        std::fs::write(&bad, b"\xFF\xD8\xFF\xE0 truncated").unwrap();
        let e = decode_rgb(bad.to_str().unwrap()).unwrap_err().to_string();
        assert!(
            e.contains("bad.jpg") && e.contains("not a readable JPEG"),
            "{e}"
        );
        std::fs::write(&bad, b"GIF89a").unwrap();
        assert!(decode_rgb(bad.to_str().unwrap())
            .unwrap_err()
            .to_string()
            .contains("neither a PNG nor a JPEG"));
    }
}

/// Which [`ReadErrorKind`] each failure of the image readers is, with the file and the error
/// underneath.
#[cfg(test)]
mod read_errors {
    use std::error::Error as _;

    use super::*;

    /// A 2 x 1 RGB PNG.
    fn png_rgb() -> Vec<u8> {
        encode_png(2, 1, PngPixels::Rgb8(&[7; 6])).unwrap()
    }

    #[test]
    fn a_missing_file_is_not_found_with_its_path_and_the_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing.png");
        let p = p.to_str().unwrap();
        for e in [read_bytes(p).unwrap_err(), decode_rgb(p).unwrap_err()] {
            assert_eq!((e.kind(), e.path()), (ReadErrorKind::NotFound, p));
            assert_eq!(e.to_string(), format!("image `{p}` does not exist"));
            let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
            assert_eq!(io.map(|io| io.kind()), Some(std::io::ErrorKind::NotFound));
        }
        // `image_size` looks first: no io error to keep.
        let e = image_size(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::NotFound, p));
        assert_eq!(e.to_string(), format!("image `{p}` does not exist"));
        assert!(e.source().is_none());
    }

    #[test]
    fn a_directory_is_an_io_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().to_str().unwrap();
        let e = read_bytes(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Io, p));
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        let io = io.expect("the io error");
        assert_eq!(e.to_string(), format!("cannot read `{p}`: {io}"));
    }

    #[test]
    fn garbage_and_truncated_images_are_corrupt_with_the_decoders_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.png");
        let p = p.to_str().unwrap();
        // A PNG signature, then garbage: the PNG decoder's error underneath.
        std::fs::write(p, b"\x89PNG garbage").unwrap();
        let e = decode_rgb(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, p));
        let png_e = e
            .source()
            .and_then(|s| s.downcast_ref::<png::DecodingError>());
        let png_e = png_e.expect("the PNG decoder's error");
        assert_eq!(
            e.to_string(),
            format!("`{p}` is not a readable PNG ({png_e})")
        );
        // The same file's header: imagesize's error underneath.
        let e = image_size(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, p));
        let ie = e
            .source()
            .and_then(|s| s.downcast_ref::<imagesize::ImageError>());
        let ie = ie.expect("imagesize's error");
        assert_eq!(
            e.to_string(),
            format!("`{p}` is not a readable image ({ie})")
        );
        // A PNG cut off inside its image data (16 x 16 pixels that do not compress).
        let px: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 37 % 251) as u8).collect();
        let whole = encode_png(16, 16, PngPixels::Rgb8(&px)).unwrap();
        assert!(decode_rgb_bytes(&whole, p).is_ok());
        let e = decode_rgb_bytes(&whole[..whole.len() / 2], p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, p));
        assert!(e.source().is_some_and(|s| s.is::<png::DecodingError>()));
        // A truncated JPEG: zune-jpeg's error underneath.
        let e = decode_rgb_bytes(b"\xFF\xD8\xFF\xE0 truncated", "t.jpg").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, "t.jpg"));
        let je = e.source().expect("zune-jpeg's error");
        assert_eq!(
            e.to_string(),
            format!("`t.jpg` is not a readable JPEG ({je})")
        );
        // Neither format (wrong magic): nothing underneath.
        let e = decode_rgb_bytes(b"GIF89a", "x.gif").unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, "x.gif"));
        assert!(e.source().is_none());
        assert_eq!(e.to_string(), "`x.gif` is neither a PNG nor a JPEG image");
    }

    #[test]
    fn an_empty_image_is_shape() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("empty.png");
        let p = p.to_str().unwrap();
        // A PNG header that says 0 x 0 (imagesize reads the size without checking it).
        let mut b = png_rgb();
        b[16..24].fill(0);
        std::fs::write(p, &b).unwrap();
        let e = image_size(p).unwrap_err();
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Shape, p));
        assert!(e.source().is_none());
        assert_eq!(
            e.to_string(),
            format!("`{p}`: the header says the image is empty")
        );
    }
}

#[cfg(test)]
mod encode_errors {
    use std::error::Error as _;

    use super::*;

    #[test]
    fn a_buffer_of_another_size_or_an_empty_image_is_refused_with_the_cause() {
        let e = encode_png(2, 2, PngPixels::Gray8(&[0; 3])).unwrap_err();
        assert!(matches!(
            e,
            PngError::Size {
                width: 2,
                height: 2
            }
        ));
        assert_eq!(e.to_string(), "encode_png: pixel buffer does not match 2x2");
        assert!(e.source().is_none());
        // The encoder refuses a zero-width image: its message, its error as the source.
        let e = encode_png(0, 3, PngPixels::Gray16(&[])).unwrap_err();
        let s = e
            .source()
            .and_then(|s| s.downcast_ref::<png::EncodingError>());
        let s = s.expect("the encoder's error is the source");
        assert_eq!(e.to_string(), s.to_string());
    }
}
