//! The frames of one scene as `export` writes them: every distinct image once, in one world
//! frame. Samples that share frames (the `chunks` sampling strategy) are chained into the first
//! sample's world by a robust Sim3 fitted on the shared frames' points (`chain.rs`); otherwise
//! (`align: none`) every sample is taken to be in one world already (ground truth, or a teacher
//! that saw the whole scene at once) and a frame seen twice keeps its first sample's prediction.
//!
//! [`Chainer`] places samples one at a time, in order of their first frame, and keeps only the
//! frames a later sample can still share, so a scene of any length streams through in the
//! memory of a few samples.

use std::collections::{HashMap, HashSet};

use nalgebra::{Matrix3, Vector3};

use crate::tables::manifest::Intrinsics;
use crate::tables::masks::ViewMask;
use ott3r_geom::{CamToWorld, Sim3, WorldToCam};

use super::chain::{robust_sim3, ChainError, ChainFit, OverlapPair};
use crate::tables::views::{NonFiniteError, TeacherView};

/// What is known of an exported frame besides its maps: enough for the camera files, the
/// frames table and the preview once the maps are written and dropped.
#[derive(Debug, Clone)]
pub struct FrameInfo {
    pub image: String,
    pub frame: u32,
    /// The sample and view its maps come from.
    pub sample_id: String,
    pub view: u32,
    pub width: u32,
    pub height: u32,
    pub image_width: u32,
    pub image_height: u32,
    pub pose: CamToWorld,
    /// The product of the Sim3 scales applied to this frame's sample when chaining (1 for the
    /// first sample).
    pub chain_scale: f64,
    /// Median relative residual of the Sim3 that chained this frame's sample onto the frames
    /// before it (`chain.rs`); None for the first sample and without `align: chunks`.
    pub chain_residual: Option<f64>,
}

impl FrameInfo {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// The export's frame order: by frame index, then image.
    pub fn order(&self) -> (u32, &str) {
        (self.frame, &self.image)
    }
}

/// One exported frame with its maps.
#[derive(Debug, Clone)]
pub struct Frame {
    pub info: FrameInfo,
    /// Camera-frame points, in the scene's (first sample's) units once chained.
    pub local_points: Vec<[f32; 3]>,
    /// sigmoid(confidence logit).
    pub conf: Vec<f32>,
    /// Pixels to export (the `filter` mask, or the confidence threshold).
    pub mask: Vec<bool>,
}

impl Frame {
    pub fn pixels(&self) -> usize {
        self.info.pixels()
    }
    /// World points of the kept pixels, with their pixel indices.
    pub fn world_points(&self) -> impl Iterator<Item = (usize, [f64; 3])> + '_ {
        self.mask
            .iter()
            .enumerate()
            .filter(|(_, &m)| m)
            .map(|(i, _)| (i, self.info.pose.apply(self.local_points[i])))
    }
}

/// How samples of a scene relate.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Align {
    /// All samples are in one world already; a frame seen twice keeps its first prediction.
    None,
    /// Chain samples (ordered by first frame) into the first one's world by a Sim3 fitted on
    /// the frames each shares with those already placed (`sample` with `strategy: chunks`).
    Chunks,
}

/// Why a sample's views cannot be placed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlaceError {
    #[error(transparent)]
    NonFinite(#[from] NonFiniteError),
    #[error("{label}: its filter mask is {mask_width}x{mask_height}, the view {width}x{height}")]
    MaskSize {
        label: String,
        mask_width: u32,
        mask_height: u32,
        width: u32,
        height: u32,
    },
    #[error("sample `{sample_id}` (first frame {first}) comes after a sample that starts later: samples must be placed in order of their first frame")]
    OutOfOrder { sample_id: String, first: u32 },
    #[error("sample `{0}` shares no frame with the samples before it in its scene: `align: chunks` needs samples from `strategy: chunks` (windows with `overlap`)")]
    NoSharedFrame(String),
    #[error("sample `{sample_id}`: chaining onto the frames before it: {source}")]
    Chaining {
        sample_id: String,
        #[source]
        source: OverlapError,
    },
}

