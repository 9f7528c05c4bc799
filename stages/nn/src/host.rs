//! Host-side entry point for callers that hold plain `Vec<f32>` images (the `teacher` stage):
//! no burn types cross the crate boundary.

use burn::tensor::{Device, Tensor, TensorData};

use crate::model::Pi3;

/// Outputs of one forward pass over `B` samples of `N` views at `H x W`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct HostOutput {
    pub batch: usize,
    pub views: usize,
    pub height: usize,
    pub width: usize,
    /// `[B, N, H, W, 3]` camera-frame points.
    pub local_points: Vec<f32>,
    /// `[B, N, H, W]` confidence logits.
    pub conf: Vec<f32>,
    /// `[B, N, 4, 4]` camera-to-world poses.
    pub camera_poses: Vec<f32>,
}

/// Why a host forward was refused.
#[derive(Debug, thiserror::Error)]
pub enum HostError {
    #[error("images hold {got} values, [B={b}, N={n}, 3, H={h}, W={w}] needs {need}")]
    Shape {
        got: usize,
        need: usize,
        b: usize,
        n: usize,
        h: usize,
        w: usize,
    },
    #[error("image size {h}x{w} is not a positive multiple of the patch size {patch}")]
    NotPatchMultiple { h: usize, w: usize, patch: usize },
}

impl Pi3 {
    /// The device the model's parameters live on (where [`load_pi3`](crate::load_pi3) or
    /// [`Pi3::new`] put them).
    pub fn device(&self) -> Device {
        self.encoder.cls_token.val().device()
    }

    /// Runs the model on `imgs` `[B, N, 3, H, W]` in [0, 1] on the device its parameters live
    /// on ([`Pi3::device`]: `flex` for a model loaded with [`load_pi3_cpu`](crate::load_pi3_cpu),
    /// a wgpu adapter for one loaded on [`device_from_name`](crate::device::device_from_name)`("wgpu")`);
    /// the outputs come back to host memory.
    pub fn forward_host(
        &self,
        imgs: Vec<f32>,
        b: usize,
        n: usize,
        h: usize,
        w: usize,
    ) -> Result<HostOutput, HostError> {
        self.forward_host_on(imgs, b, n, h, w, &self.device())
    }

    /// [`Pi3::forward_host`] with the input put on `device`, which must be the model's device
    /// (or its autodiff wrapper): burn does not move tensors between backends on its own.
    pub fn forward_host_on(
        &self,
        imgs: Vec<f32>,
        b: usize,
        n: usize,
        h: usize,
        w: usize,
        device: &Device,
    ) -> Result<HostOutput, HostError> {
        let need = b * n * 3 * h * w;
        if imgs.len() != need || need == 0 {
            return Err(HostError::Shape {
                got: imgs.len(),
                need,
                b,
                n,
                h,
                w,
            });
        }
        let p = self.config.patch_size;
        if !h.is_multiple_of(p) || !w.is_multiple_of(p) {
            return Err(HostError::NotPatchMultiple { h, w, patch: p });
        }
        let x = Tensor::<5>::from_data(
            TensorData::new(imgs, [b, n, 3, h, w]),
            (device, self.dtype()),
        );
        let out = self.forward(x);
        let v = |t: TensorData| t.try_to_vec_as::<f32>().expect("float outputs");
        Ok(HostOutput {
            batch: b,
            views: n,
            height: h,
            width: w,
            local_points: v(out.local_points.to_data()),
            conf: v(out.conf.to_data()),
            camera_poses: v(out.camera_poses.to_data()),
        })
    }
}
