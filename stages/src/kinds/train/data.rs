//! What the steps and validations read from the cache: which samples (training, validation,
//! selection), which of their views, and the micro-batches built from them.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use ott3r_nn::train::Batch;
use pipeline::stage::{StageError, StageResult};

use super::params::TrainParams;
use crate::io::image::decode_rgb;
use crate::io::preprocess::{resize_lanczos_u8, to_chw_f32};
use crate::rng::Rng;
use crate::tables::cache::{CacheReader, CachedSample};

/// A sample with the views a batch takes from it, in their order.
pub(super) type Picked = (CachedSample, Vec<usize>);

/// The sample ids one run reads.
pub(super) struct SampleIds {
    /// `split` and `where`.
    pub(super) train: Vec<String>,
    /// The first `val_samples` of `val_split`.
    pub(super) val: Vec<String>,
    /// The first `select_samples` of `select_split`; empty without selection.
    pub(super) sel: Vec<String>,
}

fn split_is(split: &str) -> String {
    format!("split = '{}'", split.replace('\'', "''"))
}

/// The training, validation and selection sample ids.
pub(super) fn select_samples(p: &TrainParams, cache: &CacheReader) -> StageResult<SampleIds> {
    let err = StageError::new;
    let mut pred = split_is(&p.split);
    if let Some(w) = &p.where_ {
        pred = format!("({pred}) AND ({w})");
    }
    let train = cache.select(&pred)?;
    if train.is_empty() {
        return Err(err(format!(
            "no training samples in the cache match `{pred}`"
        )));
    }
    let val: Vec<String> = cache
        .select(&split_is(&p.val_split))?
        .into_iter()
        .take(p.val_samples)
        .collect();
    let sel = match &p.select_split {
        None => Vec::new(),
        Some(split) => {
            let ids: Vec<String> = cache
                .select(&split_is(split))?
                .into_iter()
                .take(p.select_samples.unwrap_or(p.val_samples))
                .collect();
            if ids.is_empty() {
                return Err(err(format!(
                    "`select_split: {split}`: the cache has no samples of that split (`sample`'s `holdout_tail` makes one)"
                )));
            }
            ids
        }
    };
    Ok(SampleIds { train, val, sel })
}

/// Enough views in every training sample, and maps a student with `patch`-pixel patches can
/// tile.
pub(super) fn check_sizes(
    p: &TrainParams,
    patch: usize,
    cache: &CacheReader,
    train_ids: &[String],
) -> StageResult<()> {
    let min_views = train_ids
        .iter()
        .filter_map(|id| cache.entry(id))
        .map(|e| e.views as usize)
        .min()
        .unwrap_or(0);
    if p.views > min_views {
        return Err(StageError::new(format!(
            "`views: {}` but the smallest training sample has {min_views} views",
            p.views
        )));
    }
    // A cache at a size the student cannot tile (a ground-truth teacher at the depth maps'
    // own 640x480) fails here with the way out, not at the first step.
    if let Some(first) = train_ids.first() {
        let s = cache.read_sample(first)?;
        let (w, h) = (s.views[0].maps.width, s.views[0].maps.height);
        if w % patch != 0 || h % patch != 0 {
            return Err(StageError::new(format!(
                "the cache's maps are {w}x{h} (sample `{first}`), not a multiple of the student's {patch}-pixel patch: give the teacher a `resolution` (e.g. `resolution: 224x168`; `ground_truth` resamples its depth to it)"
            )));
        }
    }
    Ok(())
}

/// Validation samples: fixed views 0..views.
pub(super) fn val_samples(
    p: &TrainParams,
    cache: &CacheReader,
    val_ids: &[String],
) -> StageResult<Vec<Picked>> {
    val_ids
        .iter()
        .map(|id| {
            cache.read_sample(id).map(|s| {
                let k = p.val_views.unwrap_or(p.views).min(s.views.len());
                (s, (0..k).collect())
            })
        })
        .collect::<Result<_, _>>()
        .map_err(StageError::from)
}

/// `views` distinct view indices of a sample with `total` views, in random order.
pub(super) fn pick_views(rng: &mut Rng, total: usize, views: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..total).collect();
    for i in (1..idx.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        idx.swap(i, j);
    }
    idx.truncate(views);
    idx
}

/// Decoded, resized source images by path and size: the demo revisits them every epoch.
#[derive(Default)]
pub(super) struct Images(Mutex<HashMap<String, Arc<Vec<f32>>>>);

impl Images {
    /// The image at the cache's map size, [3, H, W] in [0, 1].
    fn get(&self, path: &str, w: usize, h: usize) -> StageResult<Arc<Vec<f32>>> {
        let poisoned = |_| StageError::new("image cache poisoned");
        let key = format!("{path}@{w}x{h}");
        if let Some(v) = self.0.lock().map_err(poisoned)?.get(&key) {
            return Ok(v.clone());
        }
        let img = decode_rgb(path)?;
        let px = if (img.width as usize, img.height as usize) == (w, h) {
            img.data
        } else {
            resize_lanczos_u8(&img.data, img.width, img.height, 3, w as u32, h as u32)
        };
        let v = Arc::new(to_chw_f32(&px, w as u32, h as u32));
        self.0.lock().map_err(poisoned)?.insert(key, v.clone());
        Ok(v)
    }

    /// A micro-batch from samples with the given view choices.
    pub(super) fn batch(&self, samples: &[Picked]) -> StageResult<Batch> {
        let (w, h) = (
            samples[0].0.views[0].maps.width,
            samples[0].0.views[0].maps.height,
        );
        let n = samples[0].1.len();
        let mut b = Batch {
            b: samples.len(),
            n,
            h,
            w,
            imgs: Vec::new(),
            local_points: Vec::new(),
            conf: Vec::new(),
            mask: Vec::new(),
            poses: Vec::new(),
        };
        for (s, views) in samples {
            for &k in views {
                let v = &s.views[k];
                if (v.maps.width, v.maps.height) != (w, h) {
                    return Err(StageError::new(format!("sample `{}` view {k} is {}x{}, the batch is {w}x{h} (batch_size > 1 needs one size)", s.sample_id, v.maps.width, v.maps.height)));
                }
                b.imgs.extend_from_slice(&self.get(&v.meta.image, w, h)?);
                b.local_points.extend(v.maps.local_points.iter().flatten());
                b.conf.extend_from_slice(&v.maps.conf);
                b.mask.extend_from_slice(&v.maps.mask);
                b.poses
                    .extend(v.meta.pose.to_row().iter().map(|&x| x as f32));
                b.poses.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
            }
        }
        Ok(b)
    }
}
