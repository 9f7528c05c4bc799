//! The frames of one scene as `export` writes them: every distinct image once, in one world
//! frame. Samples that share frames (the `chunks` sampling strategy) are chained into the first
//! sample's world by a Sim3 fitted on the shared frames' points; otherwise (`align: none`) every
//! sample is taken to be in one world already (ground truth, or a teacher that saw the whole
//! scene at once) and a frame seen twice keeps its first sample's prediction.

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};

use crate::filter::ViewMask;
use crate::manifest::PoseC2W;
use crate::metrics::umeyama::{umeyama, Sim3};
use crate::views::TeacherView;

/// Camera-to-world rigid transform in f64: `x_world = rotation * x_cam + translation`
/// (OpenCV camera axes: x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CamToWorld {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl CamToWorld {
    /// From the row-major `[R | t]` of the teacher's and the manifest's pose columns. The
    /// rotation is snapped to the nearest proper rotation (SVD, f64): a network's f32 rotation
    /// is orthonormal only to ~1e-7, and exports (quaternions, inverses) need an exact one.
    pub fn from_pose(p: &PoseC2W) -> Self {
        let m = Matrix3::from_fn(|i, j| p[4 * i + j]);
        CamToWorld { rotation: nearest_rotation(&m), translation: Vector3::new(p[3], p[7], p[11]) }
    }
    pub fn to_pose(&self) -> PoseC2W {
        let m = self.matrix();
        std::array::from_fn(|k| m[k / 4][k % 4])
    }
    pub fn apply(&self, p: [f32; 3]) -> [f64; 3] {
        let q = self.rotation * Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) + self.translation;
        [q.x, q.y, q.z]
    }
    /// `[R | t]` as a 4x4 row-major matrix.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let (r, t) = (&self.rotation, &self.translation);
        [[r[(0, 0)], r[(0, 1)], r[(0, 2)], t.x], [r[(1, 0)], r[(1, 1)], r[(1, 2)], t.y], [r[(2, 0)], r[(2, 1)], r[(2, 2)], t.z], [0.0, 0.0, 0.0, 1.0]]
    }
    /// The world-to-camera transform (COLMAP's `images.txt` stores this one).
    pub fn inverse(&self) -> (Matrix3<f64>, Vector3<f64>) {
        let rt = self.rotation.transpose();
        (rt, -(rt * self.translation))
    }
}

/// `U V^T` of the SVD `m = U S V^T`, with the sign of the last singular direction flipped when
/// that would be a reflection (det -1).
fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { return *m };
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    r
}

/// One exported frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub image: String,
    pub frame: u32,
    /// The sample and view its maps come from.
    pub sample_id: String,
    pub view: u32,
    pub width: u32,
    pub height: u32,
    pub image_width: u32,
    pub image_height: u32,
    /// Camera-frame points, in the scene's (first sample's) units once chained.
    pub local_points: Vec<[f32; 3]>,
    /// sigmoid(confidence logit).
    pub conf: Vec<f32>,
    /// Pixels to export (the `filter` mask, or the confidence threshold).
    pub mask: Vec<bool>,
    pub pose: CamToWorld,
    /// The Sim3 scale applied to this frame's sample when chaining (1 for the first sample).
    pub chain_scale: f64,
}

impl Frame {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// World points of the kept pixels, with their pixel indices.
    pub fn world_points(&self) -> impl Iterator<Item = (usize, [f64; 3])> + '_ {
        self.mask.iter().enumerate().filter(|(_, &m)| m).map(|(i, _)| (i, self.pose.apply(self.local_points[i])))
    }
}

/// How samples of a scene relate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Align {
    /// All samples are in one world already; a frame seen twice keeps its first prediction.
    None,
    /// Chain samples (ordered by first frame) into the first one's world by a Sim3 fitted on
    /// the frames each shares with those already placed (`sample` with `strategy: chunks`).
    Chunks,
}

