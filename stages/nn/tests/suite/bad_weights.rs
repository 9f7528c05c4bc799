//! Weight files that do not fit must give errors naming the file and every bad tensor.

use crate::common;

use std::path::PathBuf;

use burn::tensor::Device;
use common::*;
use ott3r_nn::safetensors::{write_safetensors, WriteData};
use ott3r_nn::{load_pi3, LoadError, WeightProblem};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ott3r-nn-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Rewrite the golden weights with `edit` applied to the (name, shape, values) list.
fn rewrite(name: &str, edit: impl FnOnce(&mut Vec<(String, Vec<usize>, WriteData)>)) -> PathBuf {
    let w = read("weights.safetensors");
    let mut entries: Vec<_> = w
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), t.shape.clone(), WriteData::F32(t.to_f32())))
        .collect();
    edit(&mut entries);
    let path = tmp(name);
    write_safetensors(&path, &entries).unwrap();
    path
}

#[test]
fn truncated_file_is_a_named_error() {
    let bytes = std::fs::read(tiny_dir().join("weights.safetensors")).unwrap();
    let path = tmp("truncated.safetensors");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_pi3(&tiny_config(), &path, &Device::flex()).unwrap_err();
    let msg = err.to_string();
    println!("{msg}");
    assert!(matches!(err, LoadError::File(_)));
    assert!(msg.contains("truncated.safetensors"), "{msg}");
    assert!(msg.contains("corrupt or truncated"), "{msg}");

    // Header cut short too.
    std::fs::write(&path, &bytes[..5]).unwrap();
    let msg = load_pi3(&tiny_config(), &path, &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("truncated.safetensors") && msg.contains("shorter than"),
        "{msg}"
    );

    // Garbage header.
    let mut garbage = 16u64.to_le_bytes().to_vec();
    garbage.extend_from_slice(b"{not json at all");
    std::fs::write(&path, &garbage).unwrap();
    let msg = load_pi3(&tiny_config(), &path, &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("truncated.safetensors") && msg.contains("not valid JSON"),
        "{msg}"
    );
}

#[test]
fn missing_file_names_the_path() {
    let msg = load_pi3(
        &tiny_config(),
        "/nonexistent/w.safetensors",
        &Device::flex(),
    )
    .unwrap_err()
    .to_string();
    assert!(msg.contains("/nonexistent/w.safetensors"), "{msg}");
}

#[test]
fn renamed_and_misshaped_tensors_are_all_reported() {
    let path = rewrite("bad.safetensors", |e| {
        for (name, shape, data) in e.iter_mut() {
            if name == "decoder.1.attn.q_norm.weight" {
                *name = "decoder.1.attn.q_norm.weight_renamed".into();
            }
            if name == "camera_head.fc_t.bias" {
                // Wrong shape: one extra element.
                *shape = vec![shape[0] + 1];
                if let WriteData::F32(v) = data {
                    v.push(0.0);
                }
            }
        }
    });
    let err = load_pi3(&tiny_config(), &path, &Device::flex()).unwrap_err();
    let msg = err.to_string();
    println!("{msg}");
    let LoadError::Mismatch { problems, .. } = &err else {
        panic!("expected a mismatch error, got {err}")
    };
    let hd = tiny_config().decoder.blocks.head_dim();
    assert!(problems.contains(&WeightProblem::Missing {
        name: "decoder.1.attn.q_norm.weight".into(),
        expected: vec![hd],
    }));
    assert!(problems.contains(&WeightProblem::Unexpected {
        name: "decoder.1.attn.q_norm.weight_renamed".into(),
        actual: vec![hd],
    }));
    assert!(problems.contains(&WeightProblem::WrongShape {
        name: "camera_head.fc_t.bias".into(),
        expected: vec![3],
        actual: vec![4],
    }));
    assert_eq!(problems.len(), 3, "{msg}");
    assert!(msg.contains("bad.safetensors"), "{msg}");
    assert!(
        msg.contains("1 missing, 1 unexpected, 1 wrong shape"),
        "{msg}"
    );
    assert!(
        msg.contains("missing: `decoder.1.attn.q_norm.weight`"),
        "{msg}"
    );
    assert!(
        msg.contains("unexpected: `decoder.1.attn.q_norm.weight_renamed`"),
        "{msg}"
    );
    assert!(
        msg.contains("wrong shape: `camera_head.fc_t.bias` expected [3], file has [4]"),
        "{msg}"
    );
}

#[test]
fn half_precision_files_load() {
    // bf16 and f16 copies of the weights must load (values rounded, then widened to f32).
    for (tag, dtype) in [("bf16", "BF16"), ("f16", "F16")] {
        let w = read("weights.safetensors");
        let mut raw = Vec::new();
        let mut header = serde_json::Map::new();
        for (k, t) in &w.tensors {
            let begin = raw.len();
            for v in t.to_f32() {
                let b = if tag == "bf16" {
                    half::bf16::from_f32(v).to_le_bytes()
                } else {
                    half::f16::from_f32(v).to_le_bytes()
                };
                raw.extend_from_slice(&b);
            }
            header.insert(
                k.clone(),
                serde_json::json!({"dtype": dtype, "shape": t.shape, "data_offsets": [begin, raw.len()]}),
            );
        }
        let head = serde_json::to_vec(&header).unwrap();
        let mut bytes = (head.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(&head);
        bytes.extend_from_slice(&raw);
        let path = tmp(&format!("w_{tag}.safetensors"));
        std::fs::write(&path, bytes).unwrap();
        let model = load_pi3(&tiny_config(), &path, &Device::flex()).expect(tag);
        let gamma = model
            .encoder
            .norm
            .gamma
            .val()
            .to_data()
            .try_to_vec_as::<f32>()
            .unwrap();
        let reference = w.get("encoder.norm.weight").unwrap().to_f32();
        for (a, b) in gamma.iter().zip(&reference) {
            assert!(
                (a - b).abs() <= 1e-2 * b.abs().max(1.0),
                "{tag}: {a} vs {b}"
            );
        }
    }
}

/// The mapped reader (`SafeTensors::read`) gives what the file holds, like reading it into
/// memory; a released tensor reads the same values again (its pages come back from the file).
#[test]
fn a_mapped_file_reads_as_the_file_read_into_memory_and_after_release() {
    use ott3r_nn::safetensors::SafeTensors;
    let p = tmp("mapped.safetensors");
    let tensors: Vec<_> = (0..3)
        .map(|k| {
            let v: Vec<f32> = (0..5000).map(|i| (i * (k + 1)) as f32 * 0.25).collect();
            (format!("t{k}"), vec![50, 100], WriteData::F32(v))
        })
        .collect();
    write_safetensors(&p, &tensors).unwrap();
    let mapped = SafeTensors::read(&p).unwrap();
    let owned = SafeTensors::read_owned(&p).unwrap();
    assert_eq!(mapped.tensors.len(), 3);
    for (name, t) in &mapped.tensors {
        let before = t.to_f32();
        assert_eq!(before, owned.tensors[name].to_f32(), "{name}");
        t.release();
        assert_eq!(t.to_f32(), before, "{name} after release");
        assert_eq!(t.shape, vec![50, 100]);
    }
    // An empty file is refused as such, mapped or not.
    std::fs::write(&p, b"").unwrap();
    let e = SafeTensors::read(&p).unwrap_err().to_string();
    assert!(e.contains("shorter than the 8-byte header length"), "{e}");
}
