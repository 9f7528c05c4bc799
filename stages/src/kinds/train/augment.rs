//! Mirror augmentation of a training sample: every view flipped left-right together with its
//! labels, so the sample shows a mirrored world seen by mirrored cameras. With M = diag(-1, 1,
//! 1), camera-frame points p -> M p (and pixel column u -> W-1-u), camera-to-world poses
//! [R | t] -> [M R M | M t]: a world point X = R p + t becomes M X = (M R M)(M p) + M t, so the
//! labels stay consistent across views and every mirrored rotation is still a rotation
//! (det(M R M) = det R). Not in the paper: `train`'s `flip_augment` (default 0) turns it on.

use ott3r_nn::train::Batch;

/// Mirrors sample `s` of `b` in place (its images, points, confidences, masks and poses).
pub fn mirror_sample(b: &mut Batch, s: usize) {
    let (n, h, w) = (b.n, b.h, b.w);
    let px = h * w;
    for v in 0..n {
        let view = s * n + v;
        for c in 0..3 {
            let plane = &mut b.imgs[(view * 3 + c) * px..(view * 3 + c + 1) * px];
            plane.chunks_mut(w).for_each(|row| row.reverse());
        }
        let pts = &mut b.local_points[view * px * 3..(view + 1) * px * 3];
        for row in pts.chunks_mut(w * 3) {
            for x in 0..w / 2 {
                for k in 0..3 {
                    row.swap(x * 3 + k, (w - 1 - x) * 3 + k);
                }
            }
            row.chunks_mut(3).for_each(|p| p[0] = -p[0]);
        }
        b.conf[view * px..(view + 1) * px]
            .chunks_mut(w)
            .for_each(|row| row.reverse());
        b.mask[view * px..(view + 1) * px]
            .chunks_mut(w)
            .for_each(|row| row.reverse());
        // Row-major 4x4: element (i, j) times s_i s_j with s = (-1, 1, 1, 1).
        let pose = &mut b.poses[view * 16..(view + 1) * 16];
        for i in 0..4 {
            for j in 0..4 {
                if (i == 0) != (j == 0) {
                    pose[i * 4 + j] = -pose[i * 4 + j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two views of one sample, 2 x 3 pixels, with distinct values everywhere.
    fn batch() -> Batch {
        let (n, h, w) = (2, 2, 3);
        let px = n * h * w;
        let pose = |a: f32, t: [f32; 3]| {
            let (c, s) = (a.cos(), a.sin());
            // A rotation about y then about x, and a translation.
            let ry = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
            let rx = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]];
            let mut m = [0.0f32; 16];
            for i in 0..3 {
                for j in 0..3 {
                    m[i * 4 + j] = (0..3).map(|k| rx[i][k] * ry[k][j]).sum();
                }
                m[i * 4 + 3] = t[i];
            }
            m[15] = 1.0;
            m
        };
        Batch {
            b: 1,
            n,
            h,
            w,
            imgs: (0..px * 3).map(|i| i as f32 / 100.0).collect(),
            local_points: (0..px * 3).map(|i| i as f32 + 1.0).collect(),
            conf: (0..px).map(|i| i as f32 / 20.0).collect(),
            mask: (0..px).map(|i| i % 3 != 0).collect(),
            poses: [pose(0.3, [0.5, -0.2, 1.0]), pose(-0.7, [1.5, 0.4, -2.0])].concat(),
        }
    }

    fn world(pose: &[f32], p: &[f32]) -> [f32; 3] {
        let mut x = [0.0; 3];
        for i in 0..3 {
            x[i] = (0..3).map(|k| pose[i * 4 + k] * p[k]).sum::<f32>() + pose[i * 4 + 3];
        }
        x
    }

    #[test]
    fn mirroring_twice_is_the_identity() {
        let b0 = batch();
        let mut b = batch();
        mirror_sample(&mut b, 0);
        assert_ne!(b.imgs, b0.imgs);
        mirror_sample(&mut b, 0);
        assert_eq!(
            (&b.imgs, &b.local_points, &b.conf, &b.mask, &b.poses),
            (&b0.imgs, &b0.local_points, &b0.conf, &b0.mask, &b0.poses)
        );
    }

    #[test]
    fn a_mirrored_pixel_lands_at_the_mirrored_world_point_and_rotations_stay_rotations() {
        let b0 = batch();
        let mut b = batch();
        mirror_sample(&mut b, 0);
        let (h, w) = (b.h, b.w);
        for v in 0..b.n {
            let (p0, p1) = (
                &b0.poses[v * 16..v * 16 + 16],
                &b.poses[v * 16..v * 16 + 16],
            );
            for y in 0..h {
                for x in 0..w {
                    let at = |xx: usize| ((v * h + y) * w + xx) * 3;
                    let q0 = &b0.local_points[at(x)..at(x) + 3];
                    let q1 = &b.local_points[at(w - 1 - x)..at(w - 1 - x) + 3];
                    assert_eq!(q1, [-q0[0], q0[1], q0[2]]);
                    let (x0, x1) = (world(p0, q0), world(p1, q1));
                    for k in 0..3 {
                        let want = if k == 0 { -x0[0] } else { x0[k] };
                        assert!((x1[k] - want).abs() < 1e-5, "{x1:?} vs mirrored {x0:?}");
                    }
                    let i = (v * h + y) * w;
                    assert_eq!(b.conf[i + w - 1 - x], b0.conf[i + x]);
                    assert_eq!(b.mask[i + w - 1 - x], b0.mask[i + x]);
                    for c in 0..3 {
                        let j = ((v * 3 + c) * h + y) * w;
                        assert_eq!(b.imgs[j + w - 1 - x], b0.imgs[j + x]);
                    }
                }
            }
            // R R^T = I and det R = +1 for the mirrored rotation.
            let r = |i: usize, j: usize| p1[i * 4 + j];
            for i in 0..3 {
                for j in 0..3 {
                    let d: f32 = (0..3).map(|k| r(i, k) * r(j, k)).sum();
                    assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
                }
            }
            let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
                - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
                + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
            assert!((det - 1.0).abs() < 1e-5, "{det}");
        }
    }
}