/// At most this many point pairs go into one Sim3 fit (a regular subsample of the overlap).
const MAX_FIT_PAIRS: usize = 60_000;

/// The frames of one scene, chained per `align`, ordered by frame index. `views` are all of
/// the scene's teacher views; `masks` maps (sample_id, view) to its `filter` mask, and views
/// without one keep the pixels with sigmoid(conf) > `conf_threshold`.
pub fn scene_frames(
    views: Vec<TeacherView>,
    masks: &HashMap<(String, u32), ViewMask>,
    conf_threshold: f32,
    align: Align,
) -> Result<Vec<Frame>, String> {
    // Samples in order of their first frame: a chain grows forward in time.
    let mut by_sample: Vec<(String, Vec<TeacherView>)> = Vec::new();
    let mut at: HashMap<String, usize> = HashMap::new();
    for v in views {
        let k = *at.entry(v.sample_id.clone()).or_insert_with(|| {
            by_sample.push((v.sample_id.clone(), Vec::new()));
            by_sample.len() - 1
        });
        by_sample[k].1.push(v);
    }
    for (_, vs) in &mut by_sample {
        vs.sort_by_key(|v| v.view);
    }
    by_sample.sort_by(|a, b| (a.1.iter().map(|v| v.frame).min(), &a.0).cmp(&(b.1.iter().map(|v| v.frame).min(), &b.0)));

    let mut placed: Vec<Frame> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    for (k, (sample_id, vs)) in by_sample.into_iter().enumerate() {
        let mut frames: Vec<Frame> = vs.into_iter().map(|v| to_frame(v, masks, conf_threshold)).collect::<Result<_, _>>()?;
        if align == Align::Chunks && k > 0 {
            let shared: Vec<(&Frame, &Frame)> = frames.iter().filter_map(|f| index.get(&f.image).map(|&i| (f, &placed[i]))).collect();
            if shared.is_empty() {
                return Err(format!(
                    "sample `{sample_id}` shares no frame with the samples before it in its scene: `align: chunks` needs samples from `strategy: chunks` (windows with `overlap`)"
                ));
            }
            let sim = fit_overlap(&shared).map_err(|e| format!("sample `{sample_id}`: chaining onto the frames before it: {e}"))?;
            for f in &mut frames {
                apply_sim3(f, &sim);
            }
        }
        for f in frames {
            if !index.contains_key(&f.image) {
                index.insert(f.image.clone(), placed.len());
                placed.push(f);
            }
        }
    }
    placed.sort_by(|a, b| (a.frame, &a.image).cmp(&(b.frame, &b.image)));
    Ok(placed)
}

fn to_frame(v: TeacherView, masks: &HashMap<(String, u32), ViewMask>, conf_threshold: f32) -> Result<Frame, String> {
    v.check_finite()?;
    let conf: Vec<f32> = v.conf.iter().map(|&c| 1.0 / (1.0 + (-c).exp())).collect();
    let mask = match masks.get(&(v.sample_id.clone(), v.view)) {
        Some(m) => {
            if m.mask.len() != v.pixels() {
                return Err(format!("{}: its filter mask is {}x{}, the view {}x{}", v.label(), m.width, m.height, v.width, v.height));
            }
            m.mask.clone()
        }
        None => conf.iter().zip(&v.local_points).map(|(&c, p)| c > conf_threshold && p[2] > 0.0).collect(),
    };
    Ok(Frame {
        pose: CamToWorld::from_pose(&v.pose),
        image: v.image,
        frame: v.frame,
        sample_id: v.sample_id,
        view: v.view,
        width: v.width,
        height: v.height,
        image_width: v.image_width,
        image_height: v.image_height,
        local_points: v.local_points,
        conf,
        mask,
        chain_scale: 1.0,
    })
}

