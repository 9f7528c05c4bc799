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
