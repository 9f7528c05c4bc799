//! Incremental and correct runs (part-level keys): a grown corpus computes only its new
//! parts and equals a from-scratch run; a stage that reruns with the same output leaves its
//! consumers fresh; a changed file under the same name reruns what reads it; a copied
//! workdir reads its own files; a param's fingerprint does not depend on how it was written.

use crate::common;

use common::*;

/// The demo's data chain at a debug-build size, scenes split with `test_every` (a growing
/// corpus keeps its test scenes).
fn corpus(workdir: &str, scenes: usize) -> String {
    format!(
        "name: grow\nworkdir: {workdir}\nseed: 7\nstages:\n  synthetic:\n    kind: synthetic\n    with: {{scenes: {scenes}, frames: 8, width: 42, height: 28, test_every: 3}}\n  ingest:\n    kind: ingest\n    inputs: {{manifest: synthetic.frames}}\n  sample:\n    kind: sample\n    inputs: {{manifest: ingest}}\n    with: {{views: 4, max_samples: 2}}\n  teacher:\n    kind: teacher\n    inputs: {{samples: sample, manifest: ingest}}\n    with: {{model: ground_truth, samples_per_part: 1}}\n  filter:\n    kind: filter\n    inputs: {{teacher: teacher}}\n  cache:\n    kind: quantize\n    inputs: {{teacher: teacher, filter: filter}}\n  eval:\n    kind: eval\n    inputs: {{predictions: cache, ground_truth: ingest}}\n    with: {{split: test}}\n"
    )
}

fn report(dir: &std::path::Path, args: &[&str]) -> serde_json::Value {
    let mut a = vec!["run", "r.yaml", "--json"];
    a.extend_from_slice(args);
    serde_json::from_str(&ok(ott3r(dir, &a))).unwrap()
}

