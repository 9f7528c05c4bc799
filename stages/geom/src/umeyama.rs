//! Umeyama similarity (Sim3) alignment, as pi3's `mv_recon/utils.py umeyama`.

use crate::error::GeomError;
use nalgebra::{DMatrix, Matrix3, Vector3};

/// A similarity transform `p' = scale * rotation * p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sim3 {
    /// Isotropic scale c (unitless; 1 for a rigid fit).
    pub scale: f64,
    /// Rotation R (proper, det +1).
    pub rotation: Matrix3<f64>,
    /// Translation t, in the destination's units (metres in the eval protocol).
    pub translation: Vector3<f64>,
}

impl Sim3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Sim3 {
            scale: 1.0,
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// `c * R p + t`: a source-frame point (e.g. the predicted world) in the destination frame
    /// (the GT world), in the destination's units.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let q = self.rotation * Vector3::new(p[0], p[1], p[2]) * self.scale + self.translation;
        [q.x, q.y, q.z]
    }
}

/// Least-squares similarity mapping `src` onto `dst` (Umeyama 1991), point i to point i.
///
/// With X = src and Y = dst (n points, any consistent unit, e.g. metres):
/// mu_x, mu_y the means; var_x = mean |x - mu_x|^2; C = (1/n) sum (y - mu_y)(x - mu_x)^T;
/// SVD C = U diag(D) V^T with D descending; S = diag(1, 1, -1) if det(U) det(V^T) < 0 else I;
/// R = U S V^T; c = trace(diag(D) S) / var_x when `with_scale`, else 1; t = mu_y - c R mu_x.
/// The S fix keeps R a proper rotation even when the best orthogonal fit is a reflection.
///
/// Errors: fewer than 3 points, different lengths, non-finite coordinates, a zero-variance
/// source (all points equal), or an SVD that does not converge.
pub fn umeyama(src: &[[f64; 3]], dst: &[[f64; 3]], with_scale: bool) -> Result<Sim3, GeomError> {
    umeyama_weighted(src, dst, None, with_scale)
}

/// [`umeyama`] with a non-negative weight per pair: the means, `var_x` and `C` become weighted
/// averages (divided by the sum of weights instead of n). With `None` every weight is 1 and the
/// arithmetic is exactly [`umeyama`]'s. Errors also when the weights are not finite and
/// non-negative, or fewer than 3 are positive.
pub fn umeyama_weighted(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    weights: Option<&[f64]>,
    with_scale: bool,
) -> Result<Sim3, GeomError> {
    check_pairs(src, dst, weights)?;
    let m = Moments::of(src, dst, weights);
    // Relative test: a tiny absolute threshold would reject legitimately small (mm) clouds.
    let spread = m.mu_x.amax().max(1.0);
    if !(m.var_x > (spread * f64::EPSILON).powi(2)) {
        return Err(GeomError::degenerate(format!(
            "umeyama: degenerate source (variance {:e})",
            m.var_x
        )));
    }
    let (rotation, trace_ds) = proper_rotation(&m.cov)?;
    let scale = if with_scale { trace_ds / m.var_x } else { 1.0 };
    let translation = m.mu_y - rotation * m.mu_x * scale;
    Ok(Sim3 {
        scale,
        rotation,
        translation,
    })
}

/// The errors [`umeyama_weighted`] promises about its inputs, weights first.
fn check_pairs(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    weights: Option<&[f64]>,
) -> Result<(), GeomError> {
    if let Some(w) = weights {
        if w.len() != src.len() {
            return Err(GeomError::shape(format!(
                "umeyama: {} points but {} weights",
                src.len(),
                w.len()
            )));
        }
        if w.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(GeomError::invalid(
                "umeyama: a weight is negative or not finite",
            ));
        }
        let positive = w.iter().filter(|x| **x > 0.0).count();
        if positive < 3 {
            return Err(GeomError::degenerate(format!(
                "umeyama: need at least 3 pairs of positive weight, got {positive}"
            )));
        }
    }
    if src.len() != dst.len() {
        return Err(GeomError::shape(format!(
            "umeyama: {} source points but {} targets",
            src.len(),
            dst.len()
        )));
    }
    if src.len() < 3 {
        return Err(GeomError::degenerate(format!(
            "umeyama: need at least 3 point pairs, got {}",
            src.len()
        )));
    }
    if src
        .iter()
        .chain(dst)
        .any(|p| p.iter().any(|x| !x.is_finite()))
    {
        return Err(GeomError::invalid("umeyama: non-finite coordinate"));
    }
    Ok(())
}

/// The weighted means of both clouds, the source variance `var_x = Σ w |x - mu_x|² / Σ w` and
/// the cross-covariance `cov = Σ w (y - mu_y)(x - mu_x)ᵀ / Σ w`.
struct Moments {
    mu_x: Vector3<f64>,
    mu_y: Vector3<f64>,
    var_x: f64,
    cov: Matrix3<f64>,
}

