//! Reconstruction metrics: accuracy, completion and normal consistency (pi3
//! `mv_recon/utils.py accuracy / completion`, eval.py steps 5-10), and the whole chain
//! Umeyama -> ICP -> normals -> metrics.

use crate::error::GeomError;
use nalgebra::Matrix4;
use rayon::prelude::*;

use crate::icp::{icp, IcpCriteria, IcpResult};
use crate::kdtree::KdTree;
use crate::normals::{estimate_normals, DEFAULT_NORMAL_KNN};
use crate::umeyama::umeyama;

/// Accuracy / completion / normal consistency of one reconstruction (field order as eval.py
/// reports them). Distances are in the clouds' unit (metres in pi3's scenes; OTT3R's tables
/// convert to cm); normal consistencies are unitless |cos| in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReconMetrics {
    /// Mean over predicted points of the distance to the nearest GT point.
    pub acc: f64,
    /// Median of the same distances (numpy median: mean of the two middle values if even).
    pub acc_med: f64,
    /// Mean over GT points of the distance to the nearest predicted point.
    pub comp: f64,
    /// Median of the same distances.
    pub comp_med: f64,
    /// Mean over predicted points p of |n_G[nn(p)] . n_P[p]|.
    pub nc1: f64,
    /// Median of the same.
    pub nc1_med: f64,
    /// Mean over GT points g of |n_G[g] . n_P[nn(g)]|.
    pub nc2: f64,
    /// Median of the same.
    pub nc2_med: f64,
    /// (nc1 + nc2) / 2 (eval.py's NC-mean).
    pub nc: f64,
    /// (nc1_med + nc2_med) / 2 (eval.py's NC-med).
    pub nc_med: f64,
}

/// For each query point, its nearest reference point: `(reference index, Euclidean distance)`,
/// distance in the points' unit. Ties go to the smaller index. Empty if `reference` is empty.
pub fn nearest_neighbours(queries: &[[f64; 3]], reference: &[[f64; 3]]) -> Vec<(usize, f64)> {
    if reference.is_empty() {
        return Vec::new();
    }
    let tree = KdTree::build(reference);
    queries
        .par_iter()
        .map(|q| {
            let (i, d2) = tree.nearest(*q).unwrap_or((0, f64::NAN));
            (i, d2.sqrt())
        })
        .collect()
}

