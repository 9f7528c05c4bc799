//! End-to-end: ingest (with every kind of bad row), distill and sample through the CLI.

use crate::common;
use common::*;

use std::path::Path;

/// The first bytes of a PNG of `w` x `h`: enough for a header reader (the CRC is not checked).
fn png_header(w: u32, h: u32) -> Vec<u8> {
    let mut v = b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR".to_vec();
    v.extend_from_slice(&w.to_be_bytes());
    v.extend_from_slice(&h.to_be_bytes());
    v.extend_from_slice(&[8, 2, 0, 0, 0, 0, 0, 0, 0]);
    v
}

fn ingest_recipe(extra: &str) -> String {
    format!(
        "name: ing\nworkdir: work\nseed: 1\nstages:\n  ingest:\n    kind: ingest\n    inputs: {{manifest: ./m.csv}}\n    with: {{{extra}}}\n  samples:\n    kind: sample\n    inputs: {{manifest: ingest}}\n    with: {{views: 3, max_samples: 2}}\n"
    )
}

fn write_images(dir: &Path, names: &[&str]) {
    for n in names {
        let p = dir.join(n);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, png_header(64, 48)).unwrap();
    }
}

const BAD_CSV: &str = "image,scene,dataset\n\
imgs/a.png,s1,d\n\
imgs/missing.png,s1,d\n\
imgs/notimage.png,s1,d\n\
imgs/a.png,s1,d\n\
imgs/b.png,,d\n\
imgs/c.png,s2,d,extra\n\
imgs/c.png,s2,d\n";

#[test]
fn ingest_names_every_bad_row_with_its_line_and_skip_lists_them() {
    let (d, _) = recipe_dir(&ingest_recipe(""));
    write_images(d.path(), &["imgs/a.png", "imgs/b.png", "imgs/c.png"]);
    std::fs::write(d.path().join("imgs/notimage.png"), "this is not an image").unwrap();
    std::fs::write(d.path().join("m.csv"), BAD_CSV).unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o).replace(&format!("{}/", d.path().display()), "");
    assert!(
        err.contains(
            "stage `ingest`: part 0: 5 bad rows (set `on_error: skip` to ingest the rest):"
        ),
        "{err}"
    );
    for want in [
        "m.csv:3: image `imgs/missing.png` does not exist",
        "m.csv:4: `imgs/notimage.png` is not a readable image",
        "m.csv:5: duplicate image `imgs/a.png` (already at line 2)",
        "m.csv:6: empty `scene`",
        "m.csv:7: wrong number of fields (4 fields, the header has 3)",
    ] {
        assert!(err.contains(want), "missing `{want}` in:\n{err}");
    }
    ok(ott3r(
        d.path(),
        &["run", "r.yaml", "--set", "ingest.on_error=skip"],
    ));
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "--set",
            "ingest.on_error=skip",
            "SELECT line, reason FROM \"ingest.rejected\" ORDER BY line",
            "--format",
            "csv",
        ],
    ));
    let lines: Vec<&str> = q
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(lines, vec!["3", "4", "5", "6", "7"], "{q}");
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT scene, frame, width, height FROM ingest ORDER BY scene, frame",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q, "scene,frame,width,height\ns1,0,64,48\ns2,0,64,48\n");
}

#[test]
fn a_failed_reingest_keeps_the_committed_manifest() {
    let (d, _) = recipe_dir(&ingest_recipe(""));
    write_images(d.path(), &["imgs/a.png", "imgs/b.png", "imgs/c.png"]);
    std::fs::write(
        d.path().join("m.csv"),
        "image,scene,dataset\nimgs/a.png,s1,d\nimgs/b.png,s1,d\nimgs/c.png,s1,d\n",
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    std::fs::write(
        d.path().join("m.csv"),
        "image,scene,dataset\nimgs/a.png,s1,d\nimgs/b.png,s1,d\nimgs/c.png,s1,d\nimgs/gone.png,s1,d\n",
    )
    .unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("m.csv:5: image"), "{}", stderr(&o));
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.contains("input `manifest` changed"), "{st}");
    let q = query_csv(d.path(), "SELECT count(*) AS n FROM ingest");
    assert_eq!(q, "n\n3\n", "the committed manifest is still there");
}

