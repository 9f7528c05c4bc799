//! `forward_file` writes every output and intermediate by name; checked against the golden.

use crate::common;

use common::*;
use ott3r_nn::safetensors::SafeTensors;

#[test]
fn forward_file_matches_golden() {
    let dir = tiny_dir();
    let out = std::env::temp_dir().join(format!("ott3r-nn-fwd-{}.safetensors", std::process::id()));
    ott3r_nn::forward_file(
        dir.join("config.json"),
        dir.join("weights.safetensors"),
        dir.join("inputs.safetensors"),
        &out,
    )
    .expect("forward_file");
    let ours = SafeTensors::read(&out).expect("written file parses");
    let golden = read("outputs.safetensors");
    assert_eq!(
        ours.tensors.keys().collect::<Vec<_>>(),
        golden.tensors.keys().collect::<Vec<_>>(),
        "same tensor names"
    );
    for (name, g) in &golden.tensors {
        let o = &ours.tensors[name];
        assert_eq!(o.shape, g.shape, "{name}");
        assert_eq!(o.dtype, g.dtype, "{name}");
        let (d, m) = diff(&o.to_f64(), &g.to_f64());
        assert!(d <= 1e-5 * m, "{name}: {d:e} vs {m:e}");
    }
    std::fs::remove_file(&out).ok();
}

#[test]
fn forward_file_rejects_bad_input() {
    let dir = tiny_dir();
    let bad =
        std::env::temp_dir().join(format!("ott3r-nn-badin-{}.safetensors", std::process::id()));
    ott3r_nn::safetensors::write_safetensors(
        &bad,
        &[(
            "imgs".into(),
            vec![3, 3, 42, 98],
            ott3r_nn::safetensors::WriteData::F32(vec![0.5; 3 * 3 * 42 * 98]),
        )],
    )
    .unwrap();
    let err = ott3r_nn::forward_file(
        dir.join("config.json"),
        dir.join("weights.safetensors"),
        &bad,
        std::env::temp_dir().join("ott3r-nn-never-written.safetensors"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("[B, N, 3, H, W]") && err.contains("[3, 3, 42, 98]"),
        "{err}"
    );
}