/// (parts computed, parts reused) of `stage` in a `run --json` report; None if it did not run.
fn counts(rep: &serde_json::Value, stage: &str) -> Option<(u64, u64)> {
    let s = rep["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == stage)?;
    if s["action"] != "ran" {
        return None;
    }
    Some((
        s["parts_run"].as_u64().unwrap(),
        s["parts_reused"].as_u64().unwrap(),
    ))
}

fn content(dir: &std::path::Path, stage: &str) -> Vec<String> {
    let c: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join("work").join(stage).join("_stage.json")).unwrap(),
    )
    .unwrap();
    c["outputs"]
        .as_object()
        .unwrap()
        .values()
        .map(|o| o["content"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn an_added_scene_computes_only_its_parts_and_equals_a_fresh_run() {
    let (d, r) = recipe_dir(&corpus("work", 3));
    report(d.path(), &[]);
    std::fs::write(&r, corpus("work", 4)).unwrap();
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(
        st.contains("3 parts reused, 1 new: scene object003"),
        "{st}"
    );
    let rep = report(d.path(), &[]);
    assert_eq!(counts(&rep, "synthetic"), Some((1, 3)), "{rep}");
    // 2 samples per scene, one per part: the new scene's two parts, downstream alike.
    for stage in ["teacher", "filter"] {
        assert_eq!(counts(&rep, stage), Some((2, 6)), "{stage}: {rep}");
    }
    // The new scene sorts between the others: parts moved, and were reused where they landed.
    assert_eq!(counts(&rep, "cache"), Some((2, 6)), "{rep}");
    // eval scores per cache part: the new scene's parts (training samples, none to score).
    assert_eq!(counts(&rep, "eval"), Some((2, 6)), "{rep}");
    let (f, _) = recipe_dir(&corpus("work", 4));
    report(f.path(), &[]);
    for stage in [
        "synthetic",
        "ingest",
        "sample",
        "teacher",
        "eval",
        "filter",
        "cache",
    ] {
        assert_eq!(
            content(d.path(), stage),
            content(f.path(), stage),
            "{stage} equals a from-scratch run"
        );
    }
    // A threshold change: the teacher is untouched, the filter reruns every part.
    let rep = report(d.path(), &["--set", "filter.conf_threshold=0.2"]);
    assert_eq!(counts(&rep, "teacher"), None);
    assert_eq!(counts(&rep, "filter"), Some((8, 0)));
}

#[test]
fn a_rerun_with_identical_output_reruns_nothing_downstream() {
    let (d, _r) = recipe_dir(&corpus("work", 2));
    report(d.path(), &[]);
    let rep = report(d.path(), &["--only", "synthetic", "--force"]);
    assert_eq!(counts(&rep, "synthetic"), Some((2, 0)));
    let rep = report(d.path(), &[]);
    assert!(
        ran(&rep.to_string()).is_empty(),
        "re-rendered scenes are byte-identical: {rep}"
    );
}

#[test]
fn a_sharded_teacher_over_an_appended_corpus_computes_only_the_new_parts() {
    let (d, r) = recipe_dir(&corpus("work", 3));
    report(d.path(), &[]);
    std::fs::write(&r, corpus("work", 4)).unwrap();
    report(
        d.path(),
        &[
            "--only",
            "synthetic",
            "--only",
            "ingest",
            "--only",
            "sample",
        ],
    );
    let mut computed = 0;
    for s in ["0/2", "1/2"] {
        let rep = report(d.path(), &["--only", "teacher", "--shard", s]);
        let t = stage_report(&rep, "teacher");
        computed += t["parts_run"].as_u64().unwrap();
    }
    assert_eq!(computed, 2, "the new scene's two samples only");
    let rep = report(d.path(), &[]);
    assert_eq!(
        counts(&rep, "teacher"),
        Some((0, 0)),
        "every part was recorded by the shards: {rep}"
    );
}

#[test]
fn an_overwritten_depth_map_reruns_the_parts_that_read_it() {
    let (d, r) = recipe_dir(&corpus("work", 2));
    report(d.path(), &[]);
    // An external corpus: the rendered files copied out of the workdir, named by a CSV.
    let ext = d.path().join("ext");
    copy_dir(&d.path().join("work/synthetic/scenes"), &ext);
    let mut csv =
        String::from("image,scene,dataset,split,frame,width,height,fx,fy,cx,cy,depth,pose\n");
    let q = ok(ott3r(d.path(), &["query", "r.yaml", "SELECT image, scene, frame, width, height, fx, fy, cx, cy, depth, pose FROM ingest ORDER BY scene, frame", "--format", "json"]));
    for row in serde_json::from_str::<serde_json::Value>(&q)
        .unwrap()
        .as_array()
        .unwrap()
    {
        let rel = |k: &str| {
            row[k]
                .as_str()
                .unwrap()
                .trim_start_matches("synthetic/scenes/")
                .to_string()
        };
        let pose: Vec<String> = row["pose"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.to_string())
            .collect();
        csv.push_str(&format!(
            "ext/{},{},syn,train,{},{},{},{},{},{},{},ext/{},{}\n",
            rel("image"),
            row["scene"].as_str().unwrap(),
            row["frame"],
            row["width"],
            row["height"],
            row["fx"],
            row["fy"],
            row["cx"],
            row["cy"],
            rel("depth"),
            pose.join(" ")
        ));
    }
    std::fs::write(d.path().join("m.csv"), csv).unwrap();
    std::fs::write(
        &r,
        corpus("work", 2).replace(
            "inputs: {manifest: synthetic.frames}",
            "inputs: {manifest: ./m.csv}",
        ),
    )
    .unwrap();
    report(d.path(), &[]);
    assert!(ran(&report(d.path(), &[]).to_string()).is_empty());
    // Same name, other content (the depth of another frame of the same size).
    let scene = std::fs::read_dir(&ext)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .min()
        .unwrap();
    let depth = ext.join(&scene).join("depth");
    let frames: Vec<_> = {
        let mut v: Vec<_> = std::fs::read_dir(&depth)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    // Every frame of that scene gets another frame's depth, so whichever the samples picked changed.
    let first = std::fs::read(&frames[0]).unwrap();
    for w in frames.windows(2) {
        std::fs::copy(&w[1], &w[0]).unwrap();
    }
    std::fs::write(frames.last().unwrap(), first).unwrap();
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(
        st.contains("what its parts read changed (input rows or file contents)"),
        "{st}"
    );
    let rep = report(d.path(), &[]);
    assert_eq!(counts(&rep, "ingest"), None, "the CSV did not change");
    assert_eq!(
        counts(&rep, "teacher"),
        Some((2, 2)),
        "the changed scene's two parts only: {rep}"
    );
}

#[test]
fn a_copied_workdir_is_fresh_and_reads_its_own_files() {
    let (d, _r) = recipe_dir(&corpus("work", 2));
    report(d.path(), &[]);
    let moved = d.path().join("elsewhere");
    copy_dir(&d.path().join("work"), &moved);
    std::fs::remove_dir_all(d.path().join("work")).unwrap();
    let set = format!("workdir={}", moved.display());
    let st = ok(ott3r(
        d.path(),
        &["status", "r.yaml", "--set", &set, "--json"],
    ));
    let st: serde_json::Value = serde_json::from_str(&st).unwrap();
    for s in st.as_array().unwrap() {
        assert_eq!(s["state"], "fresh", "{s}");
    }
    let rep = report(d.path(), &["--set", &set, "--only", "teacher", "--force"]);
    assert_eq!(counts(&rep, "teacher"), Some((4, 0)));
    let q = ok(ott3r(
        d.path(),
        &[
            "query",
            "r.yaml",
            "--set",
            &set,
            "SELECT image FROM ingest LIMIT 1",
            "--format",
            "csv",
        ],
    ));
    assert!(
        q.contains("synthetic/scenes/") && !q.contains(&d.path().display().to_string()),
        "workdir-relative: {q}"
    );
}

#[test]
fn a_param_set_to_its_recipe_value_leaves_the_stage_fresh() {
    let (d, _r) = recipe_dir(&corpus("work", 2));
    report(d.path(), &[]);
    let st = ok(ott3r(
        d.path(),
        &[
            "status",
            "r.yaml",
            "--set",
            "filter.rtol=0.03",
            "--set",
            "filter.conf_threshold=0.1",
        ],
    ));
    assert!(!st.contains("stale"), "{st}");
    let st = ok(ott3r(
        d.path(),
        &["status", "r.yaml", "--set", "filter.conf_threshold=0.2"],
    ));
    let line = st.lines().find(|l| l.starts_with("filter")).unwrap();
    assert!(
        line.contains("param `conf_threshold` changed") && !line.contains("rtol"),
        "{line}"
    );
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), t).unwrap();
        }
    }
}

