//! Host micro-batches and their conversion to tensors.

use burn::tensor::{Bool, Device, Tensor, TensorData};

use crate::loss::TeacherTarget;

/// One micro-batch of host data: `b` samples of `n` views at `h × w` pixels, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub b: usize,
    pub n: usize,
    pub h: usize,
    pub w: usize,
    /// `[B, N, 3, H, W]` RGB in [0, 1].
    pub imgs: Vec<f32>,
    /// Teacher camera-frame points `[B, N, H, W, 3]` (any value at invalid pixels).
    pub local_points: Vec<f32>,
    /// Teacher confidence in [0, 1], `[B, N, H, W]`.
    pub conf: Vec<f32>,
    /// `[B, N, H, W]`, `true` = valid pixel.
    pub mask: Vec<bool>,
    /// Teacher camera-to-world poses `[B, N, 4, 4]`.
    pub poses: Vec<f32>,
}

impl Batch {
    /// Why the batch cannot be trained on, if it cannot: a field of the wrong length, an image
    /// size that is not a multiple of `patch`, or a non-finite value in the images, the poses,
    /// the confidences or the valid teacher points (invalid pixels may hold anything).
    pub fn problem(&self, patch: usize) -> Option<String> {
        let (b, n, h, w) = (self.b, self.n, self.h, self.w);
        let px = b * n * h * w;
        if px == 0 {
            return Some(format!("empty batch [B={b}, N={n}, H={h}, W={w}]"));
        }
        if h % patch != 0 || w % patch != 0 {
            return Some(format!(
                "image size {h}x{w} is not a multiple of the patch size {patch}"
            ));
        }
        let lens = [
            ("imgs", self.imgs.len(), 3 * px),
            ("local_points", self.local_points.len(), 3 * px),
            ("conf", self.conf.len(), px),
            ("mask", self.mask.len(), px),
            ("poses", self.poses.len(), 16 * b * n),
        ];
        for (name, got, want) in lens {
            if got != want {
                return Some(format!(
                    "`{name}` holds {got} values, [B={b}, N={n}, H={h}, W={w}] needs {want}"
                ));
            }
        }
        let first_bad = |v: &[f32]| v.iter().position(|x| !x.is_finite());
        for (name, v) in [
            ("imgs", &self.imgs),
            ("conf", &self.conf),
            ("poses", &self.poses),
        ] {
            if let Some(i) = first_bad(v) {
                return Some(format!(
                    "`{name}` has a non-finite value ({}) at index {i}",
                    v[i]
                ));
            }
        }
        for (p, &valid) in self.mask.iter().enumerate() {
            let pt = &self.local_points[3 * p..3 * p + 3];
            if valid && pt.iter().any(|x| !x.is_finite()) {
                return Some(format!(
                    "`local_points` has a non-finite value {pt:?} at valid pixel {p}"
                ));
            }
        }
        None
    }

    /// The images as a `[B, N, 3, H, W]` tensor on `device`.
    pub fn imgs_tensor(&self, device: &Device) -> Tensor<5> {
        let shape = [self.b, self.n, 3, self.h, self.w];
        Tensor::from_data(TensorData::new(self.imgs.clone(), shape), device)
    }

    /// The teacher outputs on `device`.
    pub fn target(&self, device: &Device) -> TeacherTarget {
        let (b, n, h, w) = (self.b, self.n, self.h, self.w);
        TeacherTarget {
            local_points: Tensor::from_data(
                TensorData::new(self.local_points.clone(), [b, n, h, w, 3]),
                device,
            ),
            conf: Tensor::from_data(TensorData::new(self.conf.clone(), [b, n, h, w, 1]), device),
            camera_poses: Tensor::from_data(
                TensorData::new(self.poses.clone(), [b, n, 4, 4]),
                device,
            ),
            mask: Tensor::<4, Bool>::from_data(
                TensorData::new(self.mask.clone(), [b, n, h, w]),
                device,
            ),
        }
    }
}