#[test]
fn samples_do_not_depend_on_which_other_scenes_are_selected() {
    // 3 scenes of 30, 12 and 2 frames; sizes from columns, no image files.
    let mut csv = String::from("image,scene,dataset,width,height\n");
    for (s, t) in [("long", 30), ("mid", 12), ("tiny", 2)] {
        for f in 0..t {
            csv.push_str(&format!("{s}/{f:04}.png,{s},d,64,48\n"));
        }
    }
    let (d, r) = recipe_dir(&ingest_recipe("check_files: false"));
    std::fs::write(d.path().join("m.csv"), &csv).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let q = |extra: &[&str]| {
        let mut a = vec!["query", "r.yaml"];
        a.extend_from_slice(extra);
        a.extend(["SELECT sample_id, strategy, positions FROM samples WHERE scene = 'mid' ORDER BY sample_id", "--format", "json"]);
        ok(ott3r(d.path(), &a))
    };
    let all = q(&[]);
    let st: serde_json::Value =
        serde_json::from_str(&ok(ott3r(d.path(), &["status", "r.yaml", "--json"]))).unwrap();
    assert_eq!(
        st[1]["rows"]["samples"], 4,
        "long: min(2, 10) + mid: min(2, 4); tiny skipped"
    );
    let summary = std::fs::read_to_string(d.path().join("work/samples/_stage.json")).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&summary).unwrap();
    assert_eq!(summary["summary"]["skipped_short_scenes"], 1);
    assert_eq!(
        summary["summary"]["strided"], 2,
        "mixed r = 0.5: samples 1 of each scene are strided"
    );
    std::fs::write(
        &r,
        ingest_recipe("check_files: false").replace(
            "{views: 3, max_samples: 2}",
            "{views: 3, max_samples: 2, where: \"scene = 'mid'\"}",
        ),
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    assert_eq!(
        q(&[]),
        all,
        "the same samples for `mid` with other scenes filtered out"
    );
    let v: serde_json::Value = serde_json::from_str(&all).unwrap();
    assert_eq!(v[0]["strategy"], "temporal");
    assert_eq!(v[1]["strategy"], "strided");
    let pos: Vec<u64> = v[0]["positions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect();
    assert_eq!(pos.len(), 3);
    assert!(
        pos[1] == pos[0] + 1 && pos[2] == pos[1] + 1,
        "temporal views are consecutive: {pos:?}"
    );

    // Three passes over `mid` (12 frames, N = 3): 3 x 4 samples, the first 4 as with one pass.
    let with =
        |w: &str| ingest_recipe("check_files: false").replace("{views: 3, max_samples: 2}", w);
    std::fs::write(
        &r,
        with("{views: 3, max_samples: 100, where: \"scene = 'mid'\"}"),
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let one: serde_json::Value = serde_json::from_str(&q(&[])).unwrap();
    assert_eq!(
        one.as_array().unwrap().len(),
        4,
        "floor(12 / 3) with one pass"
    );
    std::fs::write(
        &r,
        with("{views: 3, max_samples: 100, passes: 3, where: \"scene = 'mid'\"}"),
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let three: serde_json::Value = serde_json::from_str(&q(&[])).unwrap();
    let three = three.as_array().unwrap();
    assert_eq!(three.len(), 12, "3 passes of floor(12 / 3)");
    assert_eq!(
        &three[..4],
        one.as_array().unwrap().as_slice(),
        "further passes append, the first samples unchanged"
    );
    let distinct: std::collections::BTreeSet<String> =
        three.iter().map(|v| v["positions"].to_string()).collect();
    assert!(
        distinct.len() >= 8,
        "the extra passes are new draws, not copies: {distinct:?}"
    );
    // `passes_split` names another split (the CSV's rows are `train`): one pass.
    std::fs::write(
        &r,
        with(
            "{views: 3, max_samples: 100, passes: 3, passes_split: test, where: \"scene = 'mid'\"}",
        ),
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(&q(&[])).unwrap(),
        one
    );
}

/// `holdout_tail`: the last frames of each training scene become samples of their own split,
/// `views` frames after the last training frame; other splits keep their frames.
#[test]
fn a_holdout_tail_is_its_own_split_a_gap_after_the_training_frames() {
    // `mid`: 12 training frames; `other`: 12 test frames.
    let mut csv = String::from("image,scene,dataset,split,width,height\n");
    for (s, split) in [("mid", "train"), ("other", "test")] {
        for f in 0..12 {
            csv.push_str(&format!("{s}/{f:04}.png,{s},d,{split},64,48\n"));
        }
    }
    let with =
        |w: &str| ingest_recipe("check_files: false").replace("{views: 3, max_samples: 2}", w);
    let (d, r) = recipe_dir(&with("{views: 3, max_samples: 100, holdout_tail: 0.25}"));
    std::fs::write(d.path().join("m.csv"), &csv).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let out = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT sample_id, split, positions FROM samples ORDER BY sample_id",
            "--format",
            "json",
        ],
    ));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let rows: Vec<(String, String, Vec<u64>)> = v
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["sample_id"].as_str().unwrap().to_string(),
                r["split"].as_str().unwrap().to_string(),
                r["positions"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_u64().unwrap())
                    .collect(),
            )
        })
        .collect();
    let of = |split: &str| rows.iter().filter(|r| r.1 == split).collect::<Vec<_>>();
    // 12 frames: a tail of 3 (positions 9-11), a gap of 3 (6-8), 6 to train on (0-5).
    let (train, val, test) = (of("train"), of("val"), of("test"));
    assert_eq!(train.len(), 2, "floor(6 / 3) training samples: {rows:?}");
    assert!(
        train.iter().all(|r| r.2.iter().all(|&p| p < 6)),
        "{train:?}"
    );
    assert_eq!(val.len(), 1, "floor(3 / 3) held-out samples: {rows:?}");
    assert_eq!(val[0].0, "d/mid/val/0000");
    assert_eq!(val[0].2, vec![9, 10, 11]);
    assert_eq!(
        test.len(),
        4,
        "the test scene keeps its 12 frames: {rows:?}"
    );
    // A tail and a gap that leave nothing to train on are refused, naming the scene.
    std::fs::write(&r, with("{views: 7, holdout_tail: 0.45}")).unwrap();
    let e = fails(ott3r(d.path(), &["run", "r.yaml"]));
    assert!(
        e.contains("scene `d/mid` has 12 frames") && e.contains("leave none to train on"),
        "{e}"
    );
    std::fs::write(
        &r,
        with("{views: 3, holdout_tail: 0.2, holdout_split: train}"),
    )
    .unwrap();
    let e = fails(ott3r(d.path(), &["run", "r.yaml"]));
    assert!(
        e.contains("holdout_split") && e.contains("must differ"),
        "{e}"
    );
}

