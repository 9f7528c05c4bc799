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
use std::hash::{BuildHasherDefault, Hasher};

/// The voxel index packed in 64 bits, 21 per axis (offset binary): +-2^20 voxels from the
/// origin, i.e. about 5,000 first-frame depths at `fuse_voxel` 0.005. Farther points (outliers)
/// land in the boundary voxels.
fn pack(p: [f64; 3], edge: f64) -> u64 {
    const HALF: i64 = 1 << 20;
    let mut key = 0u64;
    for v in p {
        let i = ((v / edge).floor() as i64).clamp(-HALF, HALF - 1) + HALF;
        key = (key << 21) | i as u64;
    }
    key
}

#[cfg(test)]
fn unpack(key: u64) -> [i64; 3] {
    const HALF: i64 = 1 << 20;
    let m = (1u64 << 21) - 1;
    [
        ((key >> 42) & m) as i64 - HALF,
        ((key >> 21) & m) as i64 - HALF,
        (key & m) as i64 - HALF,
    ]
}

/// splitmix64's finaliser over the packed index: one lookup per kept pixel, where the default
/// SipHash (built against hostile keys, which voxel indices are not) cost more than the
/// export's own work.
#[derive(Default)]
struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn finish(&self) -> u64 {
        let mut z = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0 << 8) | u64::from(*b);
        }
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = x;
    }
}

/// Per voxel: sums for the means, and the highest confidence.
#[derive(Debug, Clone, Copy, Default)]
struct Voxel {
    sum: [f64; 3],
    rgb: [u64; 3],
    conf: f32,
    n: u32,
}

impl Voxel {
    fn take(&mut self, p: [f64; 3], color: [u8; 3], conf: f32) {
        for a in 0..3 {
            self.sum[a] += p[a];
            self.rgb[a] += u64::from(color[a]);
        }
        self.conf = self.conf.max(conf);
        self.n += 1;
    }
}

/// The voxel grid of one scene.
pub struct Fuser {
    /// Edge in the cloud's units.
    edge: f64,
    cells: HashMap<u64, Voxel, BuildHasherDefault<VoxelHasher>>,
}

/// A voxel edge that cannot make a grid (not finite and positive).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the fusion voxel is {0} units (the first frame has no kept pixel with positive depth?)")]
pub struct VoxelError(pub f64);

/// The fused cloud: positions, colours and confidences, in the grid's order (by voxel index).
pub struct Fused {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
    pub conf: Vec<f32>,
}

impl Fuser {
    /// A grid of `edge` (cloud units, > 0 and finite).
    pub fn new(edge: f64) -> Result<Self, VoxelError> {
        if !(edge.is_finite() && edge > 0.0) {
            return Err(VoxelError(edge));
        }
        Ok(Fuser {
            edge,
            cells: HashMap::default(),
        })
    }