impl Moments {
    fn of(src: &[[f64; 3]], dst: &[[f64; 3]], weights: Option<&[f64]>) -> Moments {
        let weight = |i: usize| weights.map_or(1.0, |w| w[i]);
        let n: f64 = (0..src.len()).map(weight).sum();
        let mean = |pts: &[[f64; 3]]| {
            let mut m = Vector3::zeros();
            for (i, p) in pts.iter().enumerate() {
                m += Vector3::new(p[0], p[1], p[2]) * weight(i);
            }
            m / n
        };
        let mu_x = mean(src);
        let mu_y = mean(dst);
        let mut var_x = 0.0;
        let mut cov = Matrix3::<f64>::zeros();
        for (i, (x, y)) in src.iter().zip(dst).enumerate() {
            let w = weight(i);
            let dx = Vector3::new(x[0], x[1], x[2]) - mu_x;
            let dy = Vector3::new(y[0], y[1], y[2]) - mu_y;
            var_x += w * dx.norm_squared();
            cov += dy * dx.transpose() * w;
        }
        Moments {
            mu_x,
            mu_y,
            var_x: var_x / n,
            cov: cov / n,
        }
    }
}

/// `R = U S Vᵀ` from the SVD `cov = U diag(D) Vᵀ`, with `S = diag(1, 1, -1)` when
/// `det(U) det(Vᵀ) < 0` (else I) so `R` is a proper rotation, and `trace(diag(D) S)`, the
/// scale's numerator.
fn proper_rotation(cov: &Matrix3<f64>) -> Result<(Matrix3<f64>, f64), GeomError> {
    // The dynamic-size SVD takes nalgebra's general Golub-Kahan path; the special 3x3 path goes
    // through the eigenvectors of C^T C, which squares the conditioning and loses the small
    // singular vector that the reflection fix depends on.
    let svd = DMatrix::from_iterator(3, 3, cov.iter().copied())
        .try_svd(true, true, f64::EPSILON, 0)
        .ok_or(GeomError::degenerate("umeyama: SVD did not converge"))?;
    let (u, v_t) = match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => (u, v_t),
        _ => {
            return Err(GeomError::degenerate(
                "umeyama: SVD returned no singular vectors",
            ))
        }
    };
    let u = Matrix3::from_iterator(u.iter().copied());
    let v_t = Matrix3::from_iterator(v_t.iter().copied());
    let d = &svd.singular_values;
    let mut s = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        s.z = -1.0;
    }
    let rotation = u * Matrix3::from_diagonal(&s) * v_t;
    Ok((rotation, d[0] * s.x + d[1] * s.y + d[2] * s.z))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::golden_file;
    use crate::golden::SafeTensors;

    fn points(flat: &[f64]) -> Vec<[f64; 3]> {
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    /// (3, n) column-major-by-point layout of the mirror case to a point list.
    fn columns(flat: &[f64], n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| [flat[i], flat[n + i], flat[2 * n + i]])
            .collect()
    }

    use crate::golden::max_diff;

    fn flat(s: &Sim3) -> (Vec<f64>, Vec<f64>) {
        // Row-major R to match the file's [3, 3] layout.
        let r = (0..3)
            .flat_map(|i| (0..3).map(move |j| s.rotation[(i, j)]))
            .collect();
        (r, s.translation.iter().copied().collect())
    }

    #[test]
    fn golden_umeyama() {
        let st = SafeTensors::open(golden_file("eval/umeyama.safetensors")).unwrap();
        let shape = st.shape("input.pred_pts").unwrap();
        assert_eq!(*shape.last().unwrap(), 3);
        let pred = points(&st.f64s("input.pred_pts").unwrap());
        let gt = points(&st.f64s("input.gt_pts").unwrap());
        let valid = st.bools("input.valid_mask").unwrap();
        assert_eq!(valid.len(), pred.len());
        let x: Vec<_> = pred
            .iter()
            .zip(&valid)
            .filter(|(_, v)| **v)
            .map(|(p, _)| *p)
            .collect();
        let y: Vec<_> = gt
            .iter()
            .zip(&valid)
            .filter(|(_, v)| **v)
            .map(|(p, _)| *p)
            .collect();
        assert_eq!(st.shape("output.pred_cloud").unwrap()[0], x.len());
        let sim = umeyama(&x, &y, true).unwrap();
        let (r, t) = flat(&sim);
        let aligned: Vec<f64> = pred.iter().flat_map(|p| sim.apply(*p)).collect();
        let pred_cloud: Vec<f64> = x.iter().flat_map(|p| sim.apply(*p)).collect();
        let gt_cloud: Vec<f64> = y.iter().flatten().copied().collect();

        for (prefix, tol) in [("output_fp64", 1e-12), ("output", 1e-6)] {
            let ds = (sim.scale - st.scalar(&format!("{prefix}.scale")).unwrap()).abs();
            let dr = max_diff(&r, &st.f64s(&format!("{prefix}.R")).unwrap());
            let dt = max_diff(&t, &st.f64s(&format!("{prefix}.t")).unwrap());
            let da = max_diff(
                &aligned,
                &st.f64s(&format!("{prefix}.aligned_pts")).unwrap(),
            );
            // Translations and points are compared relative to the point scale: the reference's
            // own float32 and float64 paths differ by ~2.4e-6 absolute in metre-sized points
            // (R by 9e-8), so 1e-6 can only be met relative to that scale.
            let ref_aligned = st.f64s(&format!("{prefix}.aligned_pts")).unwrap();
            let pscale = ref_aligned.iter().fold(1.0f64, |m, x| m.max(x.abs()));
            eprintln!(
                "umeyama vs {prefix}: scale {ds:e} R {dr:e} t {dt:e} aligned {da:e} (point scale {pscale})"
            );
            assert!(
                ds <= tol * sim.scale.abs().max(1.0),
                "{prefix} scale {ds:e}"
            );
            assert!(dr <= tol, "{prefix}: R {dr:e}");
            assert!(
                dt <= tol * pscale && da <= tol * pscale,
                "{prefix}: t {dt:e} aligned {da:e}"
            );
        }
        let dp = max_diff(&pred_cloud, &st.f64s("output.pred_cloud").unwrap());
        assert!(
            dp <= 1e-6 * pred_cloud.iter().fold(1.0f64, |m, x| m.max(x.abs())),
            "pred_cloud {dp:e}"
        );
        assert_eq!(gt_cloud, st.f64s("output.gt_cloud").unwrap());

        // Mirrored target: the reflection fix must be taken and R stay proper.
        let ms = st.shape("input.mirror_X").unwrap();
        assert_eq!(ms[0], 3);
        let mx = columns(&st.f64s("input.mirror_X").unwrap(), ms[1]);
        let my = columns(&st.f64s("input.mirror_Y").unwrap(), ms[1]);
        let m = umeyama(&mx, &my, true).unwrap();
        let (r, t) = flat(&m);
        let ds = (m.scale - st.scalar("output.mirror_scale").unwrap()).abs();
        let dr = max_diff(&r, &st.f64s("output.mirror_R").unwrap());
        let dt = max_diff(&t, &st.f64s("output.mirror_t").unwrap());
        eprintln!("umeyama mirror: scale {ds:e} R {dr:e} t {dt:e}");
        // The mirror inputs are float64 already, so the reference is a float64 run.
        assert!(ds <= 1e-12 * m.scale.max(1.0) && dr <= 1e-12 && dt <= 1e-12);
        assert!((m.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn recovers_known_transform_and_rigid_mode() {
        let rot = nalgebra::Rotation3::from_euler_angles(0.3, -0.5, 1.1).into_inner();
        let truth = Sim3 {
            scale: 2.5,
            rotation: rot,
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let src: Vec<[f64; 3]> = (0..20)
            .map(|i| [(i as f64).sin(), (i as f64 * 0.7).cos(), i as f64 * 0.1])
            .collect();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(*p)).collect();
        let s = umeyama(&src, &dst, true).unwrap();
        assert!((s.scale - 2.5).abs() < 1e-12);
        assert!((s.rotation - rot).amax() < 1e-12);
        assert!((s.translation - truth.translation).amax() < 1e-12);
        let rigid = Sim3 {
            scale: 1.0,
            ..truth
        };
        let dst: Vec<_> = src.iter().map(|p| rigid.apply(*p)).collect();
        let s = umeyama(&src, &dst, false).unwrap();
        assert_eq!(s.scale, 1.0);
        assert!((s.rotation - rot).amax() < 1e-12);
    }

    proptest::proptest! {
        #[test]
        fn recovers_random_similarity(
            angles in proptest::array::uniform3(-3.0f64..3.0),
            scale in 0.01f64..100.0,
            t in proptest::array::uniform3(-10.0f64..10.0),
            pts in proptest::collection::vec(proptest::array::uniform3(-5.0f64..5.0), 4..40),
        ) {
            let rot = nalgebra::Rotation3::from_euler_angles(angles[0], angles[1], angles[2]).into_inner();
            let truth = Sim3 { scale, rotation: rot, translation: Vector3::from(t) };
            let dst: Vec<_> = pts.iter().map(|p| truth.apply(*p)).collect();
            // The residual (not R) is checked: for nearly collinear draws R is ill-determined
            // about the line, but the fitted map still reproduces every point.
            if let Ok(s) = umeyama(&pts, &dst, true) {
                let fit: Vec<_> = pts.iter().map(|p| s.apply(*p)).collect();
                let err = fit.iter().zip(&dst).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs())).fold(0.0, f64::max);
                let mag = dst.iter().flatten().fold(1.0f64, |m, x| m.max(x.abs()));
                proptest::prop_assert!(err <= 1e-9 * mag, "residual {err:e}");
                proptest::prop_assert!((s.rotation.determinant() - 1.0).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn rejects_bad_input() {
        let a = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(umeyama(&a[..2], &a[..2], true).is_err());
        assert!(umeyama(&a, &a[..2], true).is_err());
        let mut b = a;
        b[1][2] = f64::NAN;
        assert!(umeyama(&b, &a, true).is_err());
        let same = [[1.0, 2.0, 3.0]; 4];
        assert!(umeyama(&same, &same, true).is_err());
    }
}
