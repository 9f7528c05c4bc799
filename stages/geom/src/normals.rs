//! Point-cloud normals by local PCA, as open3d `estimate_normals()` with its defaults
//! (pi3 eval.py step 9).

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::kdtree::KdTree;

/// open3d's default `KDTreeSearchParamKNN` neighbourhood size.
pub const DEFAULT_NORMAL_KNN: usize = 30;

/// Unit normals of `points`, one per point, sign arbitrary (unoriented).
///
/// For each point p: N = its `min(k, n)` nearest points (p itself included), mu = mean of N,
/// C = (1/|N|) sum_{q in N} (q - mu)(q - mu)^T, and the normal is the unit eigenvector of C's
/// smallest eigenvalue (the direction of least spread). Unitless; coordinates in any unit.
/// Fewer than 3 neighbours (or k = 0), or a covariance with no finite eigen-decomposition,
/// give (0, 0, 1), as open3d does for under-determined neighbourhoods.
pub fn estimate_normals(points: &[[f64; 3]], k: usize) -> Vec<[f64; 3]> {
    let tree = KdTree::build(points);
    points
        .par_iter()
        .map(|p| {
            let nb = tree.knn(*p, k);
            if nb.len() < 3 {
                return [0.0, 0.0, 1.0];
            }
            let m = nb.len() as f64;
            let mut mu = Vector3::zeros();
            for &(i, _) in &nb {
                mu += Vector3::from(points[i]);
            }
            mu /= m;
            let mut c = Matrix3::<f64>::zeros();
            for &(i, _) in &nb {
                let d = Vector3::from(points[i]) - mu;
                c += d * d.transpose();
            }
            c /= m;
            smallest_eigenvector(&c).unwrap_or([0.0, 0.0, 1.0])
        })
        .collect()
}

/// Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix; `None` when the
/// decomposition is not finite.
fn smallest_eigenvector(c: &Matrix3<f64>) -> Option<[f64; 3]> {
    if c.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(*c);
    let j = (0..3).min_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]))?;
    let v = eig.eigenvectors.column(j);
    let n = v.norm();
    if !(n.is_finite() && n > 0.0) {
        return None;
    }
    Some([v[0] / n, v[1] / n, v[2] / n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::golden_file;
    use crate::golden::SafeTensors;

    fn points(flat: &[f64]) -> Vec<[f64; 3]> {
        flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    #[test]
    fn golden_normals() {
        let st = SafeTensors::open(golden_file("eval/estimate_normals.safetensors")).unwrap();
        for which in ["pred", "gt"] {
            let pts = points(&st.f64s(&format!("input.points_{which}")).unwrap());
            let want = points(&st.f64s(&format!("output.normals_{which}")).unwrap());
            let got = estimate_normals(&pts, DEFAULT_NORMAL_KNN);
            assert_eq!(got.len(), want.len());
            let min_dot = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).abs())
                .fold(f64::INFINITY, f64::min);
            eprintln!(
                "normals {which}: min |n . n_golden| = {min_dot} (1 - {:e})",
                1.0 - min_dot
            );
            assert!(min_dot >= 1.0 - 1e-9, "{which}: {min_dot}");
        }
    }

    #[test]
    fn plane_and_degenerate_cases() {
        let plane: Vec<[f64; 3]> = (0..100)
            .map(|i| {
                let (a, b) = ((i % 10) as f64, (i / 10) as f64);
                [a, b, 0.5 * a - 0.25 * b + 3.0]
            })
            .collect();
        let want = Vector3::new(0.5, -0.25, -1.0).normalize();
        for n in estimate_normals(&plane, 30) {
            assert!((Vector3::from(n).dot(&want).abs() - 1.0).abs() < 1e-12);
        }
        assert_eq!(estimate_normals(&plane[..2], 30), vec![[0.0, 0.0, 1.0]; 2]);
        assert!(estimate_normals(&[], 30).is_empty());
    }
}