#[test]
fn export_writes_only_an_added_scene() {
    let recipe = |scenes: usize| {
        format!("name: grow-export\nworkdir: work\nseed: 9\nstages:\n  synthetic:\n    kind: synthetic\n    with: {{scenes: {scenes}, frames: 10, width: 42, height: 28, test_every: 3}}\n  ingest: {{kind: ingest, inputs: {{manifest: synthetic.frames}}}}\n  sample: {{kind: sample, inputs: {{manifest: ingest}}, with: {{strategy: chunks, views: 6, overlap: 2}}}}\n  teacher: {{kind: teacher, inputs: {{samples: sample, manifest: ingest}}, with: {{samples_per_part: 2}}}}\n  filter: {{kind: filter, inputs: {{teacher: teacher}}}}\n  export: {{kind: export, inputs: {{teacher: teacher, masks: filter}}, with: {{align: chunks, preview_tiles: 1}}}}\n")
    };
    let (d, r) = recipe_dir(&recipe(2));
    report(d.path(), &[]);
    let ply = d.path().join("work/export/synthetic/room000/points.ply");
    let before = std::fs::read(&ply).unwrap();
    std::fs::write(&r, recipe(3)).unwrap();
    let rep = report(d.path(), &[]);
    assert_eq!(
        counts(&rep, "export"),
        Some((1, 2)),
        "only room002 is exported: {rep}"
    );
    assert_eq!(
        std::fs::read(&ply).unwrap(),
        before,
        "the reused scene's files are as they were"
    );
    assert!(d
        .path()
        .join("work/export/synthetic/room002/points.ply")
        .is_file());
}