    /// A batch of points (a sample's frames) at once: they are merged by voxel within the batch
    /// first (a sort of its keys), so the grid, larger than the caches, is probed once per
    /// voxel the batch touches rather than once per pixel.
    pub fn add_frame(&mut self, points: &[([f64; 3], [u8; 3], f32)]) {
        let mut keyed: Vec<(u64, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, (p, _, _))| (pack(*p, self.edge), i as u32))
            .collect();
        keyed.sort_unstable();
        let mut k = 0;
        while k < keyed.len() {
            let key = keyed[k].0;
            let mut acc = Voxel::default();
            while k < keyed.len() && keyed[k].0 == key {
                let (p, c, conf) = points[keyed[k].1 as usize];
                acc.take(p, c, conf);
                k += 1;
            }
            self.merge(key, &acc);
        }
    }

    fn merge(&mut self, key: u64, acc: &Voxel) {
        let v = self.cells.entry(key).or_default();
        for a in 0..3 {
            v.sum[a] += acc.sum[a];
            v.rgb[a] += acc.rgb[a];
        }
        v.conf = v.conf.max(acc.conf);
        v.n += acc.n;
    }
    pub fn finish(self) -> Fused {
        let mut cells: Vec<(u64, Voxel)> = self.cells.into_iter().collect();
        // By (x, y, z) voxel index: the packed key orders the same way.
        cells.sort_unstable_by_key(|c| c.0);
        let mut out = Fused {
            points: Vec::with_capacity(cells.len()),
            colors: Vec::with_capacity(cells.len()),
            conf: Vec::with_capacity(cells.len()),
        };
        for (_, v) in cells {
            let n = f64::from(v.n);
            out.points.push(v.sum.map(|s| (s / n) as f32));
            out.colors
                .push(v.rgb.map(|s| ((s as f64 / n).round()) as u8));
            out.conf.push(v.conf);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    impl Fuser {
        /// One point at a time: the reference the batched path must match.
        fn add(&mut self, p: [f64; 3], color: [u8; 3], conf: f32) {
            let mut one = Voxel::default();
            one.take(p, color, conf);
            self.merge(pack(p, self.edge), &one);
        }
    }

    #[test]
    fn a_surface_seen_twice_fuses_to_one_point_per_voxel() {
        let mut f = Fuser::new(0.1).unwrap();
        // A 1 x 1 plane at z = 2 sampled every 0.01, seen by two frames that agree to 1e-4.
        for k in 0..2 {
            for i in 0..100 {
                for j in 0..100 {
                    let p = [
                        i as f64 * 0.01 + 0.005,
                        j as f64 * 0.01 + 0.005,
                        2.05 + 1e-4 * k as f64,
                    ];
                    f.add(p, [100 + 50 * k as u8, 0, 0], 0.2 + 0.5 * k as f32);
                }
            }
        }
        let out = f.finish();
        assert_eq!(out.points.len(), 100, "10 x 10 voxels of the plane");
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
    fn packed_indices_round_trip_and_order_like_the_indices() {
        let pts = [
            [0.0, 0.0, 0.0],
            [-0.05, 3.2, 7.9],
            [1e3, -1e3, 0.01],
            [-2.0, -2.0, -2.0],
            [1e12, -1e12, 0.0],
        ];
        let mut keys: Vec<(u64, [i64; 3])> = pts
            .iter()
            .map(|&p| {
                (
                    pack(p, 0.1),
                    p.map(|v| ((v / 0.1).floor() as i64).clamp(-(1 << 20), (1 << 20) - 1)),
                )
            })
            .collect();
        for (k, idx) in &keys {
            assert_eq!(unpack(*k), *idx);
        }
        keys.sort_by_key(|k| k.0);
        assert!(keys.windows(2).all(|w| w[0].1 < w[1].1), "{keys:?}");
    }

    #[test]
    fn a_frame_at_once_fuses_like_its_points_one_by_one() {
        let pts: Vec<([f64; 3], [u8; 3], f32)> = (0..5000)
            .map(|i| {
                let t = i as f64 * 0.37;
                (
                    [t.sin() * 2.0, t.cos() * 1.5, 3.0 + (0.1 * t).sin()],
                    [(i % 256) as u8, 7, (i % 13) as u8],
                    (i % 10) as f32 / 10.0,
                )
            })
            .collect();
        let (mut a, mut b) = (Fuser::new(0.05).unwrap(), Fuser::new(0.05).unwrap());
        for (p, c, w) in &pts {
            a.add(*p, *c, *w);
        }
        b.add_frame(&pts[..2000]);
        b.add_frame(&pts[2000..]);
        let (a, b) = (a.finish(), b.finish());
        assert_eq!(a.points.len(), b.points.len());
        assert_eq!(a.colors, b.colors);
        assert_eq!(a.conf, b.conf);
        for (p, q) in a.points.iter().zip(&b.points) {
            assert!((0..3).all(|k| (p[k] - q[k]).abs() < 1e-6), "{p:?} {q:?}");
        }
    }

    #[test]
    fn a_bad_edge_is_an_error() {
        assert!(Fuser::new(0.0).is_err() && Fuser::new(f64::NAN).is_err());
    }
}