/// The Sim3 taking the new sample's world onto the placed frames' world, from the pixels kept
/// in both predictions of each shared frame (or, when the masks leave fewer than 3 such
/// pixels, every pixel with positive depth in both: a weak chunk still gets chained).
fn fit_overlap(shared: &[(&Frame, &Frame)]) -> Result<Sim3, String> {
    for (new, old) in shared {
        if new.pixels() != old.pixels() {
            return Err(format!("frame `{}` has {}x{} maps in one sample and {}x{} in another", new.image, new.width, new.height, old.width, old.height));
        }
    }
    let masked = |f: &Frame, i: usize| f.mask[i];
    let positive = |f: &Frame, i: usize| f.local_points[i][2] > 0.0;
    let mut last = 0;
    for keep in [&masked as &dyn Fn(&Frame, usize) -> bool, &positive] {
        let both = |a: &Frame, b: &Frame, i: usize| keep(a, i) && keep(b, i);
        let total: usize = shared.iter().map(|(a, b)| (0..a.pixels()).filter(|&i| both(a, b, i)).count()).sum();
        let step = total.div_ceil(MAX_FIT_PAIRS).max(1);
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        let mut seen = 0usize;
        for (new, old) in shared {
            for i in (0..new.pixels()).filter(|&i| both(new, old, i)) {
                if seen % step == 0 {
                    src.push(new.pose.apply(new.local_points[i]));
                    dst.push(old.pose.apply(old.local_points[i]));
                }
                seen += 1;
            }
        }
        last = src.len();
        if src.len() < 3 {
            continue;
        }
        let s = umeyama(&src, &dst, true)?;
        if !(s.scale.is_finite() && s.scale > 0.0) {
            return Err(format!("the fitted scale is {}", s.scale));
        }
        return Ok(s);
    }
    Err(format!("only {last} pixels have depth in both predictions of the {} shared frames (at least 3 needed)", shared.len()))
}

/// `x -> s R x + t` applied to a frame: its pose becomes `(R R_c, s R t_c + t)` and its local
/// points scale by `s`, so the camera stays rigid and the world points move exactly by the Sim3.
fn apply_sim3(f: &mut Frame, s: &Sim3) {
    f.pose = CamToWorld {
        rotation: s.rotation * f.pose.rotation,
        translation: s.rotation * f.pose.translation * s.scale + s.translation,
    };
    let k = s.scale as f32;
    for p in &mut f.local_points {
        *p = [p[0] * k, p[1] * k, p[2] * k];
    }
    f.chain_scale *= s.scale;
}