/// A manifest folder: one CSV per dataset, `check_files: false` (the CSVs give the sizes).
fn csv_folder_recipe(on_error: &str) -> String {
    format!("name: csvs\nworkdir: work\nseed: 3\nstages:\n  ingest:\n    kind: ingest\n    inputs: {{manifest: ./manifests}}\n    with: {{check_files: false, on_error: {on_error}}}\n  sample:\n    kind: sample\n    inputs: {{manifest: ingest}}\n    with: {{views: 2, strategy: temporal, max_samples: 2}}\n")
}

/// `dataset`'s CSV: `scenes` scenes of 3 frames each.
fn write_dataset_csv(dir: &std::path::Path, dataset: &str, scenes: &[&str]) {
    let mut s = String::from("image,scene,dataset,width,height\n");
    for sc in scenes {
        for f in 0..3 {
            s.push_str(&format!(
                "/data/{dataset}/{sc}/{f}.png,{sc},{dataset},8,6\n"
            ));
        }
    }
    std::fs::create_dir_all(dir.join("manifests")).unwrap();
    std::fs::write(dir.join("manifests").join(format!("{dataset}.csv")), s).unwrap();
}

#[test]
fn a_new_csv_in_the_manifest_folder_ingests_only_that_csv_and_equals_a_fresh_run() {
    let (d, _r) = recipe_dir(&csv_folder_recipe("fail"));
    write_dataset_csv(d.path(), "beta", &["s0", "s1"]);
    let first = report(d.path(), &[]);
    assert_eq!(counts(&first, "ingest"), Some((1, 0)));
    // A new dataset's CSV that sorts before the old one: the old part keeps its key.
    write_dataset_csv(d.path(), "alpha", &["s0"]);
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(st.contains("1 part reused, 1 new: CSV "), "{st}");
    let rep = report(d.path(), &[]);
    assert_eq!(
        counts(&rep, "ingest"),
        Some((1, 1)),
        "only alpha.csv is read: {rep}"
    );
    assert_eq!(
        counts(&rep, "sample"),
        Some((1, 1)),
        "only alpha's scenes are sampled: {rep}"
    );
    let grown = (content(d.path(), "ingest"), content(d.path(), "sample"));
    std::fs::remove_dir_all(d.path().join("work")).unwrap();
    let fresh = report(d.path(), &[]);
    assert_eq!(counts(&fresh, "ingest"), Some((2, 0)));
    assert_eq!(
        (content(d.path(), "ingest"), content(d.path(), "sample")),
        grown,
        "the grown run's tables equal a from-scratch run's"
    );
    let rows = query_csv(d.path(), "SELECT count(*) AS n FROM ingest");
    assert!(rows.contains('9'), "{rows}");
}