/// numpy's pairwise summation of a contiguous float64 array (8 accumulators, blocks of 128),
/// reproduced so that means agree with `np.mean` to the last bit.
fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |s, &x| s + x)
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let full = n - n % 8;
        for chunk in a[8..full].chunks_exact(8) {
            for j in 0..8 {
                r[j] += chunk[j];
            }
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[full..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.mean`: pairwise sum / n (NaN for an empty slice).
pub fn np_mean(a: &[f64]) -> f64 {
    pairwise_sum(a) / a.len() as f64
}

/// `np.median`: the middle value, or the mean (a + b) / 2 of the two middle values for an even
/// count (NaN for an empty slice).
pub fn np_median(a: &[f64]) -> f64 {
    let n = a.len();
    if n == 0 {
        return f64::NAN;
    }
    let mut v = a.to_vec();
    v.sort_unstable_by(f64::total_cmp);
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn abs_dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    // Products summed left to right, as `np.sum(a * b, axis=-1)` does for 3 elements.
    (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs()
}

/// Accuracy, completion and normal consistency of a prediction P (normals n_P) against GT G
/// (normals n_G), already in the same frame and unit.
///
/// acc / acc_med = mean / median over p of min_g |p - g|; comp / comp_med = mean / median over
/// g of min_p |g - p|; nc1 = mean_p |n_G[nn_G(p)] . n_P[p]|, nc2 = mean_g |n_G[g] . n_P[nn_P(g)]|
/// (and medians); nc = (nc1 + nc2) / 2, nc_med = (nc1_med + nc2_med) / 2. Distances in the
/// clouds' unit. Normals need not be oriented (|dot|) and should be unit length.
///
/// Errors: an empty cloud, or a normals array whose length differs from its cloud's.
pub fn recon_metrics(
    pred: &[[f64; 3]],
    pred_normals: &[[f64; 3]],
    gt: &[[f64; 3]],
    gt_normals: &[[f64; 3]],
) -> Result<ReconMetrics, GeomError> {
    if pred.is_empty() || gt.is_empty() {
        return Err(GeomError::degenerate(format!(
            "recon_metrics: empty cloud ({} predicted, {} GT points)",
            pred.len(),
            gt.len()
        )));
    }
    if pred_normals.len() != pred.len() || gt_normals.len() != gt.len() {
        return Err(GeomError::shape(format!(
            "recon_metrics: {} predicted points but {} normals, {} GT points but {} normals",
            pred.len(),
            pred_normals.len(),
            gt.len(),
            gt_normals.len()
        )));
    }
    let acc_nn = nearest_neighbours(pred, gt);
    let comp_nn = nearest_neighbours(gt, pred);
    let acc_d: Vec<f64> = acc_nn.iter().map(|&(_, d)| d).collect();
    let comp_d: Vec<f64> = comp_nn.iter().map(|&(_, d)| d).collect();
    let nc1_v: Vec<f64> = acc_nn
        .iter()
        .zip(pred_normals)
        .map(|(&(j, _), n)| abs_dot(&gt_normals[j], n))
        .collect();
    let nc2_v: Vec<f64> = comp_nn
        .iter()
        .zip(gt_normals)
        .map(|(&(j, _), n)| abs_dot(n, &pred_normals[j]))
        .collect();
    let (nc1, nc1_med, nc2, nc2_med) = (
        np_mean(&nc1_v),
        np_median(&nc1_v),
        np_mean(&nc2_v),
        np_median(&nc2_v),
    );
    Ok(ReconMetrics {
        acc: np_mean(&acc_d),
        acc_med: np_median(&acc_d),
        comp: np_mean(&comp_d),
        comp_med: np_median(&comp_d),
        nc1,
        nc1_med,
        nc2,
        nc2_med,
        nc: (nc1 + nc2) / 2.0,
        nc_med: (nc1_med + nc2_med) / 2.0,
    })
}

/// Everything the reconstruction chain produces, for inspection and tests.
#[derive(Debug, Clone, PartialEq)]
pub struct ReconChain {
    /// The Sim3 that maps the prediction onto the GT (fitted on valid pixels).
    pub sim3: crate::umeyama::Sim3,
    /// ICP refinement of the Sim3-aligned prediction onto the GT.
    pub icp: IcpResult,
    /// Normals of the ICP-moved prediction (`icp.source_transformed`).
    pub pred_normals: Vec<[f64; 3]>,
    /// Normals of the GT cloud (valid pixels).
    pub gt_normals: Vec<[f64; 3]>,
    /// The final metrics.
    pub metrics: ReconMetrics,
}

/// ICP -> normals -> metrics on clouds already Sim3-aligned (eval.py steps 8-10): ICP of `pred`
/// onto `gt` from the identity with `icp_threshold` (the clouds' unit; pi3 uses 0.1 m, or 100
/// for DTU in mm), 30-NN normals of the moved prediction and of the GT, then [`recon_metrics`].
pub fn recon_after_alignment(
    pred: &[[f64; 3]],
    gt: &[[f64; 3]],
    icp_threshold: f64,
) -> Result<(IcpResult, Vec<[f64; 3]>, Vec<[f64; 3]>, ReconMetrics), GeomError> {
    let reg = icp(
        pred,
        gt,
        icp_threshold,
        &Matrix4::identity(),
        &IcpCriteria::default(),
    )?;
    let pred_normals = estimate_normals(&reg.source_transformed, DEFAULT_NORMAL_KNN);
    let gt_normals = estimate_normals(gt, DEFAULT_NORMAL_KNN);
    let m = recon_metrics(&reg.source_transformed, &pred_normals, gt, &gt_normals)?;
    Ok((reg, pred_normals, gt_normals, m))
}

/// pi3's whole reconstruction evaluation of one sequence: Umeyama Sim3 (with scale) of the
/// predicted points onto the GT over pixels where `valid` is true, both clouds restricted to
/// those pixels (same order), then [`recon_after_alignment`] with `icp_threshold` (GT unit).
/// `pred`, `gt` and `valid` are per pixel, flattened in the same order (e.g. (N, H, W)).
///
/// Errors: mismatched lengths, and any error of the Umeyama fit, ICP or metrics.
pub fn reconstruction_metrics(
    pred: &[[f64; 3]],
    gt: &[[f64; 3]],
    valid: &[bool],
    icp_threshold: f64,
) -> Result<ReconChain, GeomError> {
    if pred.len() != gt.len() || valid.len() != pred.len() {
        return Err(GeomError::shape(format!(
            "reconstruction_metrics: {} predicted points, {} GT points, {} mask entries",
            pred.len(),
            gt.len(),
            valid.len()
        )));
    }
    let (x, y): (Vec<[f64; 3]>, Vec<[f64; 3]>) = pred
        .iter()
        .zip(gt)
        .zip(valid)
        .filter(|(_, &v)| v)
        .map(|((p, g), _)| (*p, *g))
        .unzip();
    let sim3 = umeyama(&x, &y, true)?;
    let aligned: Vec<[f64; 3]> = x.iter().map(|p| sim3.apply(*p)).collect();
    let (icp, pred_normals, gt_normals, metrics) =
        recon_after_alignment(&aligned, &y, icp_threshold)?;
    Ok(ReconChain {
        sim3,
        icp,
        pred_normals,
        gt_normals,
        metrics,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::golden_file;
    use crate::golden::SafeTensors;

    fn points(flat: &[f64]) -> Vec<[f64; 3]> {
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    fn fields(m: &ReconMetrics) -> [(&'static str, f64); 10] {
        [
            ("acc", m.acc),
            ("acc_med", m.acc_med),
            ("comp", m.comp),
            ("comp_med", m.comp_med),
            ("nc1", m.nc1),
            ("nc1_med", m.nc1_med),
            ("nc2", m.nc2),
            ("nc2_med", m.nc2_med),
            ("nc", m.nc),
            ("nc_med", m.nc_med),
        ]
    }

    /// Largest relative difference of all ten metrics against `{prefix}{name}` in the file.
    fn worst_rel(st: &SafeTensors, prefix: &str, m: &ReconMetrics) -> f64 {
        fields(m)
            .iter()
            .map(|(name, v)| {
                let want = st.scalar(&format!("{prefix}{name}")).unwrap();
                (v - want).abs() / want.abs()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn golden_recon_metrics() {
        let st = SafeTensors::open(golden_file("eval/recon_metrics.safetensors")).unwrap();
        for case in ["", "case2."] {
            let get = |n: &str| points(&st.f64s(&format!("input.{case}{n}")).unwrap());
            let (p, np_, g, ng) = (
                get("points_pred"),
                get("normals_pred"),
                get("points_gt"),
                get("normals_gt"),
            );
            let m = recon_metrics(&p, &np_, &g, &ng).unwrap();
            let rel = worst_rel(&st, &format!("output.{case}"), &m);
            eprintln!("recon_metrics {case:?}: largest relative difference {rel:e}");
            assert!(rel <= 1e-12, "{case}: {rel:e}");
        }
        // Neighbour distances and indices of the main case.
        let p = points(&st.f64s("input.points_pred").unwrap());
        let g = points(&st.f64s("input.points_gt").unwrap());
        for (name, nn) in [
            ("acc", nearest_neighbours(&p, &g)),
            ("comp", nearest_neighbours(&g, &p)),
        ] {
            let idx: Vec<i64> = nn.iter().map(|&(i, _)| i as i64).collect();
            assert_eq!(idx, st.i64s(&format!("output.{name}_nn_index")).unwrap());
            let d: Vec<f64> = nn.iter().map(|&(_, d)| d).collect();
            let dd =
                crate::golden::max_diff(&d, &st.f64s(&format!("output.{name}_nn_dist")).unwrap());
            eprintln!("{name}_nn_dist: max diff {dd:e}");
            assert!(dd <= 1e-15, "{name}: {dd:e}");
        }
    }

    /// The four golden files form one chain; from the ICP inputs on, our chain must reproduce
    /// the final metrics.
    #[test]
    fn golden_chain_from_icp() {
        let icp_st = SafeTensors::open(golden_file("eval/icp.safetensors")).unwrap();
        let rm = SafeTensors::open(golden_file("eval/recon_metrics.safetensors")).unwrap();
        let src = points(&icp_st.f64s("input.source").unwrap());
        let tgt = points(&icp_st.f64s("input.target").unwrap());
        let thr = icp_st.scalar("input.threshold").unwrap();
        let (reg, pn, gn, m) = recon_after_alignment(&src, &tgt, thr).unwrap();
        let rel = worst_rel(&rm, "output.", &m);
        eprintln!("chain from ICP inputs: largest relative metric difference {rel:e}");
        assert!(rel <= 1e-9, "{rel:e}");
        // Intermediate links: moved points and normals against the next files' inputs.
        let nst = SafeTensors::open(golden_file("eval/estimate_normals.safetensors")).unwrap();
        let moved: Vec<f64> = reg.source_transformed.iter().flatten().copied().collect();
        let dm = crate::golden::max_diff(&moved, &nst.f64s("input.points_pred").unwrap());
        let pscale = moved.iter().fold(1.0f64, |m, x| m.max(x.abs()));
        assert!(dm <= 1e-9 * pscale, "moved points {dm:e}");
        for (n, name) in [(&pn, "input.normals_pred"), (&gn, "input.normals_gt")] {
            let want = points(&rm.f64s(name).unwrap());
            let min_dot = n
                .iter()
                .zip(&want)
                .map(|(a, b)| abs_dot(a, b))
                .fold(f64::INFINITY, f64::min);
            assert!(min_dot >= 1.0 - 1e-9, "{name}: {min_dot}");
        }
    }

    /// The full chain from the raw point maps, in float64: the golden chain took the float32
    /// Umeyama path (pred_cloud differs by ~1e-6 relative), so only a loose match is expected.
    #[test]
    fn golden_chain_from_point_maps() {
        let um = SafeTensors::open(golden_file("eval/umeyama.safetensors")).unwrap();
        let rm = SafeTensors::open(golden_file("eval/recon_metrics.safetensors")).unwrap();
        let pred = points(&um.f64s("input.pred_pts").unwrap());
        let gt = points(&um.f64s("input.gt_pts").unwrap());
        let valid = um.bools("input.valid_mask").unwrap();
        // The chain's ICP step is the one `eval/icp` records: its threshold and iteration count.
        let icp = SafeTensors::open(golden_file("eval/icp.safetensors")).unwrap();
        let threshold = icp.scalar("input.threshold").unwrap();
        let chain = reconstruction_metrics(&pred, &gt, &valid, threshold).unwrap();
        let rel = worst_rel(&rm, "output.", &chain.metrics);
        eprintln!("chain from point maps (float64): largest relative metric difference {rel:e}");
        assert!(rel <= 1e-5, "{rel:e}");
        assert_eq!(
            chain.icp.num_iterations as i64,
            icp.i64s("output.num_iterations").unwrap()[0]
        );
    }

    #[test]
    fn numpy_mean_and_median() {
        assert_eq!(np_median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(np_median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(np_median(&[]).is_nan());
        let v: Vec<f64> = (0..1000).map(|i| 0.1 * i as f64).collect();
        assert!((np_mean(&v) - 49.95).abs() < 1e-12);
        assert_eq!(np_mean(&[1.0, 2.0]), 1.5);
    }

    #[test]
    fn rejects_bad_input() {
        let a = [[0.0; 3]; 3];
        assert!(recon_metrics(&[], &[], &a, &a).is_err());
        assert!(recon_metrics(&a, &a[..2], &a, &a).is_err());
        assert!(reconstruction_metrics(&a, &a, &[true], 0.1).is_err());
    }
}
