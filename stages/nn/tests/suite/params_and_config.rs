//! Parameter counts and configuration parsing.

use crate::common;

use burn::module::Module;
use burn::tensor::Device;
use common::*;
use ott3r_nn::{Pi3, Pi3Config};

/// `total_parameters N` from full_checkpoint_keys.txt, and the sum over its non-buffer lines.
fn full_checkpoint_totals() -> (usize, usize) {
    let text = std::fs::read_to_string(tiny_dir().join("full_checkpoint_keys.txt")).unwrap();
    let mut total = None;
    let mut sum = 0;
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["total_parameters", n] => total = Some(n.parse().unwrap()),
            [.., n, "buffer"] => {
                let _: usize = n.parse().unwrap();
            }
            [name, .., n] if !name.starts_with("state_dict") => sum += n.parse::<usize>().unwrap(),
            _ => {}
        }
    }
    (total.expect("total_parameters line"), sum)
}

#[test]
fn pi3_preset_param_count() {
    // Draws on the process-global CPU RNG: not while a seeded trainer initialises.
    let _rng = ott3r_nn::train::cpu_rng_lock();
    let (total, sum) = full_checkpoint_totals();
    if shipped_golden() {
        assert_eq!(total, 958_696_732, "the shipped full_checkpoint_keys.txt");
    }
    assert_eq!(sum, total);
    let cfg = Pi3Config::pi3();
    assert_eq!(cfg.param_count(), total);
    // Instantiating the full model allocates nothing: parameters are lazy.
    let model = Pi3::new(&cfg, &Device::flex());
    assert_eq!(model.num_params(), total);
}

#[test]
fn tiny_param_count() {
    // Draws on the process-global CPU RNG: not while a seeded trainer initialises.
    let _rng = ott3r_nn::train::cpu_rng_lock();
    let cfg = tiny_config();
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_dir().join("config.json")).unwrap())
            .unwrap();
    let expected = golden["num_parameters_tiny"].as_u64().unwrap() as usize;
    if shipped_golden() {
        assert_eq!(expected, 626_108, "the shipped pi3_tiny/config.json");
    }
    assert_eq!(cfg.param_count(), expected);
    let model = ott3r_nn::load_pi3(
        &cfg,
        tiny_dir().join("weights.safetensors"),
        &Device::flex(),
    )
    .unwrap();
    assert_eq!(model.num_params(), expected);
    assert_eq!(Pi3::new(&cfg, &Device::flex()).num_params(), expected);
}

#[test]
fn golden_full_size_block_is_the_preset() {
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_dir().join("config.json")).unwrap())
            .unwrap();
    let full: Pi3Config =
        serde_json::from_value(golden["full_size_released_checkpoint"].clone()).unwrap();
    assert_eq!(full.resolved(), Pi3Config::pi3().resolved());
    assert_eq!(full.param_count(), Pi3Config::pi3().param_count());
}

#[test]
fn tiny_block_values() {
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_dir().join("config.json")).unwrap())
            .unwrap();
    let t = &golden["tiny"];
    let cfg = tiny_config();
    let u = |v: &serde_json::Value| v.as_u64().unwrap() as usize;
    assert_eq!(cfg.patch_size, u(&t["patch_size"]));
    assert_eq!(cfg.encoder.blocks.embed_dim, u(&t["encoder"]["embed_dim"]));
    assert_eq!(cfg.encoder.blocks.head_dim(), u(&t["encoder"]["head_dim"]));
    assert_eq!(
        cfg.encoder.pos_embed_grid[0],
        u(&t["encoder"]["pos_embed_grid"][0])
    );
    assert_eq!(cfg.decoder.blocks.depth, u(&t["decoder"]["depth"]));
    assert_eq!(cfg.decoder.blocks.head_dim(), u(&t["decoder"]["head_dim"]));
    assert_eq!(
        cfg.decoder.blocks.qk_norm_eps,
        t["decoder"]["qk_norm_eps"].as_f64().unwrap()
    );
    assert_eq!(
        cfg.head_decoders.blocks.head_dim(),
        u(&t["head_decoders"]["head_dim"])
    );
    assert_eq!(
        cfg.head_decoders.camera_out_dim,
        u(&t["head_decoders"]["camera_out_dim"])
    );
    assert!(!cfg.head_decoders.blocks.layer_scale);
    assert!(cfg.decoder.blocks.qk_norm && !cfg.encoder.blocks.qk_norm);
}