/// Why the frames a sample shares with the placed ones give no chain link.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OverlapError {
    #[error("frame `{image}` has {width}x{height} maps in one sample and {other_width}x{other_height} in another")]
    MapSizes {
        image: String,
        width: u32,
        height: u32,
        other_width: u32,
        other_height: u32,
    },
    #[error("only {pixels} pixels have depth in both predictions of the {frames} shared frames (at least 3 needed)")]
    TooFewPixels { pixels: usize, frames: usize },
    #[error(transparent)]
    Chain(#[from] ChainError),
}

/// At most this many point pairs go into one Sim3 fit (a regular subsample of the overlap).
const MAX_FIT_PAIRS: usize = 60_000;

/// Places the samples of one scene one at a time (module doc).
pub struct Chainer {
    align: Align,
    conf_threshold: f32,
    /// Frames a later sample may still share (`align: chunks`), by image, as first placed.
    shareable: HashMap<String, Frame>,
    /// Every image placed so far.
    placed: HashSet<String>,
    /// (first frame, sample id) of the last sample placed: samples must come in this order.
    last: Option<(u32, String)>,
}

impl Chainer {
    pub fn new(align: Align, conf_threshold: f32) -> Self {
        Chainer {
            align,
            conf_threshold,
            shareable: HashMap::new(),
            placed: HashSet::new(),
            last: None,
        }
    }

    /// Places one sample's views (any order; `masks` maps (sample_id, view) to its `filter`
    /// mask, views without one keep the pixels with sigmoid(conf) > the threshold) and returns
    /// its frames not placed before, in the chain's world, in view order. Samples must come
    /// in order of (first frame, sample id).
    pub fn place(
        &mut self,
        views: Vec<TeacherView>,
        masks: &HashMap<(String, u32), ViewMask>,
    ) -> Result<Vec<Frame>, PlaceError> {
        let Some(first) = views.iter().map(|v| v.frame).min() else {
            return Ok(Vec::new());
        };
        let sample_id = views[0].sample_id.clone();
        let key = (first, sample_id.clone());
        if self.last.as_ref().is_some_and(|l| key < *l) {
            return Err(PlaceError::OutOfOrder { sample_id, first });
        }
        let mut views = views;
        views.sort_by_key(|v| v.view);
        let mut frames: Vec<Frame> = views
            .into_iter()
            .map(|v| to_frame(v, masks, self.conf_threshold))
            .collect::<Result<_, _>>()?;
        if self.align == Align::Chunks && self.last.is_some() {
            let shared: Vec<(&Frame, &Frame)> = frames
                .iter()
                .filter_map(|f| self.shareable.get(&f.info.image).map(|o| (f, o)))
                .collect();
            if shared.is_empty() {
                return Err(PlaceError::NoSharedFrame(sample_id));
            }
            let fit = fit_overlap(&shared).map_err(|source| PlaceError::Chaining {
                sample_id: sample_id.clone(),
                source,
            })?;
            for f in &mut frames {
                apply_sim3(f, &fit.sim);
                f.info.chain_residual = Some(fit.median_residual);
            }
        }
        self.last = Some(key);
        let mut new = Vec::new();
        for f in frames {
            if self.placed.insert(f.info.image.clone()) {
                if self.align == Align::Chunks {
                    self.shareable.insert(f.info.image.clone(), f.clone());
                }
                new.push(f);
            }
        }
        // Later samples start at `first` or after, so they cannot contain an earlier frame.
        self.shareable.retain(|_, f| f.info.frame >= first);
        Ok(new)
    }
}

/// Samples of one scene in the order [`Chainer`] takes them: by (first frame, sample id).
pub fn sample_order<'a>(samples: impl Iterator<Item = (&'a str, u32)>) -> Vec<String> {
    let mut first: HashMap<&str, u32> = HashMap::new();
    for (id, frame) in samples {
        let e = first.entry(id).or_insert(frame);
        *e = (*e).min(frame);
    }
    let mut order: Vec<(u32, &str)> = first.into_iter().map(|(id, f)| (f, id)).collect();
    order.sort();
    order.into_iter().map(|(_, id)| id.to_string()).collect()
}

