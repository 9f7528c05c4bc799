//! Pose refinement of a network's predictions (`teacher`'s `pose_refine: photometric`): each
//! sample's consecutive views aligned by direct photometric alignment of the network's own
//! point maps ([`ott3r_geom::photometric`]), the camera head's poses the starting point.

use ott3r_geom::photometric::{refine_chain, AlignConfig, ChainView, GrayImage, PairOutcome};
use ott3r_geom::{recover_intrinsic_from_rays, Intrinsics};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::tables::views::TeacherView;

/// Where a network's poses come from.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema, clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum PoseRefine {
    /// The camera head's poses, as the paper.
    #[default]
    None,
    /// The camera head's poses refined by aligning consecutive views photometrically with the
    /// predicted point maps (a departure from the paper:
    /// docs/results/2026-12-24-7scenes-photometric-pose.md).
    Photometric,
}

impl PoseRefine {
    pub fn is_none(&self) -> bool {
        *self == PoseRefine::None
    }
}

/// Counts of what happened to a batch's consecutive view pairs, and what the refinement cost.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RefineCounts {
    pub from_poses: usize,
    pub from_identity: usize,
    pub kept: usize,
    pub from_neighbour: usize,
    /// Views refined (a sample's view 0 included: the per-image cost is over every view).
    pub views: usize,
    /// Wall-clock seconds in [`refine_sample`] (the alignment's share of a teacher part).
    pub seconds: f64,
}

impl RefineCounts {
    pub fn add(&mut self, o: &RefineCounts) {
        self.from_poses += o.from_poses;
        self.from_identity += o.from_identity;
        self.kept += o.kept;
        self.from_neighbour += o.from_neighbour;
        self.views += o.views;
        self.seconds += o.seconds;
    }
}

/// The pinhole intrinsics a view's point map implies (least squares over its rays, pixel
/// centres at integer coordinates).
fn intrinsics_of(v: &TeacherView) -> Intrinsics {
    let k = recover_intrinsic_from_rays(
        &v.local_points,
        v.height as usize,
        v.width as usize,
        false,
        false,
    );
    Intrinsics {
        fx: k[0][0],
        fy: k[1][1],
        cx: k[0][2],
        cy: k[1][2],
    }
}

/// Each pixel's predicted depth (the point's z) back-projected through `k`:
/// `z ((u - cx) / fx, (v - cy) / fy, 1)`; unusable points stay as they are.
fn backproject(points: &[[f32; 3]], w: usize, k: &Intrinsics) -> Vec<[f32; 3]> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let z = f64::from(p[2]);
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            [
                (z * (u - k.cx) / k.fx) as f32,
                (z * (v - k.cy) / k.fy) as f32,
                p[2],
            ]
        })
        .collect()
}

