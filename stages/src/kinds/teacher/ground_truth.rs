//! `teacher`'s `model: ground_truth`: labels from the manifest's metric depth, intrinsics and
//! camera-to-world poses, confidence logit [`GT_LOGIT_VALID`] where depth is valid. The demo's
//! teacher, and the upper bound in evaluation (synthetic scenes, real datasets with sensor
//! depth).

use pipeline::stage::{StageError, StageResult};

use crate::io::depth::{read_depth, DepthMap};
use crate::io::resolution::Resolution;
use crate::models::Model;
use crate::tables::manifest::{Intrinsics, ManifestRow};
use crate::tables::manifest_index::RowsByImage;
use crate::tables::samples::SampleRow;
use crate::tables::views::TeacherView;
use ott3r_geom::CamToWorld;

/// Confidence logit written where the ground truth has depth (sigmoid = 1 in f32) and where it
/// has none (sigmoid ~ 1e-13). Finite, so every consumer can rely on finite teacher output.
pub const GT_LOGIT_VALID: f32 = 30.0;
pub const GT_LOGIT_INVALID: f32 = -30.0;

/// Ground-truth labels of one sample; every view must have depth, intrinsics and a pose, and
/// all views one size (a model sees one resolution per sample). With `resolution`, the maps
/// are resampled to the size it gives for the first view's image
/// ([`ott3r_geom::resample::resample_depth`]); without it they keep the depth maps' size.
pub fn ground_truth_sample(
    s: &SampleRow,
    by_image: &dyn RowsByImage,
    resolution: Option<&Resolution>,
) -> StageResult<Vec<TeacherView>> {
    let mut out: Vec<TeacherView> = Vec::with_capacity(s.images.len());
    let mut target: Option<(u32, u32)> = None;
    for (k, img) in s.images.iter().enumerate() {
        let at = || format!("sample `{}` view {k} (`{img}`)", s.sample_id);
        let row = by_image.row(img).ok_or_else(|| {
            StageError::new(format!("{}: the image is not in the manifest input", at()))
        })?;
        let (d, k_, pose) = read_view_truth(&row, &at)?;
        let (d, k_) = match resolution {
            None => {
                if let Some(first) = out.first() {
                    check_same_size(&d, first, &at)?;
                }
                (d, k_)
            }
            Some(r) => {
                // pi3's rule: one size from the first view, every view stretched to it.
                let to = match target {
                    Some(t) => t,
                    None => *target.insert(
                        r.target_size(row.width, row.height)
                            .map_err(|e| StageError::new(format!("{}: {e}", at())))?,
                    ),
                };
                resample_to(d, k_, to)
            }
        };
        let (pts, conf) = back_project(&d, &k_);
        out.push(TeacherView {
            sample_id: s.sample_id.clone(),
            view: k as u32,
            dataset: s.dataset.clone(),
            scene: s.scene.clone(),
            split: s.split.clone(),
            strategy: s.strategy.clone(),
            image: img.clone(),
            frame: s.frames.get(k).copied().unwrap_or(row.frame),
            width: d.width,
            height: d.height,
            image_width: row.width,
            image_height: row.height,
            local_points: pts,
            conf,
            pose,
            model: Model::GroundTruth.as_str().into(),
        });
    }
    Ok(out)
}

/// One view's depth map (registered to its image), intrinsics and pose from its manifest row.
fn read_view_truth(
    row: &ManifestRow,
    at: &dyn Fn() -> String,
) -> StageResult<(DepthMap, Intrinsics, CamToWorld)> {
    let k_ = row.intrinsics.ok_or_else(|| {
        StageError::new(format!(
            "{}: the manifest row has no intrinsics (fx, fy, cx, cy)",
            at()
        ))
    })?;
    let pose = row
        .pose
        .ok_or_else(|| StageError::new(format!("{}: the manifest row has no pose", at())))?;
    let dpath = row
        .depth
        .as_deref()
        .ok_or_else(|| StageError::new(format!("{}: the manifest row has no depth map", at())))?;
    // The reader's typed error stays the source (same text: "<view>: <reader's message>").
    let d = read_depth(dpath).map_err(|e| StageError::with_source(at(), e))?;
    if (d.width, d.height) != (row.width, row.height) {
        return Err(StageError::new(format!(
            "{}: depth map is {}x{} but the image is {}x{} (depth must be registered to the image)",
            at(),
            d.width,
            d.height,
            row.width,
            row.height
        )));
    }
    Ok((d, k_, pose))
}