fn to_frame(
    v: TeacherView,
    masks: &HashMap<(String, u32), ViewMask>,
    conf_threshold: f32,
) -> Result<Frame, PlaceError> {
    v.check_finite()?;
    let conf: Vec<f32> = v.conf.iter().map(|&c| 1.0 / (1.0 + (-c).exp())).collect();
    let mask = match masks.get(&(v.sample_id.clone(), v.view)) {
        Some(m) => {
            if m.mask.len() != v.pixels() {
                return Err(PlaceError::MaskSize {
                    label: v.label(),
                    mask_width: m.width,
                    mask_height: m.height,
                    width: v.width,
                    height: v.height,
                });
            }
            m.mask.clone()
        }
        None => conf
            .iter()
            .zip(&v.local_points)
            .map(|(&c, p)| c > conf_threshold && p[2] > 0.0)
            .collect(),
    };
    Ok(Frame {
        info: FrameInfo {
            pose: v.pose.with_nearest_rotation(),
            image: v.image,
            frame: v.frame,
            sample_id: v.sample_id,
            view: v.view,
            width: v.width,
            height: v.height,
            image_width: v.image_width,
            image_height: v.image_height,
            chain_scale: 1.0,
            chain_residual: None,
        },
        local_points: v.local_points,
        conf,
        mask,
    })
}

/// The Sim3 taking the new sample's world onto the placed frames' world (`chain.rs`), from the
/// pixels kept in both predictions of each shared frame (or, when the masks leave fewer than 3
/// such pixels, every pixel with positive depth in both: a weak chunk still gets chained),
/// weighted by the product of their confidences.
fn fit_overlap(shared: &[(&Frame, &Frame)]) -> Result<ChainFit, OverlapError> {
    for (new, old) in shared {
        if new.pixels() != old.pixels() {
            return Err(OverlapError::MapSizes {
                image: new.info.image.clone(),
                width: new.info.width,
                height: new.info.height,
                other_width: old.info.width,
                other_height: old.info.height,
            });
        }
    }
    let masked = |f: &Frame, i: usize| f.mask[i];
    let positive = |f: &Frame, i: usize| f.local_points[i][2] > 0.0;
    let mut last = 0;
    for keep in [&masked as &dyn Fn(&Frame, usize) -> bool, &positive] {
        let both = |a: &Frame, b: &Frame, i: usize| keep(a, i) && keep(b, i);
        let total: usize = shared
            .iter()
            .map(|(a, b)| (0..a.pixels()).filter(|&i| both(a, b, i)).count())
            .sum();
        let step = total.div_ceil(MAX_FIT_PAIRS).max(1);
        let mut pairs = Vec::new();
        let mut seen = 0usize;
        for (new, old) in shared {
            for i in (0..new.pixels()).filter(|&i| both(new, old, i)) {
                if seen.is_multiple_of(step) {
                    let q = old.local_points[i];
                    let range = (f64::from(q[0]).powi(2)
                        + f64::from(q[1]).powi(2)
                        + f64::from(q[2]).powi(2))
                    .sqrt();
                    pairs.push(OverlapPair {
                        src: new.info.pose.apply(new.local_points[i]),
                        dst: old.info.pose.apply(q),
                        range,
                        weight: f64::from(new.conf[i]) * f64::from(old.conf[i]),
                    });
                }
                seen += 1;
            }
        }
        last = pairs.len();
        // Pairs the teacher gave no confidence at all carry no weight: need 3 that count.
        if pairs.iter().filter(|p| p.weight > 0.0).count() < 3 {
            continue;
        }
        return Ok(robust_sim3(&pairs)?);
    }
    Err(OverlapError::TooFewPixels {
        pixels: last,
        frames: shared.len(),
    })
}

/// `x -> s R x + t` applied to a frame: its pose becomes `(R R_c, s R t_c + t)` and its local
/// points scale by `s`, so the camera stays rigid and the world points move exactly by the Sim3.
fn apply_sim3(f: &mut Frame, s: &Sim3) {
    let pose = &mut f.info.pose;
    *pose = CamToWorld {
        rotation: s.rotation * pose.rotation,
        translation: s.rotation * pose.translation * s.scale + s.translation,
    };
    let k = s.scale as f32;
    for p in &mut f.local_points {
        *p = [p[0] * k, p[1] * k, p[2] * k];
    }
    f.info.chain_scale *= s.scale;
}

/// The rigid transform that moves the world so `first` is the origin with identity rotation
/// (`gauge: first_camera`, the gauge most tools assume when poses come without a reference
/// frame). No scale change.
#[derive(Debug, Clone, Copy)]
pub struct FirstCameraGauge {
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
}