/// Replaces the poses of one sample's `views` (in view order) with refined ones; `chw` is the
/// sample's network input `[N, 3, H, W]` in [0, 1], the pixels the point maps belong to.
pub fn refine_sample(views: &mut [TeacherView], chw: &[f32]) -> RefineCounts {
    let start = std::time::Instant::now();
    let Some(first) = views.first() else {
        return RefineCounts::default();
    };
    let (w, h) = (first.width as usize, first.height as usize);
    let px = w * h;
    let images: Vec<GrayImage> = (0..views.len())
        .map(|k| GrayImage::from_chw_rgb(&chw[k * 3 * px..(k + 1) * 3 * px], w, h))
        .collect();
    // One pinhole camera per sample (the views of a video share it): the mean of the views'
    // least-squares fits. The network's rays are noisy per pixel (x/z varies by ~0.15 down a
    // column of a 112x84 student's map), so its raw points do not land on their own pixels at
    // zero motion, and the alignment fits that noise: measured on the 7-Scenes test sequence,
    // median rotation error 7.7° with the raw points against 0.4° with the predicted depth
    // back-projected through the fitted camera (the construction below).
    let ks: Vec<Intrinsics> = views.iter().map(intrinsics_of).collect();
    let n = ks.len() as f64;
    let k = Intrinsics {
        fx: ks.iter().map(|k| k.fx).sum::<f64>() / n,
        fy: ks.iter().map(|k| k.fy).sum::<f64>() / n,
        cx: ks.iter().map(|k| k.cx).sum::<f64>() / n,
        cy: ks.iter().map(|k| k.cy).sum::<f64>() / n,
    };
    let points: Vec<Vec<[f32; 3]>> = views
        .iter()
        .map(|v| backproject(&v.local_points, w, &k))
        .collect();
    let chain: Vec<ChainView> = points
        .iter()
        .zip(&images)
        .zip(views.iter())
        .map(|((p, img), v)| ChainView {
            points: p,
            image: img,
            intrinsics: k,
            pose: v.pose.with_nearest_rotation(),
        })
        .collect();
    let (poses, outcomes) = refine_chain(&chain, &AlignConfig::default());
    for (v, p) in views.iter_mut().zip(poses).skip(1) {
        v.pose = p;
    }
    let mut c = RefineCounts {
        views: views.len(),
        ..RefineCounts::default()
    };
    for o in outcomes {
        match o {
            PairOutcome::FromPoses => c.from_poses += 1,
            PairOutcome::FromIdentity => c.from_identity += 1,
            PairOutcome::Kept => c.kept += 1,
            PairOutcome::FromNeighbour => c.from_neighbour += 1,
        }
    }
    c.seconds = start.elapsed().as_secs_f64();
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
    use ott3r_geom::photometric::{refine_chain, textured_plane};
    use ott3r_geom::CamToWorld;

    const W: usize = 112;
    const H: usize = 84;

    fn k() -> Intrinsics {
        Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 55.5,
            cy: 41.5,
        }
    }

    /// The three cameras' motions (camera k to world, view 0 the world frame).
    fn motions() -> Vec<Isometry3<f64>> {
        let m = |t: [f64; 3], r: [f64; 3]| {
            Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_scaled_axis(Vector3::from(r)),
            )
        };
        vec![
            Isometry3::identity(),
            m([0.05, 0.01, 0.0], [0.0, 0.03, 0.01]),
            m([0.10, 0.0, 0.02], [0.01, 0.05, 0.0]),
        ]
    }

    /// Views of a textured plane as a network would give them: the point maps' rays jittered
    /// per pixel (x/z and y/z by up to +-0.05, a 112x84 student's noise is ~0.1), every head
    /// pose the identity (a head that learned no motion).
    fn views() -> (Vec<TeacherView>, Vec<f32>) {
        let mut chw = Vec::new();
        let mut rng = crate::rng::Rng::new(3);
        let views = motions()
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let (img, pts) = textured_plane(m, &k(), W, H);
                for _ in 0..3 {
                    chw.extend(&img.data); // grey in all channels: luma = grey
                }
                let noisy = pts
                    .iter()
                    .map(|p| {
                        let mut j = || rng.uniform(-0.05, 0.05) as f32 * p[2];
                        [p[0] + j(), p[1] + j(), p[2]]
                    })
                    .collect();
                TeacherView {
                    sample_id: "s".into(),
                    view: i as u32,
                    dataset: "d".into(),
                    scene: "sc".into(),
                    split: "test".into(),
                    strategy: "temporal".into(),
                    image: format!("{i}.png"),
                    frame: i as u32,
                    width: W as u32,
                    height: H as u32,
                    image_width: W as u32,
                    image_height: H as u32,
                    local_points: noisy,
                    conf: vec![0.0; W * H],
                    pose: CamToWorld::from_row(&[1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0.])
                        .with_nearest_rotation(),
                    model: "student".into(),
                }
            })
            .collect();
        (views, chw)
    }

    /// Largest rotation (degrees) and translation (scene units) error of the poses against
    /// [`motions`].
    fn errors(poses: &[CamToWorld]) -> (f64, f64) {
        poses
            .iter()
            .zip(motions())
            .fold((0.0, 0.0), |(r, t), (p, m)| {
                let dr = Rotation3::from_matrix_unchecked(
                    p.rotation.transpose() * m.rotation.to_rotation_matrix().matrix(),
                )
                .angle()
                .to_degrees();
                (
                    r.max(dr),
                    t.max((p.translation - m.translation.vector).norm()),
                )
            })
    }

    #[test]
    fn noisy_rays_are_refined_through_one_fitted_camera() {
        let (mut views, chw) = views();
        let counts = refine_sample(&mut views, &chw);
        assert_eq!(counts.kept, 0, "{counts:?}");
        let poses: Vec<CamToWorld> = views
            .iter()
            .map(|v| v.pose.with_nearest_rotation())
            .collect();
        let (rot, trans) = errors(&poses);
        // The start (identity) is 2.9° and 10 cm from the last view.
        assert!(
            rot < 0.2 && trans < 0.01,
            "rotation {rot}°, translation {trans}"
        );
    }

    #[test]
    fn maps_with_no_usable_point_keep_the_heads_poses() {
        // A network whose depth is zero everywhere (or whose rays fit no camera): nothing to
        // align, every pair keeps the head's motion, and the poses are the head's.
        let (mut views, chw) = views();
        for (i, v) in views.iter_mut().enumerate() {
            v.local_points.iter_mut().for_each(|p| *p = [0.0; 3]);
            v.pose.translation.x = i as f64; // distinct head poses
        }
        let before: Vec<_> = views.iter().map(|v| v.pose).collect();
        let counts = refine_sample(&mut views, &chw);
        assert_eq!(counts.kept, 2, "{counts:?}");
        for (v, b) in views.iter().zip(&before) {
            for (x, y) in v.pose.to_row().iter().zip(b.to_row()) {
                assert!((x - y).abs() < 1e-12, "{:?} vs {b:?}", v.pose);
            }
        }
    }

    #[test]
    fn the_raw_noisy_points_would_not_align() {
        // What `refine_sample` avoids by back-projecting depth through the fitted camera: the
        // same chain on the raw points is off by more than the motion it should find.
        let (views, chw) = views();
        let px = W * H;
        let images: Vec<GrayImage> = (0..3)
            .map(|i| GrayImage::from_chw_rgb(&chw[i * 3 * px..(i + 1) * 3 * px], W, H))
            .collect();
        let chain: Vec<ChainView> = views
            .iter()
            .zip(&images)
            .map(|(v, img)| ChainView {
                points: &v.local_points,
                image: img,
                intrinsics: k(),
                pose: v.pose.with_nearest_rotation(),
            })
            .collect();
        let (poses, _) = refine_chain(&chain, &AlignConfig::default());
        let (rot, trans) = errors(&poses);
        let (mut refined, _) = self::views();
        refine_sample(&mut refined, &chw);
        let good: Vec<CamToWorld> = refined
            .iter()
            .map(|v| v.pose.with_nearest_rotation())
            .collect();
        let (rot_good, trans_good) = errors(&good);
        assert!(
            rot > 5.0 * rot_good || trans > 5.0 * trans_good,
            "raw {rot}° {trans}, refined {rot_good}° {trans_good}"
        );
    }
}
