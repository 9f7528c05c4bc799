//! `ott3r model forward` and the `teacher` stage's `pi3` model, on the golden tiny pi3
//! (`tests/golden/pi3_tiny`, or `$OTT3R_GOLDEN/pi3_tiny`): shapes and hyperparameters come
//! from the golden files.

use crate::common;

use std::path::PathBuf;

use common::*;
use ott3r_stages::io::safetensors::SafeTensors;

fn golden() -> PathBuf {
    let root = std::env::var_os("OTT3R_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("tests/golden"));
    let d = root.join("pi3_tiny");
    assert!(
        d.join("weights.safetensors").is_file(),
        "golden pi3_tiny missing at `{}` (OTT3R_GOLDEN)",
        d.display()
    );
    d
}

/// The issue's short config form, with the values of config.json's `tiny` block.
fn short_config(dir: &std::path::Path) -> PathBuf {
    let c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(golden().join("config.json")).unwrap()).unwrap();
    let t = &c["tiny"];
    let pick = |sec: &str, keys: &[&str]| -> serde_json::Value {
        keys.iter()
            .map(|k| (k.to_string(), t[sec][*k].clone()))
            .collect::<serde_json::Map<_, _>>()
            .into()
    };
    let cfg = serde_json::json!({
        "arch": "pi3",
        "patch_size": t["patch_size"],
        "encoder": pick("encoder", &["embed_dim", "depth", "num_heads", "num_register_tokens", "pos_embed_grid"]),
        "decoder": pick("decoder", &["depth", "num_heads", "num_register_tokens"]),
        "head_decoders": pick("head_decoders", &["embed_dim", "depth", "num_heads", "point_conf_out_dim", "camera_out_dim"]),
    });
    let p = dir.join("model.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&cfg).unwrap()).unwrap();
    p
}

fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let m = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-30);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
        / m
}

