//! Parameter counts and configuration parsing.

mod common;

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
    let (total, sum) = full_checkpoint_totals();
    assert_eq!(total, 958_696_732);
    assert_eq!(sum, total);
    let cfg = Pi3Config::pi3();
    assert_eq!(cfg.param_count(), total);
    // Instantiating the full model allocates nothing: parameters are lazy.
    let model = Pi3::new(&cfg, &Device::flex());
    assert_eq!(model.num_params(), total);
}

#[test]
fn tiny_param_count() {
    let cfg = tiny_config();
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tiny_dir().join("config.json")).unwrap())
            .unwrap();
    let expected = golden["num_parameters_tiny"].as_u64().unwrap() as usize;
    assert_eq!(expected, 626_108);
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
    let err = Pi3Config::from_json_str(r#"{"decoder": {"embed_dim": 512}}"#).unwrap_err();
    assert!(err.contains("must equal encoder embed_dim"), "{err}");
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