fn check_same_size(d: &DepthMap, first: &TeacherView, at: &dyn Fn() -> String) -> StageResult<()> {
    if (first.width, first.height) != (d.width, d.height) {
        return Err(StageError::new(format!(
            "{}: views of one sample must share a size ({}x{} vs {}x{})",
            at(),
            d.width,
            d.height,
            first.width,
            first.height
        )));
    }
    Ok(())
}

/// The depth map and its intrinsics at size `to` (as they are when already that size).
fn resample_to(d: DepthMap, k_: Intrinsics, to: (u32, u32)) -> (DepthMap, Intrinsics) {
    if (d.width, d.height) == to {
        return (d, k_);
    }
    let r = ott3r_geom::resample::resample_depth(&d.metres, (d.width, d.height), &k_, to);
    (
        DepthMap {
            width: r.width,
            height: r.height,
            metres: r.metres,
        },
        r.intrinsics,
    )
}

/// Local points and confidence logits of every pixel (zero points where there is no depth).
fn back_project(d: &DepthMap, k_: &Intrinsics) -> (Vec<[f32; 3]>, Vec<f32>) {
    let (w, h) = (d.width as usize, d.height as usize);
    let mut pts = Vec::with_capacity(w * h);
    let mut conf = Vec::with_capacity(w * h);
    for v in 0..h {
        let ry = (v as f64 - k_.cy) / k_.fy;
        for u in 0..w {
            let z = d.metres[v * w + u];
            if z > 0.0 {
                let rx = (u as f64 - k_.cx) / k_.fx;
                pts.push([(rx * z as f64) as f32, (ry * z as f64) as f32, z]);
                conf.push(GT_LOGIT_VALID);
            } else {
                pts.push([0.0; 3]);
                conf.push(GT_LOGIT_INVALID);
            }
        }
    }
    (pts, conf)
}

#[cfg(test)]
mod ground_truth_resolution_tests {
    use super::*;
    use std::collections::HashMap;

    use crate::tables::manifest::{Intrinsics, ManifestRow};