/// The demo recipe's data stages at a small size (debug builds render slowly).
/// The cache stages are checked in `cache.rs`.
#[test]
fn demo_recipe_synthetic_to_samples() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let wd = format!("workdir={}", work.display());
    let demo = repo_root().join("recipes/demo.yaml");
    let demo = demo.to_str().unwrap();
    let small = [
        "--set",
        &wd,
        "--set",
        "synthetic.frames=16",
        "--set",
        "synthetic.width=70",
        "--set",
        "synthetic.height=42",
        "--set",
        "train.steps=2",
        "--set",
        "train.warmup_steps=1",
        "--set",
        "student.resolution=70x42",
        "--set",
        "untrained.resolution=70x42",
        "--set",
        "export_student.resolution=70x42",
        "--set",
        "bench.resolution=70x42",
        "--set",
        "bench.views=[2, 4]",
        "--set",
        "bench.repeats=1",
    ];
    let mut args = vec!["run", demo, "--json"];
    args.extend_from_slice(&small);
    let rep = ok(ott3r(d.path(), &args));
    assert_eq!(
        ran(&rep),
        vec![
            "synthetic",
            "ingest",
            "distill",
            "sample",
            "teacher",
            "filter",
            "cache",
            "eval",
            "train",
            "student",
            "student_filter",
            "student_cache",
            "student_eval",
            "untrained",
            "untrained_filter",
            "untrained_cache",
            "untrained_eval",
            "export_sample",
            "export_student",
            "export_filter",
            "export",
            "colmap",
            "bench",
            "report"
        ]
    );
    assert_eq!(parts_run(&rep, "synthetic"), Some(4));
    let again = ok(ott3r(d.path(), &args));
    assert!(ran(&again).is_empty(), "second run does nothing");

    let q = |sql: &str| {
        let mut a = vec!["query", demo, sql, "--format", "csv"];
        a.extend_from_slice(&small);
        ok(ott3r(d.path(), &a))
    };
    assert_eq!(
        q("SELECT scene, split, count(*) AS n, min(width) AS w, min(height) AS h FROM ingest GROUP BY scene, split ORDER BY scene"),
        "scene,split,n,w,h\nobject001,train,16,70,42\nobject003,test,16,70,42\nroom000,train,16,70,42\nroom002,train,16,70,42\n"
    );
    // 16 frames, views 8, max_samples 4: floor(16/8) = 2 samples per scene, alternating.
    assert_eq!(
        q("SELECT strategy, count(*) AS n FROM sample GROUP BY strategy ORDER BY strategy"),
        "strategy,n\nstrided,4\ntemporal,4\n"
    );
    // Every image and depth file the manifest names exists and has the right size.
    let paths = q("SELECT image, depth FROM ingest");
    for line in paths.lines().skip(1) {
        let (img, depth) = line.split_once(',').unwrap();
        // Files of the workdir are named relative to it.
        assert!(!img.starts_with('/') && !depth.starts_with('/'), "{line}");
        let (img, depth) = (work.join(img), work.join(depth));
        let png = std::fs::read(img).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let npy = std::fs::read(depth).unwrap();
        assert_eq!(&npy[..6], b"\x93NUMPY");
        assert_eq!(
            npy.len(),
            128 + 70 * 42 * 4,
            "128-byte npy header + float32 H x W"
        );
    }
    // The per-scene CSVs synthetic writes ingest like any user's CSVs.
    let (d2, _) = recipe_dir(&format!(
        "name: csvs\nworkdir: work\nstages:\n  ingest:\n    kind: ingest\n    inputs: {{manifest: {}}}\n",
        work.join("synthetic/manifests").display()
    ));
    ok(ott3r(d2.path(), &["run", "r.yaml"]));
    let n = ok(ott3r(
        d2.path(),
        &[
            "query",
            "r.yaml",
            "SELECT count(*) AS n, count(pose) AS posed FROM ingest",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(n, "n,posed\n64,64\n");
}

#[test]
fn a_command_stage_reads_samples_as_csv_with_lists_as_text() {
    let mut csv = String::from("image,scene,dataset,width,height\n");
    for f in 0..9 {
        csv.push_str(&format!("s/{f}.png,s,d,64,48\n"));
    }
    let recipe = ingest_recipe("check_files: false")
        + "  count:\n    kind: command\n    inputs: {s: samples}\n    with:\n      output: csv\n      argv: [sh, -c, \"cut -d, -f1 {input.s:csv} > {output}\"]\n  lists:\n    kind: command\n    inputs: {s: samples}\n    with:\n      output: csv\n      argv: [sh, -c, \"cp {input.s:csv} {output}\"]\n";
    let (d, _) = recipe_dir(&recipe);
    std::fs::write(d.path().join("m.csv"), &csv).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT sample_id FROM count ORDER BY sample_id",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q, "sample_id\nd/s/0000\nd/s/0001\n");
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT positions FROM lists WHERE strategy = 'temporal'",
            "--format",
            "csv",
        ],
    ));
    let cell = q.lines().nth(1).unwrap().trim_matches('"').to_string();
    assert!(cell.starts_with('[') && cell.split(',').count() == 3, "{q}");
}

