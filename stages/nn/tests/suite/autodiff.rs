//! Gradients flow through the model on burn's autodiff device (feature `autodiff`).
#![cfg(feature = "autodiff")]

use crate::common;

use burn::tensor::Device;
use common::*;
use ott3r_nn::load_pi3;

#[test]
fn gradients_reach_the_parameters() {
    let device = Device::flex().autodiff();
    let cfg = tiny_config();
    let model = load_pi3(&cfg, tiny_dir().join("weights.safetensors"), &device).expect("load");
    let out = model.forward(golden_imgs(&device));
    let loss = out.points.sum() + out.conf.sum() + out.camera_poses.sum();
    let grads = loss.backward();
    let norm = |g: Option<burn::tensor::Tensor<2>>| {
        g.map(|g| g.abs().sum().into_scalar::<f32>()).unwrap_or(0.0)
    };
    let checks = [
        (
            "encoder.pos_embed",
            model
                .encoder
                .pos_embed
                .val()
                .grad(&grads)
                .map(|g| g.flatten::<2>(0, 1)),
        ),
        (
            "encoder.patch_embed.proj.weight",
            model
                .encoder
                .patch_embed
                .weight
                .val()
                .grad(&grads)
                .map(|g| g.flatten::<2>(0, 2)),
        ),
        (
            "register_token",
            model
                .decoder
                .register_token
                .val()
                .grad(&grads)
                .map(|g| g.flatten::<2>(0, 2)),
        ),
        (
            "decoder.1.attn.q_norm.weight",
            model.decoder.blocks[1]
                .attn
                .q_norm
                .as_ref()
                .unwrap()
                .gamma
                .val()
                .grad(&grads)
                .map(|g| g.unsqueeze()),
        ),
        (
            "point_head.proj.weight",
            model.point_head.proj.weight.val().grad(&grads),
        ),
        (
            "conf_head.proj.weight",
            model.conf_head.proj.weight.val().grad(&grads),
        ),
        (
            "camera_head.fc_t.weight",
            model.camera_head.fc_t.weight.val().grad(&grads),
        ),
        // The rotation's SVD runs on the host; its derivative is added back as a tensor
        // expression (rotation.rs), so the rotation head learns too.
        (
            "camera_head.fc_rot.weight",
            model.camera_head.fc_rot.weight.val().grad(&grads),
        ),
    ];
    for (name, g) in checks {
        let n = norm(g);
        println!("{name}: sum|grad| = {n:e}");
        assert!(n > 0.0 && n.is_finite(), "{name} has no gradient");
    }
}
