//! The rules across CSVs, checked once every CSV's part is in: an image is listed once and a
//! scene's rows are in one CSV.

use std::collections::HashMap;

use arrow::array::{StringArray, UInt64Array};
use pipeline::dataset::Dataset;
use pipeline::stage::{StageError, StageResult};

/// The rules across CSVs that no CSV's part can check alone: an image is listed once, and a
/// scene's rows are in one CSV (frames without a `frame` column are numbered within their
/// CSV). Both are errors in either `on_error` mode: which of two files keeps a row is not a
/// choice a row-level `skip` can make.
pub(super) fn across_csvs(m: &Dataset) -> StageResult<()> {
    let what = m.name();
    // Pass 1 over three columns, keyed by 64-bit hashes (a 667K-row manifest: no string
    // copies); a hash seen twice is confirmed on the strings in pass 2, which also reads
    // where the rows came from for the message.
    use std::hash::BuildHasher;
    let rs = std::hash::RandomState::new();
    let mut images: HashMap<u64, usize> = HashMap::with_capacity(m.num_rows() as usize);
    let mut scenes: HashMap<u64, usize> = HashMap::new();
    let mut suspects: Vec<usize> = Vec::new();
    for part in 0..m.num_parts() {
        let t = m.read_part_columns(part, &["image", "scene", "dataset"])?;
        let mut seen_here: std::collections::HashSet<u64> = std::collections::HashSet::new();
        for b in &t.batches {
            let image = crate::tables::columns::col::<StringArray>(b, "image", &what)?;
            let scene = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
            let dataset = crate::tables::columns::col::<StringArray>(b, "dataset", &what)?;
            for i in 0..b.num_rows() {
                let hi = rs.hash_one(image.value(i));
                if images.insert(hi, part).is_some() {
                    suspects.push(part);
                }
                let hs = rs.hash_one((dataset.value(i), scene.value(i)));
                if seen_here.insert(hs) {
                    if let Some(p0) = scenes.insert(hs, part) {
                        if p0 != part {
                            suspects.push(part);
                        }
                    }
                }
            }
        }
    }
    if suspects.is_empty() {
        return Ok(());
    }
    // Pass 2 (only when something looks wrong): every row with its strings.
    let mut images: HashMap<String, (String, u64)> = HashMap::new();
    let mut scenes: HashMap<(String, String), (usize, String)> = HashMap::new();
    let mut problems: Vec<String> = Vec::new();
    let mut count = 0usize;
    for part in 0..m.num_parts() {
        let t = m.read_part_columns(part, &["image", "scene", "dataset", "source", "line"])?;
        for b in &t.batches {
            let image = crate::tables::columns::col::<StringArray>(b, "image", &what)?;
            let scene = crate::tables::columns::col::<StringArray>(b, "scene", &what)?;
            let dataset = crate::tables::columns::col::<StringArray>(b, "dataset", &what)?;
            let source = crate::tables::columns::col::<StringArray>(b, "source", &what)?;
            let line = crate::tables::columns::col::<UInt64Array>(b, "line", &what)?;
            for i in 0..b.num_rows() {
                let (img, src, ln) = (image.value(i), source.value(i), line.value(i));
                if let Some((s0, l0)) = images.get(img) {
                    count += 1;
                    if problems.len() < 20 {
                        problems.push(format!(
                            "{src}:{ln}: image `{img}` is also listed at {s0}:{l0}"
                        ));
                    }
                } else {
                    images.insert(img.to_string(), (src.to_string(), ln));
                }
                let key = (dataset.value(i).to_string(), scene.value(i).to_string());
                match scenes.get(&key) {
                    Some((p0, s0)) if *p0 != part => {
                        count += 1;
                        if problems.len() < 20 {
                            problems.push(format!(
                                "{src}:{ln}: scene `{}` of dataset `{}` also has rows in {s0}",
                                key.1, key.0
                            ));
                        }
                        // Said once per pair of files.
                        scenes.insert(key, (part, src.to_string()));
                    }
                    Some(_) => {}
                    None => {
                        scenes.insert(key, (part, src.to_string()));
                    }
                }
            }
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let mut msg = format!(
        "{count} rows break the rules across CSVs (an image is listed once; a scene's rows are \
         in one CSV; `on_error: skip` does not apply: fix the CSVs):"
    );
    for p in &problems {
        msg.push_str(&format!("\n  {p}"));
    }
    if count > problems.len() {
        msg.push_str(&format!("\n  ... and {} more", count - problems.len()));
    }
    Err(StageError::new(msg))
}
