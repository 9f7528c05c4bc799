//! The Pi3 model: encoder → alternating decoder → head decoders → point / conf / camera heads.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::tensor::{DType, Device, Tensor, TensorData};

use crate::config::Pi3Config;
use crate::decoder::{AlternatingDecoder, HeadDecoder};
use crate::encoder::VitEncoder;
use crate::heads::{CameraHead, PixelShuffleHead};
use crate::layers::linear;
use crate::probe::Probe;
use crate::rope::{grid_positions, RopeTables};
use crate::rotation::nearest_rotation_tensor;
use crate::weights::ParamBuilder;
use burn::nn::Linear;

/// Outputs of [`Pi3::forward`].
#[derive(Debug, Clone)]
pub struct Pi3Output {
    /// World-frame points `[B, N, H, W, 3]` = R_n · local + t_n.
    pub points: Tensor<5>,
    /// Camera-frame points `[B, N, H, W, 3]`: with head output (u, v, s), z = exp(s),
    /// point = (u·z, v·z, z).
    pub local_points: Tensor<5>,
    /// Confidence logits `[B, N, H, W, 1]` (apply a sigmoid for probabilities).
    pub conf: Tensor<5>,
    /// Camera-to-world poses `[B, N, 4, 4]`.
    pub camera_poses: Tensor<4>,
}

/// Pi3 with the reference's module tree (parameter names follow the PyTorch state dict).
#[derive(Module, Debug)]
pub struct Pi3 {
    pub encoder: VitEncoder,
    /// `encoder_proj` Linear(encoder width -> decoder width), only when they differ (the
    /// students; pi3's widths are equal).
    pub encoder_proj: Option<Linear>,
    pub decoder: AlternatingDecoder,
    pub point_decoder: HeadDecoder,
    pub conf_decoder: HeadDecoder,
    pub camera_decoder: HeadDecoder,
    pub point_head: PixelShuffleHead,
    pub conf_head: PixelShuffleHead,
    pub camera_head: CameraHead,
    /// ImageNet mean / std (the `image_mean` / `image_std` buffers; not trainable).
    #[module(skip)]
    pub image_mean: [f64; 3],
    #[module(skip)]
    pub image_std: [f64; 3],
    #[module(skip)]
    pub config: Pi3Config,
}

impl Pi3 {
    /// Build the model, taking every tensor from `b` (fresh or from a state dict).
    pub fn build(config: &Pi3Config, b: &mut ParamBuilder) -> Self {
        let c = config;
        let p = c.patch_size;
        let hd = &c.head_decoders;
        let norm = &c.image_normalization;
        let image_mean = b.buffer("image_mean", &[1, 3, 1, 1], &norm.mean.map(f64::from));
        let image_std = b.buffer("image_std", &[1, 3, 1, 1], &norm.std.map(f64::from));
        Self {
            encoder: VitEncoder::new(b, "encoder", &c.encoder, p),
            encoder_proj: (c.encoder.blocks.embed_dim != c.decoder.blocks.embed_dim).then(|| {
                linear(
                    b,
                    "encoder_proj",
                    c.encoder.blocks.embed_dim,
                    c.decoder.blocks.embed_dim,
                    true,
                )
            }),
            decoder: AlternatingDecoder::new(b, &c.decoder),
            point_decoder: HeadDecoder::new(
                b,
                "point_decoder",
                &hd.blocks,
                hd.in_dim,
                hd.point_conf_out_dim,
            ),
            conf_decoder: HeadDecoder::new(
                b,
                "conf_decoder",
                &hd.blocks,
                hd.in_dim,
                hd.point_conf_out_dim,
            ),
            camera_decoder: HeadDecoder::new(
                b,
                "camera_decoder",
                &hd.blocks,
                hd.in_dim,
                hd.camera_out_dim,
            ),
            point_head: PixelShuffleHead::new(b, "point_head", hd.point_conf_out_dim, 3, p),
            conf_head: PixelShuffleHead::new(b, "conf_head", hd.point_conf_out_dim, 1, p),
            camera_head: CameraHead::new(
                b,
                "camera_head",
                c.camera_head.dim,
                c.camera_head.res_blocks,
            ),
            image_mean: [image_mean[0], image_mean[1], image_mean[2]],
            image_std: [image_std[0], image_std[1], image_std[2]],
            config: c.clone(),
        }
    }

    /// A freshly initialised model (parameters materialise lazily on first use).
    pub fn new(config: &Pi3Config, device: &Device) -> Self {
        Self::build(config, &mut ParamBuilder::fresh(device))
    }

    /// `imgs [B, N, 3, H, W]` RGB in [0, 1], H and W multiples of the patch size.
    pub fn forward(&self, imgs: Tensor<5>) -> Pi3Output {
        self.run(imgs, &mut Probe::off())
    }

    /// Like [`Pi3::forward`], also returning every intermediate under its golden name
    /// (`debug.images_normalized`, `debug.encoder_block0`, ...).
    pub fn forward_debug(&self, imgs: Tensor<5>) -> (Pi3Output, BTreeMap<String, TensorData>) {
        let mut probe = Probe::recording();
        let out = self.run(imgs, &mut probe);
        (out, probe.tensors)
    }

