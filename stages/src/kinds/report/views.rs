//! The depth and confidence grids of an export input: a few of its frames as `[image | depth |
//! confidence | error]` tiles, from the files the export wrote, the error against a
//! ground-truth manifest input where there is one.

use std::collections::HashMap;

use arrow::array::StringArray;
use pipeline::dataset::Table;
use pipeline::stage::{Context as _, StageContext, StageError, StageResult};

use super::plot;
use crate::tables::manifest::ManifestRow;

/// Up to four frames (evenly spread) of an export's first scene as `[image | depth |
/// confidence]` rows, from the files the export wrote.
pub(super) fn export_views(
    ctx: &StageContext,
    stage: &str,
    t: &Table,
    truth: &HashMap<String, ManifestRow>,
) -> StageResult<Vec<u8>> {
    use crate::tables::columns::col;
    let what = format!("`{stage}.frames`");
    let mut rows: Vec<(String, String, String)> = Vec::new();
    for b in &t.batches {
        let (f, n, im) = (
            col::<StringArray>(b, "folder", &what)?,
            col::<StringArray>(b, "name", &what)?,
            col::<StringArray>(b, "image", &what)?,
        );
        rows.extend((0..b.num_rows()).map(|i| {
            (
                f.value(i).to_string(),
                n.value(i).to_string(),
                im.value(i).to_string(),
            )
        }));
    }
    let Some(first) = rows.first().map(|r| r.0.clone()) else {
        return Err(StageError::new(format!("{what} has no frames")));
    };
    let rows: Vec<&(String, String, String)> = rows.iter().filter(|r| r.0 == first).collect();
    let k = rows.len().min(4);
    let mut tiles = Vec::new();
    for j in 0..k {
        let (folder, name, image) = rows[if k == 1 {
            0
        } else {
            j * (rows.len() - 1) / (k - 1)
        }];
        let get = |rel: String| -> StageResult<bytes::Bytes> {
            let key = format!("{stage}/{folder}/{rel}");
            ctx.store
                .get(&key)?
                .ok_or_else(|| StageError::new(format!("`{}` is missing", ctx.store.display(&key))))
        };
        let d = crate::io::depth::depth_from_bytes(
            &get(format!("depth/{name}.npy"))?,
            &format!("{folder}/depth/{name}.npy"),
        )?;
        let c = crate::io::image::decode_rgb_bytes(
            &get(format!("confidence/{name}.png"))?,
            &format!("{folder}/confidence/{name}.png"),
        )?;
        let (w, h) = (d.width as usize, d.height as usize);
        let rgb: Vec<u8> = match crate::io::image::decode_rgb(image) {
            Ok(im) => (0..w * h)
                .flat_map(|i| im.nearest(i % w, i / w, w, h))
                .collect(),
            Err(_) => vec![128; 3 * w * h],
        };
        let conf: Vec<f32> = c
            .data
            .chunks_exact(3)
            .map(|p| p[0] as f32 / 255.0)
            .collect();
        let error = match truth.get(image).and_then(|r| r.depth.clone()) {
            Some(p) => Some(depth_error(
                &d.metres,
                w,
                h,
                &crate::io::depth::read_depth(&p)?,
            )),
            None => None,
        };
        tiles.push(plot::ViewTiles {
            width: w,
            height: h,
            rgb,
            depth: d.metres,
            conf,
            error,
        });
    }
    plot::views_grid(&tiles).context(what)
}

/// |s d - g| / g per map pixel, with g the ground-truth pixel under the map pixel's centre (as
/// `eval` samples it) and s = median(g) / median(d) over pixels with both (eval's median
/// scaling); NaN where either is missing.
fn depth_error(pred: &[f32], w: usize, h: usize, gt: &crate::io::depth::DepthMap) -> Vec<f32> {
    let (w0, h0) = (gt.width as usize, gt.height as usize);
    let g: Vec<f32> = (0..w * h)
        .map(|i| {
            let (su, sr) = crate::io::depth::pixel_under_centre(i % w, i / w, (w, h), (w0, h0));
            gt.metres[sr * w0 + su]
        })
        .collect();
    let both: Vec<usize> = (0..w * h)
        .filter(|&i| pred[i] > 0.0 && g[i] > 0.0)
        .collect();
    if both.is_empty() {
        return vec![f32::NAN; w * h];
    }
    let median = |mut v: Vec<f32>| {
        let m = v.len() / 2;
        *v.select_nth_unstable_by(m, f32::total_cmp).1
    };
    let s = median(both.iter().map(|&i| g[i]).collect())
        / median(both.iter().map(|&i| pred[i]).collect());
    (0..w * h)
        .map(|i| {
            if pred[i] > 0.0 && g[i] > 0.0 {
                (s * pred[i] - g[i]).abs() / g[i]
            } else {
                f32::NAN
            }
        })
        .collect()
}