/// The `dataset` stage on a fabricated 7-Scenes tree under a relative `root`: adding a frame
/// changes the fingerprint (the folder listing is part of it) and the rerun picks it up.
#[test]
fn dataset_stage_reruns_when_a_frame_is_added_under_a_relative_root() {
    let d = tempfile::tempdir().unwrap();
    let seq = d.path().join("7s/chess/seq-01");
    std::fs::create_dir_all(&seq).unwrap();
    let frame = |i: u32| {
        for ext in ["color.png", "depth.png"] {
            std::fs::write(seq.join(format!("frame-{i:06}.{ext}")), b"").unwrap();
        }
        std::fs::write(
            seq.join(format!("frame-{i:06}.pose.txt")),
            "1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        )
        .unwrap();
    };
    frame(0);
    frame(1);
    std::fs::write(
        d.path().join("r.yaml"),
        "name: ds\nworkdir: work\nstages:\n  scenes:\n    kind: dataset\n    with: {format: 7scenes, root: ./7s, check_files: false}\n",
    )
    .unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    let q = |sql: &str| {
        ok(ott3r(
            d.path(),
            &["query", "r.yaml", sql, "--format", "csv"],
        ))
    };
    assert_eq!(
        q("SELECT count(*) AS n, min(scene) AS s, min(fx) AS fx FROM scenes"),
        "n,s,fx\n2,chess/seq-01,585.0\n"
    );
    frame(2);
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.contains("stale"), "{st}");
    ok(ott3r(d.path(), &["run", "r.yaml"]));
    assert_eq!(q("SELECT count(*) AS n FROM scenes"), "n\n3\n");
    // The manifest, clouds and masks tables have the columns the reference declares.
    assert_eq!(assert_outputs_as_declared(&d.path().join("r.yaml"), &[]), 3);
}