#[test]
fn model_forward_matches_the_golden_outputs_from_the_short_config() {
    let d = tempfile::tempdir().unwrap();
    let g = golden();
    let cfg = short_config(d.path());
    let out = d.path().join("out.safetensors");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    ok(ott3r(
        d.path(),
        &[
            "model",
            "forward",
            "--arch",
            "pi3",
            "--config",
            &s(&cfg),
            "--weights",
            &s(&g.join("weights.safetensors")),
            "--input",
            &s(&g.join("inputs.safetensors")),
            "--output",
            &s(&out),
        ],
    ));
    let ours = SafeTensors::open(&out).unwrap();
    let gold = SafeTensors::open(g.join("outputs.safetensors")).unwrap();
    for name in [
        "points",
        "local_points",
        "conf",
        "camera_poses",
        "debug.encoder_tokens",
        "debug.decoder_tokens",
    ] {
        assert_eq!(
            ours.shape(name).unwrap(),
            gold.shape(name).unwrap(),
            "{name}"
        );
        let e = rel_err(&ours.f64s(name).unwrap(), &gold.f64s(name).unwrap());
        assert!(e <= 1e-5, "{name}: max |diff| / max |golden| = {e}");
    }
    // A wrong input shape is an error naming the file, not a panic.
    let bad = d.path().join("bad.safetensors");
    let shape = gold.shape("points").unwrap();
    let (h, w) = (shape[2] + 1, shape[3]);
    let n = 3 * h * w;
    let header = format!(
        "{{\"imgs\":{{\"dtype\":\"F32\",\"shape\":[1,1,3,{h},{w}],\"data_offsets\":[0,{}]}}}}",
        4 * n
    );
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend(std::iter::repeat_n(0u8, 4 * n));
    std::fs::write(&bad, b).unwrap();
    let o = ott3r(
        d.path(),
        &[
            "model",
            "forward",
            "--config",
            &s(&cfg),
            "--weights",
            &s(&g.join("weights.safetensors")),
            "--input",
            &s(&bad),
            "--output",
            &s(&out),
        ],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("bad.safetensors")
            && stderr(&o).contains("multiples of the patch size"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn pi3_teacher_stage_runs_the_network_on_the_samples_and_feeds_the_cache() {
    let d = tempfile::tempdir().unwrap();
    let g = golden();
    let shape = SafeTensors::open(g.join("inputs.safetensors"))
        .unwrap()
        .shape("imgs")
        .unwrap();
    let (h, w) = (shape[3], shape[4]);
    let recipe = format!(
        r#"name: pi3
workdir: work
seed: 5
stages:
  synthetic:
    kind: synthetic
    with: {{scenes: 2, frames: 6, width: {sw}, height: {sh}, kinds: [object]}}
  ingest:
    kind: ingest
    inputs: {{manifest: synthetic.frames}}
  sample:
    kind: sample
    inputs: {{manifest: ingest}}
    with: {{views: 3, strategy: strided, max_samples: 1}}
  teacher:
    kind: teacher
    inputs: {{samples: sample}}
    with:
      model: pi3
      config: {cfg}
      weights: {weights}
      resolution: {w}x{h}
      batch_size: 2
  filter:
    kind: filter
    inputs: {{teacher: teacher}}
    with: {{conf_threshold: 0.0, edge: none}}
  cache:
    kind: quantize
    inputs: {{teacher: teacher, filter: filter}}
"#,
        // Source images twice the model size: the LANCZOS resize path runs too.
        sw = 2 * w,
        sh = 2 * h,
        cfg = g.join("config.json").display(),
        weights = g.join("weights.safetensors").display(),
    );
    std::fs::write(d.path().join("r.yaml"), recipe).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let q = ok(ott3r(d.path(), &["query", "r.yaml", "SELECT count(*) AS n, min(width) AS w, min(height) AS h, min(image_width) AS iw, max(model) AS m FROM teacher", "--format", "csv"]));
    assert_eq!(q, format!("n,w,h,iw,m\n6,{w},{h},{},pi3\n", 2 * w));
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT count(*) AS n FROM cache",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q, "n\n6\n");
    // Rerun: nothing to do; the weights are fingerprinted by content.
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert!(stderr(&o).contains("nothing to do"), "{}", stderr(&o));
    // `precision: bf16`: the teacher reruns in bf16 and its depths stay within bf16's
    // precision of the f32 run's (per view, the cache's median depth).
    let depths = |extra: &[&str]| -> Vec<f64> {
        let mut a = vec![
            "query",
            "r.yaml",
            "SELECT depth_median FROM cache ORDER BY sample_id, \"view\"",
            "--format",
            "csv",
        ];
        a.extend_from_slice(extra);
        ok(ott3r(d.path(), &a))
            .lines()
            .skip(1)
            .map(|l| l.parse().unwrap())
            .collect()
    };
    let f32_depths = depths(&[]);
    let o = ott3r(
        d.path(),
        &["run", "r.yaml", "--set", "teacher.precision=bf16"],
    );
    assert!(
        o.status.success() && stderr(&o).contains("in bf16"),
        "{}",
        stderr(&o)
    );
    let bf16_depths = depths(&["--set", "teacher.precision=bf16"]);
    assert_eq!(bf16_depths.len(), 6);
    for (a, b) in f32_depths.iter().zip(&bf16_depths) {
        assert!(
            (a - b).abs() <= 0.03 * a.abs(),
            "median depth f32 {a} vs bf16 {b}"
        );
    }
    assert_ne!(f32_depths, bf16_depths, "bf16 really ran");
    // Missing weights: a clear error at validation time.
    let bad = std::fs::read_to_string(d.path().join("r.yaml"))
        .unwrap()
        .replace("weights.safetensors", "nope.safetensors");
    std::fs::write(d.path().join("bad.yaml"), bad).unwrap();
    let o = ott3r(d.path(), &["run", "bad.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("nope.safetensors"), "{}", stderr(&o));
}
