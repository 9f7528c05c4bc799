//! Reading images named by manifests: local paths or object-store URLs (`s3://...`).

use std::collections::HashMap;
use std::sync::Mutex;

use pipeline::store::Store;

/// Opens a store per URL base (`s3://bucket`) once per process.
fn store_for(url: &str) -> Result<(Store, String), String> {
    static STORES: Mutex<Option<HashMap<String, Store>>> = Mutex::new(None);
    let (scheme, rest) = url.split_once("://").ok_or_else(|| format!("`{url}` is not a URL"))?;
    let (bucket, key) = rest.split_once('/').ok_or_else(|| format!("`{url}` names no object"))?;
    let base = format!("{scheme}://{bucket}");
    let mut g = STORES.lock().map_err(|_| "store cache poisoned".to_string())?;
    let map = g.get_or_insert_with(HashMap::new);
    if !map.contains_key(&base) {
        map.insert(base.clone(), Store::open(&base).map_err(|e| e.to_string())?);
    }
    Ok((map[&base].clone(), key.to_string()))
}

/// The whole file.
pub fn read_bytes(path: &str) -> Result<Vec<u8>, String> {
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

/// Decodes a PNG image (grey, grey+alpha, RGB or RGBA, 8 or 16 bit) to 8-bit RGB.
pub fn decode_rgb(path: &str) -> Result<Rgb8, String> {
    let bytes = read_bytes(path)?;
    if !bytes.starts_with(b"\x89PNG") {
        return Err(format!("`{path}`: only PNG images can be decoded in this build (convert JPEGs to PNG)"));
    }
    let mut dec = png::Decoder::new(std::io::Cursor::new(&bytes[..]));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut r = dec.read_info().map_err(|e| format!("`{path}` is not a readable PNG ({e})"))?;
    let mut buf = vec![0u8; r.output_buffer_size().ok_or_else(|| format!("`{path}`: image too large"))?];
    let info = r.next_frame(&mut buf).map_err(|e| format!("`{path}`: corrupt PNG data ({e})"))?;
    let (w, h) = (info.width, info.height);
    let px = (w * h) as usize;
    let ch = info.color_type.samples();
    let data = match ch {
        1 => buf[..px].iter().flat_map(|&g| [g, g, g]).collect(),
        2 => buf[..2 * px].chunks_exact(2).flat_map(|c| [c[0], c[0], c[0]]).collect(),
        3 => buf[..3 * px].to_vec(),
        4 => buf[..4 * px].chunks_exact(4).flat_map(|c| [c[0], c[1], c[2]]).collect(),
        n => return Err(format!("`{path}`: {n} channels are not supported")),
    };
    Ok(Rgb8 { width: w, height: h, data })
}