/// A 16-bit millimetre depth PNG.
fn depth_png_mm(path: &Path, w: u32, h: u32, mm: impl Fn(u32, u32) -> u16) {
    let mut bytes = Vec::new();
    {
        let mut e = png::Encoder::new(&mut bytes, w, h);
        e.set_color(png::ColorType::Grayscale);
        e.set_depth(png::BitDepth::Sixteen);
        let mut wr = e.write_header().unwrap();
        let data: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .flat_map(|(x, y)| mm(x, y).to_be_bytes())
            .collect();
        wr.write_image_data(&data).unwrap();
    }
    std::fs::write(path, bytes).unwrap();
}

/// A 7-Scenes tree as the JPEG redistribution ships it (`.color.jpg`, the test sequence
/// numbered from 500), at 32x24 with intrinsics to match: dataset -> sample -> ground truth at
/// a training resolution (`28x14`, not the depth maps' size) -> filter -> cache -> train runs
/// end to end, and the cache holds the resized maps. Then the bad inputs the issue names: a
/// missing root, a frame with a pose but no depth and a non-rigid pose are errors naming the
/// file (and line), and the committed manifest survives each.
#[test]
fn seven_scenes_jpeg_layout_trains_at_a_resolution_and_bad_frames_are_named() {
    let d = tempfile::tempdir().unwrap();
    let jpg = std::fs::read(repo_root().join("data/fixtures/gradient.jpg")).unwrap();
    let root = d.path().join("7s/kitchen");
    for (seq, frames) in [("seq-01", 0..8u32), ("seq-02", 500..508u32)] {
        let dir = root.join(seq);
        std::fs::create_dir_all(&dir).unwrap();
        for i in frames {
            std::fs::write(dir.join(format!("frame-{i:06}.color.jpg")), &jpg).unwrap();
            depth_png_mm(
                &dir.join(format!("frame-{i:06}.depth.png")),
                32,
                24,
                |x, _| if x < 20 { 1500 } else { 2500 },
            );
            let (s, c) = (0.02 * i as f64).sin_cos();
            std::fs::write(
                dir.join(format!("frame-{i:06}.pose.txt")),
                format!(
                    "{c} 0 {s} {}\n0 1 0 0\n{} 0 {c} 0\n0 0 0 1\n",
                    0.01 * i as f64,
                    -s
                ),
            )
            .unwrap();
        }
    }
    std::fs::write(root.join("TrainSplit.txt"), "sequence1\n").unwrap();
    std::fs::write(root.join("TestSplit.txt"), "sequence2\n").unwrap();
    let recipe = "name: s7\nworkdir: work\nseed: 3\nstages:\n  dataset:\n    kind: dataset\n    with: {format: 7scenes, root: ./7s, intrinsics: [29.25, 29.25, 16.0, 12.0]}\n  sample:\n    kind: sample\n    inputs: {manifest: dataset.manifest}\n    with: {views: 4, strategy: mixed, max_samples: 100}\n  teacher:\n    kind: teacher\n    inputs: {samples: sample, manifest: dataset.manifest}\n    with: {model: ground_truth, resolution: 28x14}\n  filter:\n    kind: filter\n    inputs: {teacher: teacher}\n  cache:\n    kind: quantize\n    inputs: {teacher: teacher, filter: filter}\n  train:\n    kind: train\n    inputs: {cache: cache}\n    with: {model: tiny, steps: 2, warmup_steps: 1, views: 2, val_samples: 1, val_views: 4, val_every: 1, checkpoint_every: 1}\n";
    std::fs::write(d.path().join("r.yaml"), recipe).unwrap();
    ok(ott3r(d.path(), &["run", "r.yaml", "--no-progress"]));
    let q = |sql: &str| {
        ok(ott3r(
            d.path(),
            &["query", "r.yaml", sql, "--format", "csv"],
        ))
    };
    assert_eq!(q("SELECT split, min(frame) AS f0, count(*) AS n FROM \"dataset.manifest\" GROUP BY split ORDER BY split"), "split,f0,n\ntest,500,8\ntrain,0,8\n");
    assert!(
        q("SELECT min(image) AS i FROM \"dataset.manifest\"").contains("frame-000000.color.jpg")
    );
    assert_eq!(
        q("SELECT DISTINCT width, height, image_width, image_height FROM cache"),
        "width,height,image_width,image_height\n28,14,32,24\n"
    );
    // The held-out scores are logged beside the validation loss (the test sequence).
    let log = q(
        "SELECT step, val_rra15, val_abs_rel, val_rot_err_median_identity FROM train ORDER BY step",
    );
    assert_eq!(log.lines().count(), 3, "{log}");
    assert!(!log.lines().nth(1).unwrap().contains(",,"), "{log}");

    // Bad inputs: each named, and the committed manifest survives.
    let manifest = || tree(&d.path().join("work/dataset"));
    let before = manifest();
    let fail = |args: &[&str]| {
        let o = ott3r(d.path(), args);
        assert!(!o.status.success(), "expected a failure: {}", stderr(&o));
        stderr(&o)
    };
    let e = fail(&[
        "run",
        "r.yaml",
        "--only",
        "dataset",
        "--set",
        "dataset.root=./nowhere",
    ]);
    assert!(
        e.contains("`root`") && e.contains("nowhere") && e.contains("is not a folder"),
        "{e}"
    );
    assert_eq!(manifest(), before);
    let seq = root.join("seq-01");
    std::fs::remove_file(seq.join("frame-000003.depth.png")).unwrap();
    let e = fail(&["run", "r.yaml", "--only", "dataset"]);
    assert!(
        e.contains("7s/kitchen/seq-01/frame-000003.depth.png: missing depth map"),
        "{e}"
    );
    assert_eq!(manifest(), before);
    depth_png_mm(&seq.join("frame-000003.depth.png"), 32, 24, |_, _| 1500);
    std::fs::write(
        seq.join("frame-000004.pose.txt"),
        "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    let e = fail(&["run", "r.yaml", "--only", "dataset"]);
    assert!(
        e.contains("7s/kitchen/seq-01/frame-000004.pose.txt:1: the rotation is not orthonormal"),
        "{e}"
    );
    assert_eq!(manifest(), before);
    // Ground truth at the depth maps' own 32x24 cannot be trained on: `train` says why and
    // what to set, before its first step.
    let (s, c) = (0.08f64).sin_cos();
    std::fs::write(
        seq.join("frame-000004.pose.txt"),
        format!("{c} 0 {s} 0.04\n0 1 0 0\n{} 0 {c} 0\n0 0 0 1\n", -s),
    )
    .unwrap();
    let e = fail(&["run", "r.yaml", "--set", "teacher.resolution=null"]);
    assert!(
        e.contains("32x24")
            && e.contains("not a multiple of the student's 14-pixel patch")
            && e.contains("give the teacher a `resolution`"),
        "{e}"
    );
}

#[test]
fn ingest_rejects_non_finite_and_non_rigid_rows_and_names_a_missing_column_once() {
    let (d, r) = recipe_dir(&ingest_recipe(""));
    write_images(
        d.path(),
        &["imgs/a.png", "imgs/b.png", "imgs/c.png", "imgs/e.png"],
    );
    let id = "1 0 0 0 0 1 0 0 0 0 1 0";
    let csv = format!(
        "image,scene,dataset,fx,fy,cx,cy,pose\nimgs/a.png,s1,d,inf,30,32,24,{id}\nimgs/b.png,s1,d,30,30,32,24,2 0 0 0 0 2 0 0 0 0 2 0\nimgs/c.png,s1,d,30,30,32,24,{id}\nimgs/e.png,s1,d,30,30,32,24,1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1\n"
    );
    std::fs::write(d.path().join("m.csv"), &csv).unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o).replace(&format!("{}/", d.path().display()), "");
    for want in [
        "m.csv:2: intrinsics: `fx` and `fy` must be finite and positive",
        "m.csv:3: column `pose`: the rotation is not orthonormal",
        "m.csv:5: column `pose`: the last row must be `0 0 0 1`",
    ] {
        assert!(err.contains(want), "missing `{want}` in:\n{err}");
    }
    // Under `skip` the rest goes in, with a warning that says how many rows were rejected.
    let o = ott3r(
        d.path(),
        &["run", "r.yaml", "--set", "ingest.on_error=skip"],
    );
    let err = stderr(&o).replace(&format!("{}/", d.path().display()), "");
    assert!(
        o.status.success()
            && err.contains("rejected 3 of 4 rows")
            && err.contains("m.csv:2: intrinsics"),
        "{err}"
    );
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "--set",
            "ingest.on_error=skip",
            "SELECT image, fx FROM ingest",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q.lines().count(), 2, "only c.png: {q}");
    // A missing required column is one error for the file, in both modes, and nothing
    // committed is lost.
    std::fs::write(
        d.path().join("m.csv"),
        "image,dataset\nimgs/a.png,d\nimgs/b.png,d\n",
    )
    .unwrap();
    for mode in ["fail", "skip"] {
        let o = ott3r(
            d.path(),
            &["run", "r.yaml", "--set", &format!("ingest.on_error={mode}")],
        );
        assert_eq!(o.status.code(), Some(2), "{mode}");
        let err = stderr(&o);
        assert!(
            err.contains("m.csv`: no `scene` column (header: image,dataset)")
                && err.matches("scene").count() == 1,
            "{mode}: {err}"
        );
    }
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "--set",
            "ingest.on_error=skip",
            "SELECT count(*) AS n FROM ingest",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(q, "n\n1\n", "the committed manifest is still there");
    drop(r);
}