/// Moves the world so the first frame's camera is the origin (identity pose): the gauge most
/// tools assume when poses come without a reference frame. Rigid: no scale change.
pub fn gauge_first_camera(frames: &mut [Frame]) {
    let Some(first) = frames.first() else { return };
    let (ri, ti) = first.pose.inverse();
    for f in frames.iter_mut() {
        f.pose = CamToWorld { rotation: ri * f.pose.rotation, translation: ri * f.pose.translation + ti };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;


    /// A camera looking at a bumpy wall; `world` gives its truth.
    fn view(sample: &str, k: u32, frame: u32, pose: &CamToWorld, scale: f64) -> TeacherView {
        let (w, h) = (20u32, 12u32);
        let mut pts = Vec::new();
        for r in 0..h {
            for u in 0..w {
                let z = 2.0 + 0.3 * ((u as f64) * 0.7).sin() + 0.1 * r as f64 / h as f64 + 0.05 * frame as f64;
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
            pose: pose.to_pose(),
            model: "test".into(),
        }
    }

    fn truth(frame: u32) -> CamToWorld {
        let a = frame as f64 * 0.05;
        CamToWorld { rotation: *Rotation3::from_euler_angles(0.1 * a, a, -0.2 * a).matrix(), translation: Vector3::new(0.3 * a, -0.1 * a, 0.05 * a) }
    }

    #[test]
    fn chunks_in_their_own_gauge_and_scale_chain_back_to_the_truth() {
        // Chunk 0: frames 0..5 in the true world. Chunk 1: frames 3..8 in a world moved by a
        // Sim3 (scale 2.5), as a teacher run on that chunk alone would see it.
        let g = Sim3 { scale: 2.5, rotation: *Rotation3::from_euler_angles(0.4, -0.3, 0.9).matrix(), translation: Vector3::new(1.0, -2.0, 0.5) };
        let mut views = Vec::new();
        for (k, f) in (0..5).enumerate() {
            views.push(view("s/0000", k as u32, f, &truth(f), 1.0));
        }
        for (k, f) in (3..8).enumerate() {
            let t = truth(f);
            let moved = CamToWorld { rotation: g.rotation * t.rotation, translation: g.rotation * t.translation * g.scale + g.translation };
            views.push(view("s/0001", k as u32, f, &moved, g.scale));
        }
        let frames = scene_frames(views, &HashMap::new(), 0.1, Align::Chunks).unwrap();
        assert_eq!(frames.iter().map(|f| f.frame).collect::<Vec<_>>(), (0..8).collect::<Vec<_>>());
        for f in &frames {
            let t = truth(f.frame);
            let dr = (f.pose.rotation - t.rotation).abs().max();
            let dt = (f.pose.translation - t.translation).abs().max();
            assert!(dr < 1e-5 && dt < 1e-5, "frame {}: rotation off {dr}, translation off {dt}", f.frame);
            let expect = view("x", 0, f.frame, &t, 1.0).local_points;
            let dp = f.local_points.iter().zip(&expect).map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0f32, f32::max)).fold(0.0, f32::max);
            assert!(dp < 1e-4, "frame {}: local points off {dp}", f.frame);
        }
        // Frames 3 and 4 come from the first chunk; 5.. were chained at 1 / 2.5.
        assert_eq!(frames[4].sample_id, "s/0000");
        assert!((frames[7].chain_scale - 1.0 / 2.5).abs() < 1e-6, "{}", frames[7].chain_scale);
    }

    #[test]
    fn chunks_without_shared_frames_are_an_error_naming_the_sample() {
        let views = vec![view("s/0000", 0, 0, &truth(0), 1.0), view("s/0001", 0, 5, &truth(5), 1.0)];
        let e = scene_frames(views.clone(), &HashMap::new(), 0.1, Align::Chunks).unwrap_err();
        assert!(e.contains("`s/0001`") && e.contains("strategy: chunks"), "{e}");
        // Without alignment they are simply two frames.
        assert_eq!(scene_frames(views, &HashMap::new(), 0.1, Align::None).unwrap().len(), 2);
    }

    #[test]
    fn first_camera_gauge_is_the_identity_and_keeps_relative_poses() {
        let views: Vec<_> = (0..3).map(|f| view("s/0000", f, f, &truth(f + 4), 1.0)).collect();
        let mut frames = scene_frames(views, &HashMap::new(), 0.1, Align::None).unwrap();
        let rel = |a: &CamToWorld, b: &CamToWorld| a.rotation.transpose() * b.rotation;
        let before = rel(&frames[1].pose, &frames[2].pose);
        gauge_first_camera(&mut frames);
        assert!((frames[0].pose.rotation - Matrix3::identity()).abs().max() < 1e-12);
        assert!(frames[0].pose.translation.norm() < 1e-12);
        assert!((rel(&frames[1].pose, &frames[2].pose) - before).abs().max() < 1e-12);
    }

    #[test]
    fn the_confidence_threshold_applies_without_a_filter_mask() {
        let mut v = view("s/0000", 0, 0, &truth(0), 1.0);
        v.conf[0] = -5.0; // sigmoid ~ 0.007
        let frames = scene_frames(vec![v], &HashMap::new(), 0.1, Align::None).unwrap();
        assert!(!frames[0].mask[0] && frames[0].mask[1]);
    }
}