#[test]
fn partial_json_defaults_to_released_values() {
    let c = Pi3Config::from_json_str(r#"{"decoder": {"depth": 4}}"#).unwrap();
    let mut expected = Pi3Config::pi3();
    expected.decoder.blocks.depth = 4;
    assert_eq!(c, expected);
    assert_eq!(Pi3Config::from_json_str("{}").unwrap(), Pi3Config::pi3());
    // A narrower decoder gets an encoder projection and a matching head-decoder input.
    let c = Pi3Config::from_json_str(r#"{"decoder": {"embed_dim": 512}}"#).unwrap();
    assert_eq!(c.head_decoders.in_dim, 1024);
    let err = Pi3Config::from_json_str(r#"{"head_decoders": {"in_dim": 7}}"#)
        .unwrap_err()
        .to_string();
    assert!(err.contains("in_dim 7 must be 2"), "{err}");
}

/// The released model asks for exactly the state-dict entries of full_checkpoint_keys.txt
/// (names and shapes, buffers included), without any weights.
#[test]
fn pi3_preset_state_dict_layout() {
    let text = std::fs::read_to_string(tiny_dir().join("full_checkpoint_keys.txt")).unwrap();
    let mut expected = std::collections::BTreeMap::new();
    for line in text.lines() {
        let Some(open) = line.find('[') else { continue };
        let close = line.find(']').unwrap();
        let name = line[..open].trim().to_string();
        let shape: Vec<usize> = line[open + 1..close]
            .split(',')
            .map(|d| d.trim().parse().unwrap())
            .collect();
        expected.insert(name, shape);
    }
    assert_eq!(expected.len(), 1210);
    let mut b = ott3r_nn::ParamBuilder::fresh(&Device::flex());
    let _model = Pi3::build(&Pi3Config::pi3(), &mut b);
    let requested: std::collections::BTreeMap<_, _> = b.requested().iter().cloned().collect();
    assert_eq!(
        requested.len(),
        b.requested().len(),
        "a key was requested twice"
    );
    let missing: Vec<_> = expected
        .keys()
        .filter(|k| !requested.contains_key(*k))
        .collect();
    let extra: Vec<_> = requested
        .keys()
        .filter(|k| !expected.contains_key(*k))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "not requested: {missing:?}\nnot in checkpoint: {extra:?}"
    );
    for (k, s) in &expected {
        assert_eq!(&requested[k], s, "shape of {k}");
    }
}

/// The student presets against the paper's sizes (102M base, 54M half-size): the analytic count
/// equals the instantiated module's, and the exact numbers are printed.
#[test]
fn student_preset_param_counts() {
    // Draws on the process-global CPU RNG: not while a seeded trainer initialises.
    let _rng = ott3r_nn::train::cpu_rng_lock();
    let dev = Device::flex();
    for (name, lo, hi) in [
        ("ott3r_base", 100e6, 104e6),
        ("ott3r_small", 50e6, 58e6),
        ("tiny", 0.3e6, 3e6),
    ] {
        let c = Pi3Config::preset(name).unwrap();
        let analytic = c.param_count();
        let built = Pi3::new(&c, &dev).num_params();
        println!("{name}: {analytic} parameters");
        assert_eq!(analytic, built, "{name}");
        assert!(
            (lo..hi).contains(&(analytic as f64)),
            "{name}: {analytic} outside [{lo}, {hi})"
        );
    }
    assert!(Pi3Config::preset("nope").is_none());
}

/// The tiny student runs end to end (encoder_proj included) with finite outputs of pi3's shapes.
#[test]
fn tiny_student_forward_shapes() {
    // Draws on the process-global CPU RNG: not while a seeded trainer initialises.
    let _rng = ott3r_nn::train::cpu_rng_lock();
    use burn::tensor::{Distribution, Tensor};
    let dev = Device::flex();
    let c = Pi3Config::student_tiny();
    let m = Pi3::new(&c, &dev);
    assert!(m.encoder_proj.is_some(), "tiny projects 96 -> 128");
    assert!(
        Pi3::new(&Pi3Config::pi3(), &dev).encoder_proj.is_none(),
        "pi3's widths are equal"
    );
    let base = Pi3::new(&Pi3Config::ott3r_base(), &dev);
    assert!(
        base.encoder_proj.is_some(),
        "ott3r_base projects 384 -> 512"
    );
    let x = Tensor::<5>::random([1, 2, 3, 42, 98], Distribution::Uniform(0.0, 1.0), &dev);
    let out = m.forward(x);
    assert_eq!(out.local_points.dims(), [1, 2, 42, 98, 3]);
    assert_eq!(out.conf.dims(), [1, 2, 42, 98, 1]);
    assert_eq!(out.camera_poses.dims(), [1, 2, 4, 4]);
    let v: Vec<f32> = out.local_points.to_data().try_to_vec().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
}