#[test]
fn a_truncated_image_is_rejected_by_the_teacher_under_skip_and_by_a_decoding_ingest() {
    use ott3r_stages::io::image::{encode_png, PngPixels};
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("imgs")).unwrap();
    for k in 0..6u8 {
        let px: Vec<u8> = (0..56 * 42 * 3)
            .map(|i| (i as u8).wrapping_mul(k + 1))
            .collect();
        std::fs::write(
            d.path().join(format!("imgs/{k}.png")),
            encode_png(56, 42, PngPixels::Rgb8(&px)).unwrap(),
        )
        .unwrap();
    }
    // A valid header, then nothing: ingest's header check passes it.
    let cut = std::fs::read(d.path().join("imgs/4.png")).unwrap();
    std::fs::write(d.path().join("imgs/4.png"), &cut[..cut.len() / 3]).unwrap();
    let csv: String = std::iter::once("image,scene,dataset\n".to_string())
        .chain((0..6).map(|k| format!("imgs/{k}.png,s,d\n")))
        .collect();
    std::fs::write(d.path().join("m.csv"), csv).unwrap();
    let recipe = |ingest: &str, teacher: &str| {
        format!("name: t\nworkdir: work\nseed: 1\nstages:\n  ingest:\n    kind: ingest\n    inputs: {{manifest: ./m.csv}}\n    with: {{{ingest}}}\n  sample:\n    kind: sample\n    inputs: {{manifest: ingest}}\n    with: {{views: 2, strategy: temporal, max_samples: 3}}\n  teacher:\n    kind: teacher\n    inputs: {{samples: sample}}\n    with: {{model: student, preset: tiny, resolution: 56x42, {teacher}}}\n")
    };
    let r = d.path().join("r.yaml");
    std::fs::write(&r, recipe("", "on_error: fail")).unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("stage `teacher`") && stderr(&o).contains("imgs/4.png"),
        "the teacher fails naming the file: {}",
        stderr(&o)
    );
    std::fs::write(&r, recipe("", "on_error: skip")).unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("left out 1 of"), "{}", stderr(&o));
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT sample_id, reason FROM \"teacher.rejected\"",
            "--format",
            "csv",
        ],
    ));
    assert!(
        q.lines().count() == 2 && q.contains("imgs/4.png"),
        "one sample left out, the file named: {q}"
    );
    let views = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "SELECT count(*) AS n FROM teacher",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(views, "n\n4\n", "the other two samples are labelled");
    // `check_files: decode`: ingest itself names the row.
    std::fs::write(&r, recipe("check_files: decode", "on_error: fail")).unwrap();
    let o = ott3r(d.path(), &["run", "r.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o).replace(&format!("{}/", d.path().display()), "");
    assert!(
        err.contains("stage `ingest`") && err.contains("m.csv:6:") && err.contains("imgs/4.png"),
        "{err}"
    );
}
