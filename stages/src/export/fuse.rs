//! `fused.ply`: the cloud merged on a voxel grid, one point per occupied voxel (the mean of the
//! points in it, their mean colour and their highest confidence). Overlapping frames see the
//! same surface many times over; a long sequence's `points.ply` has tens of millions of points
//! where the scene has a few million distinct ones, and viewers, meshers and splat
//! initialisations want the latter.
//!
//! The voxel edge is a fraction of the scene's first frame's median depth (`fuse_voxel`), so it
//! means the same for a metric teacher and for pi3, whose unit is arbitrary. Memory grows with
//! the number of occupied voxels (the scene's surface at that resolution), not with the frames.

use std::collections::HashMap;

/// Per voxel: sums for the means, and the highest confidence.
#[derive(Debug, Clone, Copy, Default)]
struct Voxel {
    sum: [f64; 3],
    rgb: [u64; 3],
    conf: f32,
    n: u32,
}

/// The voxel grid of one scene.
pub struct Fuser {
    /// Edge in the cloud's units.
    edge: f64,
    cells: HashMap<[i64; 3], Voxel>,
}

/// The fused cloud: positions, colours and confidences, in the grid's order (by voxel index).
pub struct Fused {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub conf: Vec<f32>,
}

impl Fuser {
    /// A grid of `edge` (cloud units, > 0 and finite).
    pub fn new(edge: f64) -> Result<Self, String> {
        if !(edge.is_finite() && edge > 0.0) {
            return Err(format!("the fusion voxel is {edge} units (the first frame has no kept pixel with positive depth?)"));
        }
        Ok(Fuser { edge, cells: HashMap::new() })
    }
    pub fn edge(&self) -> f64 {
        self.edge
    }
    pub fn add(&mut self, p: [f64; 3], color: [u8; 3], conf: f32) {
        let key = p.map(|v| (v / self.edge).floor() as i64);
        let v = self.cells.entry(key).or_default();
        for a in 0..3 {
            v.sum[a] += p[a];
            v.rgb[a] += u64::from(color[a]);
        }
        v.conf = v.conf.max(conf);
        v.n += 1;
    }
    pub fn len(&self) -> usize {
        self.cells.len()
    }
    pub fn finish(self) -> Fused {
        let mut cells: Vec<([i64; 3], Voxel)> = self.cells.into_iter().collect();
        cells.sort_unstable_by_key(|c| c.0);
        let mut out = Fused { points: Vec::with_capacity(cells.len()), colors: Vec::with_capacity(cells.len()), conf: Vec::with_capacity(cells.len()) };
        for (_, v) in cells {
            let n = f64::from(v.n);
            out.points.push(v.sum.map(|s| (s / n) as f32));
            out.colors.push(v.rgb.map(|s| ((s as f64 / n).round()) as u8));
            out.conf.push(v.conf);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_surface_seen_twice_fuses_to_one_point_per_voxel() {
        let mut f = Fuser::new(0.1).unwrap();
        // A 1 x 1 plane at z = 2 sampled every 0.01, seen by two frames that agree to 1e-4.
        for k in 0..2 {
            for i in 0..100 {
                for j in 0..100 {
                    let p = [i as f64 * 0.01 + 0.005, j as f64 * 0.01 + 0.005, 2.05 + 1e-4 * k as f64];
                    f.add(p, [100 + 50 * k as u8, 0, 0], 0.2 + 0.5 * k as f32);
                }
            }
        }
        assert_eq!(f.len(), 100, "10 x 10 voxels of the plane");
        let out = f.finish();
        assert_eq!(out.points.len(), 100);
        for ((p, c), conf) in out.points.iter().zip(&out.colors).zip(&out.conf) {
            // The mean of 100 points per frame at the voxel's centre, both frames averaged.
            let (u, v) = ((p[0] / 0.1).fract(), (p[1] / 0.1).fract());
            assert!((u - 0.5).abs() < 1e-3 && (v - 0.5).abs() < 1e-3, "{p:?}");
            assert!((p[2] - 2.05005).abs() < 1e-5, "{p:?}");
            assert_eq!(*c, [125, 0, 0]);
            assert_eq!(*conf, 0.7);
        }
    }

    #[test]
    fn a_bad_edge_is_an_error() {
        assert!(Fuser::new(0.0).is_err() && Fuser::new(f64::NAN).is_err());
    }
}
