//! COLMAP's registered poses against the ground truth: eval's relative-pose columns for a
//! sample, its unregistered views counted as failures.

use std::collections::HashMap;

use ott3r_geom::metrics::relpose::{relpose_metrics, scored_world_to_cam};
use ott3r_geom::WorldToCam;
use pipeline::stage::{StageError, StageResult};

use super::model::RegisteredImage;
use crate::tables::eval::SampleEval;
use crate::tables::manifest_index::RowsByImage;
use crate::tables::samples::SampleRow;

/// World-to-camera poses of the registered views, COLMAP's as it wrote them and the ground
/// truth's as the metrics score them ([`scored_world_to_cam`]), in view order.
pub(super) fn registered_poses(
    s: &SampleRow,
    gt: &dyn RowsByImage,
    names: &[String],
    best: &[RegisteredImage],
) -> StageResult<(Vec<WorldToCam>, Vec<WorldToCam>)> {
    let by_name: HashMap<&str, &RegisteredImage> =
        best.iter().map(|r| (r.name.as_str(), r)).collect();
    let (mut pred, mut truth) = (Vec::new(), Vec::new());
    for (k, name) in names.iter().enumerate() {
        let Some(r) = by_name.get(name.as_str()) else {
            continue;
        };
        let row = gt.row(&s.images[k]).ok_or_else(|| {
            StageError::new(format!(
                "sample `{}` view {k}: `{}` is not in the ground-truth manifest",
                s.sample_id, s.images[k]
            ))
        })?;
        let g = row.pose.ok_or_else(|| {
            StageError::new(format!(
                "sample `{}` view {k}: the ground truth has no pose",
                s.sample_id
            ))
        })?;
        truth.push(scored_world_to_cam(&g).ok_or_else(|| {
            StageError::new(format!(
                "sample `{}` view {k}: singular ground-truth pose",
                s.sample_id
            ))
        })?);
        pred.push(r.world_to_cam);
    }
    Ok((pred, truth))
}

/// eval's columns for the sample: relative-pose scores over the registered views (NaN
/// elsewhere); fewer than two registered views sets an `ok` status to say so. `pred` and
/// `truth` as [`registered_poses`] gives them (COLMAP's made rigid here).
pub(super) fn score(
    s: &SampleRow,
    pred: Vec<WorldToCam>,
    truth: Vec<WorldToCam>,
    status: &mut String,
) -> StageResult<SampleEval> {
    let n = s.images.len();
    let registered = pred.len();
    let nan = f64::NAN;
    let mut e = SampleEval {
        sample_id: s.sample_id.clone(),
        dataset: s.dataset.clone(),
        scene: s.scene.clone(),
        views: n as u32,
        abs_rel_median: nan,
        delta1_median: nan,
        abs_rel_irls: nan,
        delta1_irls: nan,
        acc: nan,
        comp: nan,
        nc: nan,
        rot_err_median: nan,
        trans_err_median: nan,
        ..Default::default()
    };
    if registered >= 2 {
        let pred: Vec<WorldToCam> = pred.iter().map(WorldToCam::rigid).collect();
        let rp = relpose_metrics(&[pred], &[truth])
            .map_err(|e| StageError::with_source(format!("sample `{}`", s.sample_id), e))?;
        // Pairs with an unregistered view are wrong at every threshold.
        let share = (registered * (registered - 1)) as f64 / (n * (n - 1)).max(1) as f64;
        e.rra = rp.rra.map(|v| v * share);
        e.rta = rp.rta.map(|v| v * share);
        e.auc30 = rp.auc[2] * share;
        (e.rot_err_median, e.trans_err_median) = (rp.median_rot_err_deg, rp.median_trans_err_deg);
    } else if *status == "ok" {
        *status = format!("{registered} of {n} views registered");
    }
    Ok(e)
}