impl FirstCameraGauge {
    pub fn new(first: &CamToWorld) -> Self {
        let WorldToCam {
            rotation,
            translation,
        } = first.inverse();
        FirstCameraGauge {
            rotation,
            translation,
        }
    }
    pub fn apply(&self, pose: &CamToWorld) -> CamToWorld {
        CamToWorld {
            rotation: self.rotation * pose.rotation,
            translation: self.rotation * pose.translation + self.translation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// The frames of one scene, chained per `align`, ordered by frame index: [`Chainer`] over all
    /// of a scene's views at once, as the tests hold them.
    fn scene_frames(
        views: Vec<TeacherView>,
        masks: &HashMap<(String, u32), ViewMask>,
        conf_threshold: f32,
        align: Align,
    ) -> Result<Vec<Frame>, PlaceError> {
        let order = sample_order(views.iter().map(|v| (v.sample_id.as_str(), v.frame)));
        let mut by_sample: HashMap<String, Vec<TeacherView>> = HashMap::new();
        for v in views {
            by_sample.entry(v.sample_id.clone()).or_default().push(v);
        }
        let mut chain = Chainer::new(align, conf_threshold);
        let mut placed = Vec::new();
        for id in order {
            placed.extend(chain.place(by_sample.remove(&id).unwrap_or_default(), masks)?);
        }
        placed.sort_by(|a, b| a.info.order().cmp(&b.info.order()));
        Ok(placed)
    }

    /// A camera looking at a bumpy wall; `world` gives its truth.
    fn view(sample: &str, k: u32, frame: u32, pose: &CamToWorld, scale: f64) -> TeacherView {
        let (w, h) = (20u32, 12u32);
        let mut pts = Vec::new();
        for r in 0..h {
            for u in 0..w {
                let z = 2.0
                    + 0.3 * ((u as f64) * 0.7).sin()
                    + 0.1 * r as f64 / h as f64
                    + 0.05 * frame as f64;
                let (x, y) = ((u as f64 - 10.0) / 15.0 * z, (r as f64 - 6.0) / 15.0 * z);
                pts.push([(x * scale) as f32, (y * scale) as f32, (z * scale) as f32]);
            }
        }
        TeacherView {
            sample_id: sample.into(),
            view: k,
            dataset: "d".into(),
            scene: "s".into(),
            split: "test".into(),
            strategy: "chunk".into(),
            image: format!("img/{frame:03}.png"),
            frame,
            width: w,
            height: h,
            image_width: w,
            image_height: h,
            local_points: pts,
            conf: vec![3.0; (w * h) as usize],
            pose: *pose,
            model: "test".into(),
        }
    }

    fn truth(frame: u32) -> CamToWorld {
        let a = frame as f64 * 0.05;
        CamToWorld {
            rotation: *Rotation3::from_euler_angles(0.1 * a, a, -0.2 * a).matrix(),
            translation: Vector3::new(0.3 * a, -0.1 * a, 0.05 * a),
        }
    }

    #[test]
    fn chunks_in_their_own_gauge_and_scale_chain_back_to_the_truth() {
        // Chunk 0: frames 0..5 in the true world. Chunk 1: frames 3..8 in a world moved by a
        // Sim3 (scale 2.5), as a teacher run on that chunk alone would see it.
        let g = Sim3 {
            scale: 2.5,
            rotation: *Rotation3::from_euler_angles(0.4, -0.3, 0.9).matrix(),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let mut views = Vec::new();
        for (k, f) in (0..5).enumerate() {
            views.push(view("s/0000", k as u32, f, &truth(f), 1.0));
        }
        for (k, f) in (3..8).enumerate() {
            let t = truth(f);
            let moved = CamToWorld {
                rotation: g.rotation * t.rotation,
                translation: g.rotation * t.translation * g.scale + g.translation,
            };
            views.push(view("s/0001", k as u32, f, &moved, g.scale));
        }
        let frames = scene_frames(views, &HashMap::new(), 0.1, Align::Chunks).unwrap();
        assert_eq!(
            frames.iter().map(|f| f.info.frame).collect::<Vec<_>>(),
            (0..8).collect::<Vec<_>>()
        );
        for f in &frames {
            let t = truth(f.info.frame);
            let dr = (f.info.pose.rotation - t.rotation).abs().max();
            let dt = (f.info.pose.translation - t.translation).abs().max();
            assert!(
                dr < 1e-5 && dt < 1e-5,
                "frame {}: rotation off {dr}, translation off {dt}",
                f.info.frame
            );
            let expect = view("x", 0, f.info.frame, &t, 1.0).local_points;
            let dp = f
                .local_points
                .iter()
                .zip(&expect)
                .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0f32, f32::max))
                .fold(0.0, f32::max);
            assert!(dp < 1e-4, "frame {}: local points off {dp}", f.info.frame);
        }
        // Frames 3 and 4 come from the first chunk; 5.. were chained at 1 / 2.5.
        assert_eq!(frames[4].info.sample_id, "s/0000");
        assert!(
            (frames[7].info.chain_scale - 1.0 / 2.5).abs() < 1e-6,
            "{}",
            frames[7].info.chain_scale
        );
    }

    /// Chunks of `len` frames sharing `overlap`, each in its own Sim3 gauge, as a teacher run on
    /// each window alone gives them.
    fn chunked(len: u32, overlap: u32, chunks: u32) -> Vec<TeacherView> {
        let mut views = Vec::new();
        for c in 0..chunks {
            let a = c as f64;
            let g = Sim3 {
                scale: 1.0 + 0.3 * a,
                rotation: *Rotation3::from_euler_angles(0.2 * a, -0.1 * a, 0.3 * a).matrix(),
                translation: Vector3::new(a, -0.5 * a, 0.2 * a),
            };
            for (k, f) in (c * (len - overlap)..c * (len - overlap) + len).enumerate() {
                let t = truth(f);
                let moved = CamToWorld {
                    rotation: g.rotation * t.rotation,
                    translation: g.rotation * t.translation * g.scale + g.translation,
                };
                views.push(view(&format!("s/{c:04}"), k as u32, f, &moved, g.scale));
            }
        }
        views
    }

    #[test]
    fn the_chainer_keeps_only_the_frames_a_later_sample_can_share() {
        let views = chunked(5, 2, 4);
        let mut by: Vec<Vec<TeacherView>> = vec![Vec::new(); 4];
        for v in views {
            let c: usize = v.sample_id[2..].parse().unwrap();
            by[c].push(v);
        }
        let mut chain = Chainer::new(Align::Chunks, 0.1);
        let mut total = 0;
        for (c, vs) in by.clone().into_iter().enumerate() {
            let new = chain.place(vs, &HashMap::new()).unwrap();
            // The first chunk brings 5 frames, the others 3 each; the chain keeps the chunk's
            // frames from its first frame on (the next chunk starts inside it).
            assert_eq!(new.len(), if c == 0 { 5 } else { 3 });
            total += new.len();
            assert!(
                chain.shareable.len() <= 5,
                "{} frames held after chunk {c}",
                chain.shareable.len()
            );
            for f in &new {
                let t = truth(f.info.frame);
                assert!(
                    (f.info.pose.translation - t.translation).abs().max() < 1e-5,
                    "frame {}",
                    f.info.frame
                );
                assert_eq!(f.info.chain_residual.is_some(), c > 0);
            }
        }
        assert_eq!(total, 14);
        // Out of order is an error naming the sample.
        let e = chain
            .place(by[1].clone(), &HashMap::new())
            .unwrap_err()
            .to_string();
        assert!(e.contains("`s/0001`") && e.contains("order"), "{e}");
    }

    #[test]
    fn flying_pixels_in_the_overlap_do_not_bend_the_chain() {
        // Chunk 1's copy of the shared frames has a block of pixels 2x too deep (a depth edge
        // it got wrong) with full confidence: a fifth of the overlap.
        let mut views = chunked(6, 3, 2);
        for v in views
            .iter_mut()
            .filter(|v| v.sample_id == "s/0001" && v.frame < 6)
        {
            for p in v.local_points.iter_mut().take(48) {
                *p = [p[0] * 2.0, p[1] * 2.0, p[2] * 2.0];
            }
        }
        let frames = scene_frames(views, &HashMap::new(), 0.1, Align::Chunks).unwrap();
        for f in frames.iter().filter(|f| f.info.frame >= 6) {
            let t = truth(f.info.frame);
            let dt = (f.info.pose.translation - t.translation).abs().max();
            let dr = (f.info.pose.rotation - t.rotation).abs().max();
            assert!(
                dt < 1e-3 && dr < 1e-3,
                "frame {}: translation off {dt}, rotation off {dr}",
                f.info.frame
            );
            assert!(
                f.info.chain_residual.unwrap() < 1e-3,
                "{:?}",
                f.info.chain_residual
            );
        }
    }

    #[test]
    fn a_chunk_that_disagrees_with_the_one_before_has_a_large_residual() {
        // Chunk 1 got the shared frames' depth wrong everywhere, by 0.5-2x at random.
        let mut views = chunked(6, 3, 2);
        let mut rng = crate::rng::Rng::new(1);
        for v in views
            .iter_mut()
            .filter(|v| v.sample_id == "s/0001" && v.frame < 6)
        {
            for p in v.local_points.iter_mut() {
                let k = rng.uniform(0.5, 2.0) as f32;
                *p = [p[0] * k, p[1] * k, p[2] * k];
            }
        }
        let frames = scene_frames(views, &HashMap::new(), 0.1, Align::Chunks).unwrap();
        let r = frames.iter().find_map(|f| f.info.chain_residual).unwrap();
        assert!(r > super::super::DISAGREEING_LINK, "residual {r}");
        // The consistent chunks of the other tests stay far below it.
        let frames = scene_frames(chunked(6, 3, 2), &HashMap::new(), 0.1, Align::Chunks).unwrap();
        assert!(frames
            .iter()
            .filter_map(|f| f.info.chain_residual)
            .all(|r| r < 1e-6));
    }

    #[test]
    fn chunks_without_shared_frames_are_an_error_naming_the_sample() {
        let views = vec![
            view("s/0000", 0, 0, &truth(0), 1.0),
            view("s/0001", 0, 5, &truth(5), 1.0),
        ];
        let e = scene_frames(views.clone(), &HashMap::new(), 0.1, Align::Chunks)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`s/0001`") && e.contains("strategy: chunks"),
            "{e}"
        );
        // Without alignment they are simply two frames.
        assert_eq!(
            scene_frames(views, &HashMap::new(), 0.1, Align::None)
                .unwrap()
                .len(),
            2
        );
    }

