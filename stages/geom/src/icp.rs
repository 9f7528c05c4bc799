//! Point-to-point ICP with open3d `registration_icp` semantics (pi3 eval.py step 8).

use crate::error::GeomError;
use nalgebra::{Matrix4, Vector3};

use crate::kdtree::KdTree;
use crate::umeyama::umeyama;

/// Convergence criteria, open3d's `ICPConvergenceCriteria` defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpCriteria {
    /// Stop when |fitness change| < this (absolute, despite open3d's name). Default 1e-6.
    pub relative_fitness: f64,
    /// Stop when |inlier_rmse change| < this, in the cloud's unit (absolute). Default 1e-6.
    pub relative_rmse: f64,
    /// Most transformation updates. Default 30.
    pub max_iteration: usize,
}

impl Default for IcpCriteria {
    fn default() -> Self {
        IcpCriteria {
            relative_fitness: 1e-6,
            relative_rmse: 1e-6,
            max_iteration: 30,
        }
    }
}

/// Result of [`icp`].
#[derive(Debug, Clone, PartialEq)]
pub struct IcpResult {
    /// Final rigid transform T (homogeneous, maps source onto target: p' = T [p; 1]).
    pub transformation: Matrix4<f64>,
    /// #correspondences / #source points at the last evaluation (unitless, in [0, 1]).
    pub fitness: f64,
    /// sqrt(mean squared correspondence distance) at the last evaluation, in the cloud's unit;
    /// 0 when there are no correspondences.
    pub inlier_rmse: f64,
    /// (source index, target index) pairs of the last evaluation, sorted by source index.
    pub correspondence_set: Vec<(usize, usize)>,
    /// Number of transformation updates performed (0..=max_iteration).
    pub num_iterations: usize,
    /// The input source transformed once by `transformation` (as eval.py does).
    pub source_transformed: Vec<[f64; 3]>,
}

/// `T [p; 1]` for a homogeneous rigid (or affine) transform.
pub fn transform_point(t: &Matrix4<f64>, p: [f64; 3]) -> [f64; 3] {
    let r = t.fixed_view::<3, 3>(0, 0);
    let q = r * Vector3::new(p[0], p[1], p[2]) + t.fixed_view::<3, 1>(0, 3);
    [q.x, q.y, q.z]
}

struct Evaluation {
    fitness: f64,
    inlier_rmse: f64,
    pairs: Vec<(usize, usize)>,
}

/// Correspondences of the moved source: nearest target point, kept when its distance is below
/// `threshold` (open3d's hybrid search with one neighbour).
fn evaluate(src: &[[f64; 3]], tree: &KdTree, threshold: f64) -> Evaluation {
    let r2 = threshold * threshold;
    let mut pairs = Vec::new();
    let mut err2 = 0.0;
    for (i, p) in src.iter().enumerate() {
        if let Some((j, d2)) = tree.nearest(*p) {
            if d2 < r2 {
                pairs.push((i, j));
                err2 += d2;
            }
        }
    }
    let (fitness, inlier_rmse) = if pairs.is_empty() {
        (0.0, 0.0)
    } else {
        (
            pairs.len() as f64 / src.len() as f64,
            (err2 / pairs.len() as f64).sqrt(),
        )
    };
    Evaluation {
        fitness,
        inlier_rmse,
        pairs,
    }
}