    /// A sample of two views whose depth maps (56x42, 16-bit mm) hold a fronto-parallel plane
    /// at 1.234 m with a hole and a 2.5 m block.
    #[test]
    fn a_missing_depth_map_keeps_the_readers_error_as_the_source() {
        let dir = tempfile::tempdir().unwrap();
        let (s, by_image) = fixture(dir.path());
        std::fs::remove_file(dir.path().join("1.depth.png")).unwrap();
        let e = ground_truth_sample(&s, &by_image, None).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.starts_with(&format!("sample `{}` view 1 (", s.sample_id))
                && msg.contains("1.depth.png"),
            "{msg}"
        );
        let read = std::error::Error::source(&e)
            .and_then(|src| src.downcast_ref::<crate::io::ReadError>())
            .expect("the ReadError is the source");
        assert_eq!(read.kind(), crate::io::ReadErrorKind::NotFound);
    }

    fn fixture(dir: &std::path::Path) -> (SampleRow, HashMap<String, ManifestRow>) {
        let (w, h) = (56u32, 42u32);
        let k = Intrinsics {
            fx: 50.0,
            fy: 52.0,
            cx: 27.5,
            cy: 20.5,
        };
        let mut by_image = HashMap::new();
        let mut images = Vec::new();
        for v in 0..2u32 {
            let depth = dir.join(format!("{v}.depth.png"));
            let mm: Vec<u16> = (0..h)
                .flat_map(|y| {
                    (0..w).map(move |x| {
                        if (10..16).contains(&x) && (10..16).contains(&y) {
                            0
                        } else if x >= 40 {
                            2500
                        } else {
                            1234
                        }
                    })
                })
                .collect();
            let mut bytes = Vec::new();
            {
                let mut e = png::Encoder::new(&mut bytes, w, h);
                e.set_color(png::ColorType::Grayscale);
                e.set_depth(png::BitDepth::Sixteen);
                let mut wr = e.write_header().unwrap();
                wr.write_image_data(&mm.iter().flat_map(|m| m.to_be_bytes()).collect::<Vec<u8>>())
                    .unwrap();
            }
            std::fs::write(&depth, bytes).unwrap();
            let image = dir.join(format!("{v}.png")).display().to_string();
            images.push(image.clone());
            by_image.insert(
                image.clone(),
                ManifestRow {
                    image,
                    scene: "s".into(),
                    dataset: "d".into(),
                    split: "train".into(),
                    frame: v,
                    width: w,
                    height: h,
                    intrinsics: Some(k),
                    depth: Some(depth.display().to_string()),
                    pose: Some(ott3r_geom::CamToWorld::from_row(&[
                        1.0, 0.0, 0.0, v as f64, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                    ])),
                    stride: 1,
                    source: "m.csv".into(),
                    line: 2 + v as u64,
                },
            );
        }
        let s = SampleRow {
            sample_id: "d/s/0000".into(),
            dataset: "d".into(),
            scene: "s".into(),
            split: "train".into(),
            strategy: "temporal".into(),
            seed: 0,
            frames: vec![0, 1],
            images,
        };
        (s, by_image)
    }

    #[test]
    fn ground_truth_at_a_resolution_has_scaled_rays_and_unblended_depth() {
        let dir = tempfile::tempdir().unwrap();
        let (s, by_image) = fixture(dir.path());
        let native = ground_truth_sample(&s, &by_image, None).unwrap();
        assert_eq!((native[0].width, native[0].height), (56, 42));
        let r = Resolution::Fixed {
            width: 28,
            height: 14,
        };
        let views = ground_truth_sample(&s, &by_image, Some(&r)).unwrap();
        assert_eq!(views.len(), 2);
        let k = ott3r_geom::resample::scale_intrinsics(
            &Intrinsics {
                fx: 50.0,
                fy: 52.0,
                cx: 27.5,
                cy: 20.5,
            },
            (56, 42),
            (28, 14),
        );
        for v in &views {
            assert_eq!(
                (v.width, v.height, v.image_width, v.image_height),
                (28, 14, 56, 42)
            );
            assert_eq!(v.local_points.len(), 28 * 14);
            let mut depths = std::collections::BTreeSet::new();
            for (i, p) in v.local_points.iter().enumerate() {
                let (u, r) = ((i % 28) as f64, (i / 28) as f64);
                if v.conf[i] == GT_LOGIT_INVALID {
                    continue;
                }
                depths.insert((p[2] * 1000.0).round() as i64);
                // Every point lies on its pixel's ray under the scaled intrinsics.
                assert!(
                    (f64::from(p[0]) / f64::from(p[2]) - (u - k.cx) / k.fx).abs() < 1e-6,
                    "pixel {i}: {p:?}"
                );
                assert!(
                    (f64::from(p[1]) / f64::from(p[2]) - (r - k.cy) / k.fy).abs() < 1e-6,
                    "pixel {i}: {p:?}"
                );
            }
            // The plane and the block, nothing between them; the hole stays a hole.
            assert_eq!(depths.into_iter().collect::<Vec<_>>(), vec![1234, 2500]);
            assert!(v.conf.contains(&GT_LOGIT_INVALID));
        }
        // The budget rule sizes from the first view: 56x42 upscaled to pi3's 255,000 pixels.
        let b = Resolution::Budget {
            pixels: crate::io::resolution::PI3_PIXEL_BUDGET,
        };
        let views = ground_truth_sample(&s, &by_image, Some(&b)).unwrap();
        assert_eq!(
            (views[0].width, views[0].height),
            crate::io::resolution::budget_target_size(
                56,
                42,
                crate::io::resolution::PI3_PIXEL_BUDGET,
                14
            )
        );
    }
}