    fn run(&self, imgs: Tensor<5>, probe: &mut Probe) -> Pi3Output {
        let [bsz, n, ch, hh, ww] = imgs.dims();
        let p = self.config.patch_size;
        assert!(
            ch == 3,
            "Pi3 expects RGB input [B, N, 3, H, W], got {ch} channels"
        );
        assert!(
            hh % p == 0 && ww % p == 0 && hh > 0 && ww > 0,
            "image size {hh}x{ww} must be a positive multiple of the patch size {p}"
        );
        let (h, w) = (hh / p, ww / p);
        let bn = bsz * n;
        let device = imgs.device();
        let dtype = imgs.dtype();

        let x = self.normalized(imgs, probe);

        // 1. Encoder.
        let enc = self.encoder.forward(x, probe).patch_tokens;
        let enc = match &self.encoder_proj {
            Some(proj) => proj.forward(enc),
            None => enc,
        };

        // 2. Decoder with RoPE positions (registers at (0, 0), patch (r, c) at (r+1, c+1)).
        let r = self.config.decoder.num_register_tokens;
        let positions = grid_positions(r, h, w);
        let t = positions.len();
        probe_positions(probe, &positions, bn);
        let base = self.config.rope.base_freq;
        let dec_rope = RopeTables::new(
            &positions,
            self.config.decoder.blocks.head_dim(),
            base,
            &device,
            dtype,
        );
        let tokens = self.decoder.forward(enc, n, &dec_rope, probe);

        // 3. Head decoders (frame attention, same positions).
        let head_rope = RopeTables::new(
            &positions,
            self.config.head_decoders.blocks.head_dim(),
            base,
            &device,
            dtype,
        );
        let point_tok = self.point_decoder.forward(tokens.clone(), &head_rope);
        let conf_tok = self.conf_decoder.forward(tokens.clone(), &head_rope);
        let cam_tok = self.camera_decoder.forward(tokens, &head_rope);
        probe.put("debug.point_decoder_out", &point_tok);
        probe.put("debug.conf_decoder_out", &conf_tok);
        probe.put("debug.camera_decoder_out", &cam_tok);
        let patches = |x: Tensor<3>| x.narrow(1, r, t - r);

        // 4. Point head: (u, v, s) → (u·e^s, v·e^s, e^s).
        let raw = self.point_head.forward(patches(point_tok), h, w); // [B', H, W, 3]
        probe.put("debug.point_head_raw", &raw);
        let uv = raw.clone().narrow(3, 0, 2);
        let z = raw.narrow(3, 2, 1).exp();
        let local = Tensor::cat(vec![uv * z.clone(), z], 3);

        // 5. Confidence logits.
        let conf = self.conf_head.forward(patches(conf_tok), h, w);

        // 6. Camera head.
        let (rot, trans, poses) = self.cameras(patches(cam_tok), probe, &device, dtype);

        // 7. World points: R·p + t, per view and pixel (as row vectors: p·Rᵀ + tᵀ).
        let flat = local.clone().reshape([bn, hh * ww, 3]);
        let world = flat.matmul(rot.swap_dims(1, 2)) + trans.swap_dims(1, 2);

        Pi3Output {
            points: world.reshape([bsz, n, hh, ww, 3]),
            local_points: local.reshape([bsz, n, hh, ww, 3]),
            conf: conf.reshape([bsz, n, hh, ww, 1]),
            camera_poses: poses.reshape([bsz, n, 4, 4]),
        }
    }

    /// Step 0, ImageNet normalisation, views flattened into the batch.
    fn normalized(&self, imgs: Tensor<5>, probe: &mut Probe) -> Tensor<4> {
        let [bsz, n, _, hh, ww] = imgs.dims();
        let (device, dtype) = (imgs.device(), imgs.dtype());
        let col = |v: [f64; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), (&device, dtype))
        };
        let x = (imgs.reshape([bsz * n, 3, hh, ww]) - col(self.image_mean)) / col(self.image_std);
        probe.put("debug.images_normalized", &x);
        x
    }

    /// Step 6, the camera head: per view its rotation `[B', 3, 3]`, translation `[B', 3, 1]`
    /// and camera-to-world pose `[B', 4, 4]`.
    fn cameras(
        &self,
        patches: Tensor<3>,
        probe: &mut Probe,
        device: &Device,
        dtype: DType,
    ) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
        let bn = patches.dims()[0];
        let cam = self.camera_head.forward(patches);
        probe.put("debug.camera_res_conv_out", &cam.res_out);
        probe.put("debug.camera_pooled", &cam.pooled);
        probe.put("debug.camera_mlp_out", &cam.mlp_out);
        probe.put("debug.camera_t_raw", &cam.t);
        probe.put("debug.camera_rot_raw", &cam.rot);
        // Host SVD for the values, tensor expression for the gradient (rotation.rs).
        let rot = nearest_rotation_tensor(cam.rot.clone());
        let trans = cam.t.reshape([bn, 3, 1]);
        let bottom = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f64, 0.0, 0.0, 1.0], [1, 1, 4]),
            (device, dtype),
        )
        .repeat_dim(0, bn);
        let top = Tensor::cat(vec![rot.clone(), trans.clone()], 2); // [B', 3, 4]
        let poses = Tensor::cat(vec![top, bottom], 1); // [B', 4, 4]
        (rot, trans, poses)
    }

    /// The float dtype of the parameters.
    pub fn dtype(&self) -> DType {
        self.encoder.cls_token.val().dtype()
    }
}

/// The decoder's RoPE positions, repeated per view, for the golden record.
fn probe_positions(probe: &mut Probe, positions: &[[i64; 2]], bn: usize) {
    let t = positions.len();
    probe.put_data("debug.decoder_pos", || {
        let flat: Vec<i64> = (0..bn)
            .flat_map(|_| positions.iter().flatten().copied())
            .collect();
        TensorData::new(flat, [bn, t, 2])
    });
}
