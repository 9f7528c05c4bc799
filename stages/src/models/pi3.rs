//! The `pi3` model of the `teacher` stage: images -> pi3 (burn, `ott3r-nn`) -> teacher views.
//!
//! Per sample: decode its views (PNG or JPEG), resize them all to the size the first view
//! picks (pi3's 255,000-pixel budget rule, or a fixed `WxH`) with PIL-exact LANCZOS, run the
//! model on `batch_size` samples at a time, and keep local points, confidence logits and
//! camera-to-world poses. Global points are not kept (`pose * local` recomputes them).

use std::path::Path;

use ott3r_geom::CamToWorld;
use ott3r_nn::device::Device;
use ott3r_nn::train::DType;
use ott3r_nn::{load_pi3_with_dtype, Pi3, Pi3Config};
use pipeline::stage::{StageError, StageResult};
use rayon::prelude::*;

use crate::io::image::decode_rgb;
use crate::io::preprocess::preprocess_views;
use crate::io::resolution::Resolution;
use crate::models::refine::{refine_sample, PoseRefine, RefineCounts};
use crate::tables::samples::SampleRow;
use crate::tables::views::TeacherView;

/// Loads pi3 with `config` (JSON; None = the released model) and `weights`.
pub fn load(
    config: Option<&Path>,
    weights: &Path,
    device: &Device,
    dtype: DType,
) -> StageResult<Pi3> {
    let cfg = match config {
        Some(p) => Pi3Config::from_file(p).map_err(StageError::from_source)?,
        None => Pi3Config::pi3(),
    };
    load_pi3_with_dtype(&cfg, weights, device, dtype).map_err(StageError::from_source)
}

/// One sample's views decoded and resized: `[N, 3, H, W]` plus (W, H) and source sizes.
struct Prepared {
    imgs: Vec<f32>,
    width: u32,
    height: u32,
    sources: Vec<(u32, u32)>,
}

fn prepare(s: &SampleRow, res: &Resolution) -> StageResult<Prepared> {
    let decoded: Vec<(Vec<u8>, u32, u32)> = s
        .images
        .par_iter()
        .enumerate()
        .map(|(k, p)| {
            decode_rgb(p)
                .map(|i| (i.data, i.width, i.height))
                .map_err(|e| {
                    StageError::with_source(format!("sample `{}` view {k}", s.sample_id), e)
                })
        })
        .collect::<Result<_, _>>()?;
    let sources = decoded.iter().map(|(_, w, h)| (*w, *h)).collect();
    let (imgs, width, height) = preprocess_views(&decoded, res)
        .map_err(|e| StageError::with_source(format!("sample `{}`", s.sample_id), e))?;
    Ok(Prepared {
        imgs,
        width,
        height,
        sources,
    })
}

/// Runs pi3 over `samples`, `batch` samples per forward pass (samples of one batch must share
/// view count and size; a batch is split where they do not). `done(views)` reports progress.
/// A sample whose images cannot be read fails the run, or with `skip` is left out and
/// returned with the reason as `(sample_id, reason)`. With `refine` the camera head's poses
/// of each sample are refined ([`crate::models::refine`]); the counts of what happened to its
/// view pairs are added to `refined`.
#[allow(clippy::too_many_arguments)]
pub fn run(
    model: &Pi3,
    model_name: &str,
    samples: &[SampleRow],
    res: &Resolution,
    batch: usize,
    skip: bool,
    refine: PoseRefine,
    refined: &mut RefineCounts,
    done: &(dyn Fn(u64) + Sync),
) -> StageResult<(Vec<TeacherView>, Vec<(String, String)>)> {
    let mut out = Vec::new();
    let mut rejected = Vec::new();
    // Sample k prepared, or (with `skip`) recorded as left out.
    let attempt =
        |k: usize, rejected: &mut Vec<(String, String)>| -> StageResult<Option<Prepared>> {
            match prepare(&samples[k], res) {
                Ok(p) => Ok(Some(p)),
                Err(e) if skip => {
                    done(samples[k].images.len() as u64);
                    rejected.push((samples[k].sample_id.clone(), e.to_string()));
                    Ok(None)
                }
                Err(e) => Err(e),
            }
        };
    let mut i = 0;
    while i < samples.len() {
        let Some(first) = attempt(i, &mut rejected)? else {
            i += 1;
            continue;
        };
        let mut group = vec![(i, first)];
        let mut j = i + 1;
        while group.len() < batch && j < samples.len() {
            let Some(p) = attempt(j, &mut rejected)? else {
                j += 1;
                continue;
            };
            let g0 = &group[0].1;
            if (p.width, p.height, p.sources.len()) != (g0.width, g0.height, g0.sources.len()) {
                // A different shape starts the next batch.
                break;
            }
            group.push((j, p));
            j += 1;
        }
        let (n, w, h) = (
            group[0].1.sources.len(),
            group[0].1.width as usize,
            group[0].1.height as usize,
        );
        let imgs: Vec<f32> = group
            .iter()
            .flat_map(|(_, p)| p.imgs.iter().copied())
            .collect();
        let o = model
            .forward_host(imgs, group.len(), n, h, w)
            .map_err(|e| {
                StageError::with_source(format!("sample `{}`", samples[i].sample_id), e)
            })?;
        let px = w * h;
        for (b, (si, p)) in group.iter().enumerate() {
            let s = &samples[*si];
            let start = out.len();
            for k in 0..n {
                let v = b * n + k;
                let lp = &o.local_points[v * px * 3..(v + 1) * px * 3];
                let pose = &o.camera_poses[v * 16..v * 16 + 12];
                let view = TeacherView {
                    sample_id: s.sample_id.clone(),
                    view: k as u32,
                    dataset: s.dataset.clone(),
                    scene: s.scene.clone(),
                    split: s.split.clone(),
                    strategy: s.strategy.clone(),
                    image: s.images[k].clone(),
                    frame: s.frames.get(k).copied().unwrap_or(k as u32),
                    width: w as u32,
                    height: h as u32,
                    image_width: p.sources[k].0,
                    image_height: p.sources[k].1,
                    local_points: lp.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                    conf: o.conf[v * px..(v + 1) * px].to_vec(),
                    pose: CamToWorld::from_row(&std::array::from_fn(|j| pose[j] as f64)),
                    model: model_name.into(),
                };
                view.check_finite()?;
                out.push(view);
            }
            if refine == PoseRefine::Photometric {
                refined.add(&refine_sample(&mut out[start..], &p.imgs));
            }
            done(n as u64);
        }
        i = j;
    }
    Ok((out, rejected))
}
