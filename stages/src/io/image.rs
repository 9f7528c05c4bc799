//! Reading images named by manifests: local paths or object-store URLs (`s3://...`).

use std::collections::HashMap;
use std::sync::Mutex;

use pipeline::store::Store;

/// Opens a store per URL base (`s3://bucket`) once per process.
fn store_for(url: &str) -> Result<(Store, String), String> {
    static STORES: Mutex<Option<HashMap<String, Store>>> = Mutex::new(None);
    let (scheme, rest) = url
        .split_once("://")
        .ok_or_else(|| format!("`{url}` is not a URL"))?;
    let (bucket, key) = rest
        .split_once('/')
        .ok_or_else(|| format!("`{url}` names no object"))?;
    let base = format!("{scheme}://{bucket}");
    let mut g = STORES
        .lock()
        .map_err(|_| "store cache poisoned".to_string())?;
    let map = g.get_or_insert_with(HashMap::new);
    if !map.contains_key(&base) {
        map.insert(base.clone(), Store::open(&base).map_err(|e| e.to_string())?);
    }
    Ok((map[&base].clone(), key.to_string()))
}

/// The whole file. `path` as a table names it: relative paths are files of the workdir
/// (`pipeline::filehash::resolve`).
pub fn read_bytes(path: &str) -> Result<Vec<u8>, String> {
    let path = &pipeline::filehash::resolve(path);
    if path.contains("://") {
        let (store, key) = store_for(path)?;
        return match store.get(&key).map_err(|e| e.to_string())? {
            Some(b) => Ok(b.to_vec()),
            None => Err(format!("image `{path}` does not exist")),
        };
    }
    std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            format!("image `{path}` does not exist")
        } else {
            format!("cannot read `{path}`: {e}")
        }
    })
}

/// Width and height from the image header (PNG, JPEG, WebP, ... ; no decode).
pub fn image_size(path: &str) -> Result<(u32, u32), String> {
    let path = &pipeline::filehash::resolve(path);
    let size = if path.contains("://") {
        let b = read_bytes(path)?;
        imagesize::blob_size(&b)
    } else {
        if !std::path::Path::new(path).is_file() {
            return Err(format!("image `{path}` does not exist"));
        }
        imagesize::size(path)
    };
    match size {
        Ok(s) if s.width > 0 && s.height > 0 => Ok((s.width as u32, s.height as u32)),
        Ok(_) => Err(format!("`{path}`: the header says the image is empty")),
        Err(e) => Err(format!("`{path}` is not a readable image ({e})")),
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

/// A PNG file of `w` x `h` pixels.
pub fn encode_png(w: u32, h: u32, px: PngPixels<'_>) -> Result<Vec<u8>, String> {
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
        _ => return Err(format!("encode_png: pixel buffer does not match {w}x{h}")),
    };
    let mut out = Vec::new();
    {
        let mut e = png::Encoder::new(&mut out, w, h);
        e.set_color(color);
        e.set_depth(depth);
        let mut wr = e.write_header().map_err(|e| e.to_string())?;
        wr.write_image_data(&bytes).map_err(|e| e.to_string())?;
    }
    Ok(out)
}

/// Decodes a PNG (grey, grey+alpha, RGB or RGBA, 8 or 16 bit) or JPEG image to 8-bit RGB.
pub fn decode_rgb(path: &str) -> Result<Rgb8, String> {
    let bytes = read_bytes(path)?;
    decode_rgb_bytes(&bytes, path)
}

/// [`decode_rgb`] on a file's bytes; `path` names it in errors.
pub fn decode_rgb_bytes(bytes: &[u8], path: &str) -> Result<Rgb8, String> {
    if bytes.starts_with(b"\xFF\xD8") {
        return decode_jpeg(bytes).map_err(|e| format!("`{path}` is not a readable JPEG ({e})"));
    }
    if !bytes.starts_with(b"\x89PNG") {
        return Err(format!("`{path}` is neither a PNG nor a JPEG image"));
    }
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut r = dec
        .read_info()
        .map_err(|e| format!("`{path}` is not a readable PNG ({e})"))?;
    let mut buf = vec![
        0u8;
        r.output_buffer_size()
            .ok_or_else(|| format!("`{path}`: image too large"))?
    ];
    let info = r
        .next_frame(&mut buf)
        .map_err(|e| format!("`{path}`: corrupt PNG data ({e})"))?;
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
        n => return Err(format!("`{path}`: {n} channels are not supported")),
    };
    Ok(Rgb8 {
        width: w,
        height: h,
        data,
    })
}

fn decode_jpeg(bytes: &[u8]) -> Result<Rgb8, String> {
    let mut d = zune_jpeg::JpegDecoder::new(std::io::Cursor::new(bytes));
    let data = d.decode().map_err(|e| e.to_string())?;
    let info = d.info().ok_or("no image header")?;
    let (w, h) = (info.width as u32, info.height as u32);
    let px = (w * h) as usize;
    let data = match data.len() / px.max(1) {
        3 => data,
        1 => data.iter().flat_map(|&g| [g, g, g]).collect(),
        4 => data
            .chunks_exact(4)
            .flat_map(|c| [c[0], c[1], c[2]])
            .collect(),
        _ => return Err(format!("{} bytes for {w}x{h} pixels", data.len())),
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
        let e = decode_rgb(bad.to_str().unwrap()).unwrap_err();
        assert!(
            e.contains("bad.jpg") && e.contains("not a readable JPEG"),
            "{e}"
        );
        std::fs::write(&bad, b"GIF89a").unwrap();
        assert!(decode_rgb(bad.to_str().unwrap())
            .unwrap_err()
            .contains("neither a PNG nor a JPEG"));
    }
}