/// Point-to-point ICP of `source` onto `target` (open3d `registration_icp` with
/// `TransformationEstimationPointToPoint(with_scaling = False)`).
///
/// T = `init`; the source is moved by T and evaluated: for each source point its nearest target
/// point is a correspondence if |p - q| < `threshold` (the cloud's unit, e.g. 0.1 m in pi3);
/// fitness = #pairs / #source, inlier_rmse = sqrt(mean |p - q|^2 over pairs). Then up to
/// `max_iteration` times: U = rigid Umeyama on the pairs, T = U T, move the source by U,
/// re-evaluate, and stop when both |fitness change| < `relative_fitness` and |rmse change| <
/// `relative_rmse`. With fewer than 3 pairs the update is the identity (open3d's Eigen solver
/// has nothing to fit), so the next evaluation repeats and the loop stops.
///
/// Errors: empty source or target, non-positive or non-finite threshold, or a failing Umeyama
/// fit (non-finite or degenerate correspondences).
pub fn icp(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    threshold: f64,
    init: &Matrix4<f64>,
    criteria: &IcpCriteria,
) -> Result<IcpResult, GeomError> {
    if source.is_empty() || target.is_empty() {
        return Err(GeomError::degenerate(format!(
            "icp: empty cloud ({} source, {} target points)",
            source.len(),
            target.len()
        )));
    }
    if !(threshold.is_finite() && threshold > 0.0) {
        return Err(GeomError::invalid(format!(
            "icp: threshold must be positive, got {threshold}"
        )));
    }
    let tree = KdTree::build(target);
    let mut t = *init;
    let mut moved: Vec<[f64; 3]> = if *init == Matrix4::identity() {
        source.to_vec()
    } else {
        source.iter().map(|p| transform_point(init, *p)).collect()
    };
    let mut eval = evaluate(&moved, &tree, threshold);
    let mut num_iterations = 0;
    for it in 0..criteria.max_iteration {
        num_iterations = it + 1;
        let update = if eval.pairs.len() < 3 {
            Matrix4::identity()
        } else {
            let (s, d): (Vec<[f64; 3]>, Vec<[f64; 3]>) = eval
                .pairs
                .iter()
                .map(|&(i, j)| (moved[i], target[j]))
                .unzip();
            let sim = umeyama(&s, &d, false)
                .map_err(|e| GeomError::with_context(format!("icp iteration {it}"), e))?;
            let mut u = Matrix4::identity();
            u.fixed_view_mut::<3, 3>(0, 0).copy_from(&sim.rotation);
            u.fixed_view_mut::<3, 1>(0, 3).copy_from(&sim.translation);
            u
        };
        t = update * t;
        for p in moved.iter_mut() {
            *p = transform_point(&update, *p);
        }
        let next = evaluate(&moved, &tree, threshold);
        let converged = (eval.fitness - next.fitness).abs() < criteria.relative_fitness
            && (eval.inlier_rmse - next.inlier_rmse).abs() < criteria.relative_rmse;
        eval = next;
        if converged {
            break;
        }
    }
    Ok(IcpResult {
        transformation: t,
        fitness: eval.fitness,
        inlier_rmse: eval.inlier_rmse,
        correspondence_set: eval.pairs,
        num_iterations,
        source_transformed: source.iter().map(|p| transform_point(&t, *p)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each failing input gets its kind, and the message it always had.
    #[test]
    fn failures_carry_their_kind_and_their_words() {
        let p = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let e = crate::umeyama(&p[..2], &p[..2], true).unwrap_err();
        assert_eq!(e.kind(), crate::error::GeomErrorKind::Degenerate);
        assert_eq!(e.to_string(), "umeyama: need at least 3 point pairs, got 2");
        let e = crate::umeyama(&p, &p[..3], true).unwrap_err();
        assert_eq!(e.kind(), crate::error::GeomErrorKind::Shape);
        assert_eq!(e.message(), "umeyama: 4 source points but 3 targets");
        let mut bad = p;
        bad[1][2] = f64::NAN;
        let e = crate::umeyama(&bad, &p, true).unwrap_err();
        assert_eq!(e.kind(), crate::error::GeomErrorKind::Invalid);
        let crit = IcpCriteria::default();
        let e = icp(&p, &p, 0.0, &nalgebra::Matrix4::identity(), &crit).unwrap_err();
        assert_eq!(e.kind(), crate::error::GeomErrorKind::Invalid);
        assert_eq!(e.to_string(), "icp: threshold must be positive, got 0");
        assert_eq!(
            crate::umeyama(&p[..1], &p[..1], false)
                .unwrap_err()
                .to_string(),
            "umeyama: need at least 3 point pairs, got 1"
        );
    }
    use crate::golden::golden_file;
    use crate::golden::max_diff;
    use crate::golden::SafeTensors;

    fn points(flat: &[f64]) -> Vec<[f64; 3]> {
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    #[test]
    fn golden_icp() {
        let st = SafeTensors::open(golden_file("eval/icp.safetensors")).unwrap();
        let src = points(&st.f64s("input.source").unwrap());
        let tgt = points(&st.f64s("input.target").unwrap());
        let thr = st.scalar("input.threshold").unwrap();
        let init_v = st.f64s("input.init").unwrap();
        let init = Matrix4::from_row_slice(&init_v);
        let r = icp(&src, &tgt, thr, &init, &IcpCriteria::default()).unwrap();

        let pscale = src.iter().flatten().fold(1.0f64, |m, x| m.max(x.abs()));
        let t_row: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| (i, j)))
            .map(|(i, j)| r.transformation[(i, j)])
            .collect();
        let dt = max_diff(&t_row, &st.f64s("output.transformation").unwrap());
        let want_fit = st.scalar("output.fitness").unwrap();
        let want_rmse = st.scalar("output.inlier_rmse").unwrap();
        let drmse = (r.inlier_rmse - want_rmse).abs() / want_rmse;
        let moved: Vec<f64> = r.source_transformed.iter().flatten().copied().collect();
        let dm = max_diff(&moved, &st.f64s("output.source_transformed").unwrap());
        let iters = st.i64s("output.num_iterations").unwrap();
        eprintln!(
            "icp: T {dt:e} (point scale {pscale}) fitness {} vs {want_fit} rmse rel {drmse:e} \
             moved {dm:e} iterations {} vs {iters:?}",
            r.fitness, r.num_iterations
        );
        assert!(dt <= 1e-9 * pscale, "transformation {dt:e}");
        assert!(dm <= 1e-9 * pscale, "source_transformed {dm:e}");
        assert_eq!(r.fitness, want_fit);
        assert!(drmse <= 1e-9, "rmse {drmse:e}");
        assert_eq!(iters, vec![r.num_iterations as i64]);
        let cs = st.i64s("output.correspondence_set").unwrap();
        let mut want: Vec<(usize, usize)> = cs
            .chunks_exact(2)
            .map(|c| (c[0] as usize, c[1] as usize))
            .collect();
        want.sort_unstable();
        assert_eq!(r.correspondence_set, want);
    }

    #[test]
    fn recovers_small_rigid_motion() {
        let src: Vec<[f64; 3]> = (0..400)
            .map(|i| {
                let (a, b) = ((i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05);
                [a, b, (3.0 * a).sin() * 0.2 + b * b * 0.3]
            })
            .collect();
        let rot = nalgebra::Rotation3::from_euler_angles(0.01, -0.02, 0.015).into_inner();
        let tr = Vector3::new(0.01, -0.005, 0.008);
        let tgt: Vec<[f64; 3]> = src
            .iter()
            .map(|p| {
                let q = rot * Vector3::from(*p) + tr;
                [q.x, q.y, q.z]
            })
            .collect();
        let crit = IcpCriteria {
            relative_fitness: 0.0,
            relative_rmse: 1e-12,
            max_iteration: 200,
        };
        let r = icp(&src, &tgt, 0.2, &Matrix4::identity(), &crit).unwrap();
        assert_eq!(r.fitness, 1.0);
        assert!(r.inlier_rmse < 1e-9, "rmse {}", r.inlier_rmse);
        assert!((r.transformation.fixed_view::<3, 3>(0, 0) - rot).amax() < 1e-8);
    }

    #[test]
    fn rejects_bad_input_and_handles_no_pairs() {
        let a = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let id = Matrix4::identity();
        let c = IcpCriteria::default();
        assert!(icp(&[], &a, 0.1, &id, &c).is_err());
        assert!(icp(&a, &a, 0.0, &id, &c).is_err());
        let far = [[10.0, 0.0, 0.0]; 3];
        let r = icp(&far, &a, 0.1, &id, &c).unwrap();
        assert_eq!((r.fitness, r.inlier_rmse, r.num_iterations), (0.0, 0.0, 1));
        assert_eq!(r.transformation, id);
    }
}