#[test]
fn an_image_or_a_scene_in_two_csvs_is_an_error_naming_both_lines() {
    for on_error in ["fail", "skip"] {
        let (d, _r) = recipe_dir(&csv_folder_recipe(on_error));
        write_dataset_csv(d.path(), "beta", &["s0"]);
        // gamma.csv lists beta's first image again (line 2), then its own scene.
        std::fs::write(
            d.path().join("manifests/gamma.csv"),
            "image,scene,dataset,width,height\n/data/beta/s0/0.png,t0,gamma,8,6\n/data/gamma/t0/1.png,t0,gamma,8,6\n",
        )
        .unwrap();
        let o = ott3r(d.path(), &["run", "r.yaml"]);
        assert!(
            !o.status.success(),
            "{on_error}: a duplicate across CSVs must fail"
        );
        let err = stderr(&o);
        assert!(
            err.contains("gamma.csv:2: image `/data/beta/s0/0.png` is also listed at")
                && err.contains("beta.csv:2"),
            "{on_error}: {err}"
        );
        assert!(!d.path().join("work/ingest/_stage.json").exists());
        // A scene whose rows are split over two CSVs.
        std::fs::write(
            d.path().join("manifests/gamma.csv"),
            "image,scene,dataset,width,height\n/data/beta/s0/9.png,s0,beta,8,6\n",
        )
        .unwrap();
        let err = stderr(&ott3r(d.path(), &["run", "r.yaml"]));
        assert!(
            err.contains("gamma.csv:2: scene `s0` of dataset `beta` also has rows in")
                && err.contains("beta.csv"),
            "{on_error}: {err}"
        );
        // Fixed: the committed run reuses beta.csv's part.
        std::fs::remove_file(d.path().join("manifests/gamma.csv")).unwrap();
        let rep = report(d.path(), &[]);
        assert_eq!(counts(&rep, "ingest"), Some((0, 1)), "{on_error}: {rep}");
    }
}

/// Keyed stages keep their planned parts in `_cache/part-keys/<stage>.parquet` (reused while
/// their components and every file the planning hashed are unchanged); a damaged memo is
/// planned afresh and written again, and changes nothing else.
#[test]
fn a_damaged_plan_memo_only_costs_a_planning() {
    let (d, _r) = recipe_dir(&corpus("work", 2));
    report(d.path(), &[]);
    let memo = d.path().join("work/_cache/part-keys/teacher.parquet");
    let magic = |p: &std::path::Path| std::fs::read(p).unwrap()[..4].to_vec();
    assert_eq!(
        magic(&memo),
        b"PAR1",
        "the teacher's plan memo is a Parquet file"
    );
    for stage in ["synthetic", "ingest", "sample", "filter", "cache", "eval"] {
        let p = d
            .path()
            .join(format!("work/_cache/part-keys/{stage}.parquet"));
        assert!(p.is_file(), "{stage} declares part inputs: memoized");
    }
    std::fs::write(&memo, b"not a parquet file").unwrap();
    let st = ok(ott3r(d.path(), &["status", "r.yaml"]));
    assert!(!st.contains("stale"), "{st}");
    assert!(ran(&report(d.path(), &[]).to_string()).is_empty());
    assert_eq!(magic(&memo), b"PAR1", "written again");
    // Another grouping is another memo key: planned afresh, every teacher part recomputed.
    let rep = report(d.path(), &["--set", "teacher.samples_per_part=2"]);
    let (run, reused) = counts(&rep, "teacher").expect("teacher reran");
    assert!(run > 0 && reused == 0, "{rep}");
}

#[test]
fn a_teacher_with_where_labels_only_the_selected_samples() {
    let only_test = corpus("work", 3).replace(
        "with: {model: ground_truth, samples_per_part: 1}",
        "with: {model: ground_truth, samples_per_part: 1, where: \"split = 'test'\"}",
    );
    let (d, r) = recipe_dir(&only_test);
    report(d.path(), &[]);
    let labelled = query_csv(
        d.path(),
        "SELECT split, count(DISTINCT sample_id) AS n FROM \"teacher.views\" GROUP BY split",
    );
    let wanted = query_csv(
        d.path(),
        "SELECT split, count(*) AS n FROM sample WHERE split = 'test' GROUP BY split",
    );
    assert_eq!(labelled, wanted);
    assert!(
        labelled.lines().count() == 2 && labelled.contains("test,"),
        "{labelled}"
    );
    // A predicate over no column of the samples table names itself and the table.
    std::fs::write(&r, only_test.replace("split = 'test'", "nosuch = 1")).unwrap();
    let err = fails(ott3r(d.path(), &["run", "r.yaml"]));
    assert!(
        err.contains("samples table `sample.samples`: `where: nosuch = 1`: not found: unable to find column \"nosuch\""),
        "{err}"
    );
}