    #[test]
    fn first_camera_gauge_is_the_identity_and_keeps_relative_poses() {
        let views: Vec<_> = (0..3)
            .map(|f| view("s/0000", f, f, &truth(f + 4), 1.0))
            .collect();
        let mut frames = scene_frames(views, &HashMap::new(), 0.1, Align::None).unwrap();
        let rel = |a: &CamToWorld, b: &CamToWorld| a.rotation.transpose() * b.rotation;
        let before = rel(&frames[1].info.pose, &frames[2].info.pose);
        let g = FirstCameraGauge::new(&frames[0].info.pose);
        for f in &mut frames {
            f.info.pose = g.apply(&f.info.pose);
        }
        assert!(
            (frames[0].info.pose.rotation - Matrix3::identity())
                .abs()
                .max()
                < 1e-12
        );
        assert!(frames[0].info.pose.translation.norm() < 1e-12);
        assert!(
            (rel(&frames[1].info.pose, &frames[2].info.pose) - before)
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn the_confidence_threshold_applies_without_a_filter_mask() {
        let mut v = view("s/0000", 0, 0, &truth(0), 1.0);
        v.conf[0] = -5.0; // sigmoid ~ 0.007
        let frames = scene_frames(vec![v], &HashMap::new(), 0.1, Align::None).unwrap();
        assert!(!frames[0].mask[0] && frames[0].mask[1]);
    }
}

/// An exported frame once its maps are written (what `scene` hands to `preview` and
/// `nerfstudio`; here so that they do not import `scene`).
#[derive(Debug, Clone)]
pub struct Placed {
    pub info: FrameInfo,
    /// Pinhole fitted to its kept pixels, at the maps' resolution.
    pub k: Intrinsics,
    /// File stem of its per-frame files.
    pub name: String,
    /// Kept pixels.
    pub points: u64,
    /// Median depth of the kept pixels (the preview pulls its camera back by half of it).
    pub median_depth: Option<f64>,
}
