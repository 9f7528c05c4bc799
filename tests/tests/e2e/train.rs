//! The `train` stage on the demo's data at a small size: the log, the student artifacts, and a
//! resume from a checkpoint that continues the interrupted loss curve exactly.

use crate::common;

use common::*;

fn args(work: &std::path::Path, extra: &[&str]) -> Vec<String> {
    let demo = repo_root().join("recipes/demo.yaml");
    let mut a: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    a.insert(1, demo.to_str().unwrap().to_string());
    for s in [
        "synthetic.frames=16",
        "synthetic.width=70",
        "synthetic.height=42",
        "sample.views=4",
        "train.steps=6",
        "train.warmup_steps=2",
        "train.checkpoint_every=3",
        "train.val_every=3",
        "train.views=3",
        "student.resolution=70x42",
        "untrained.resolution=70x42",
        "export_student.resolution=70x42",
        "bench.resolution=70x42",
        "bench.views=[2, 4]",
        "bench.repeats=1",
    ] {
        a.extend(["--set".to_string(), s.to_string()]);
    }
    a.extend(["--set".to_string(), format!("workdir={}", work.display())]);
    a
}

fn run(dir: &std::path::Path, a: &[String]) -> std::process::Output {
    ott3r(dir, &a.iter().map(String::as_str).collect::<Vec<_>>())
}

#[test]
fn train_logs_every_step_writes_the_student_and_resumes_exactly() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    ok(run(d.path(), &args(&work, &["run", "--only", "synthetic"])));
    ok(run(d.path(), &args(&work, &["run"])));
    // Every table the demo's kinds wrote has the columns their reference declares.
    let sets: Vec<String> = args(&work, &["run"])
        .chunks(2)
        .filter(|kv| kv[0] == "--set")
        .map(|kv| kv[1].clone())
        .collect();
    let checked = assert_outputs_as_declared(&repo_root().join("recipes/demo.yaml"), &sets);
    assert!(checked >= 20, "{checked} outputs checked");
    let log_sql = "SELECT step, lr, total, grad_norm, val_total FROM train ORDER BY step";
    let first = ok(run(
        d.path(),
        &args(&work, &["query", log_sql, "--format", "csv"]),
    ));
    let lines: Vec<&str> = first.lines().collect();
    assert_eq!(lines.len(), 7, "header + 6 steps:\n{first}");
    // Validation at steps 3 and 6 only.
    assert_eq!(
        lines.iter().skip(1).filter(|l| !l.ends_with(',')).count(),
        2,
        "{first}"
    );
    for f in ["student.safetensors", "student.json"] {
        assert!(work.join("train").join(f).is_file(), "{f}");
    }
    // The student loads back as a pi3-architecture model with its config.
    let cfg = ott3r_nn::Pi3Config::from_file(work.join("train/student.json")).unwrap();
    assert_eq!(cfg, ott3r_nn::Pi3Config::student_tiny());
    ott3r_nn::load_pi3_cpu(&cfg, work.join("train/student.safetensors")).unwrap();

    // Simulate a crash after the step-3 checkpoint: drop the commit and the outputs, keep the
    // checkpoints. The rerun resumes at step 3 and reproduces steps 4-6 exactly.
    let t = work.join("train");
    std::fs::remove_file(t.join("_stage.json")).unwrap();
    std::fs::remove_dir_all(t.join("_parts")).unwrap();
    std::fs::remove_dir_all(t.join("log")).unwrap();
    let ckpts = std::fs::read_dir(t.join("_work/checkpoints"))
        .unwrap()
        .count();
    assert_eq!(ckpts, 1, "one fingerprint folder");
    let st = ok(run(d.path(), &args(&work, &["status"])));
    let line = st.lines().find(|l| l.starts_with("train ")).unwrap();
    assert!(
        line.contains("partial") && line.contains("resumes at step 3 of 6"),
        "status names the checkpoint, not `never run`: {line}"
    );
    let o = run(d.path(), &args(&work, &["run"]));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming at step 3"), "{}", stderr(&o));
    let second = ok(run(
        d.path(),
        &args(&work, &["query", log_sql, "--format", "csv"]),
    ));
    assert_eq!(second, first, "the resumed run gives the same log");

    // `--force` recomputes: it does not resume from the checkpoints (they could come from an
    // older binary), and it trains the same 6 steps to the same log.
    let o = run(
        d.path(),
        &args(&work, &["run", "--only", "train", "--force"]),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("forced, starting from step 0") && !stderr(&o).contains("resuming"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        ok(run(
            d.path(),
            &args(&work, &["query", log_sql, "--format", "csv"])
        )),
        first,
        "the forced run gives the same log"
    );

    // A filtered subset of the cache, without rewriting it: `where:` narrows the training
    // samples to one scene; the cache stage is not rerun.
    let q = ok(run(d.path(), &args(&work, &["query", "SELECT scene, count(DISTINCT sample_id) AS n FROM cache WHERE split = 'train' GROUP BY scene ORDER BY scene", "--format", "csv"])));
    let rows: Vec<(String, usize)> = q
        .lines()
        .skip(1)
        .map(|l| {
            let (s, n) = l.split_once(',').unwrap();
            (s.to_string(), n.parse().unwrap())
        })
        .collect();
    assert!(rows.len() >= 2, "several training scenes: {q}");
    let summary = |work: &std::path::Path| -> serde_json::Value {
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(work.join("train/_stage.json")).unwrap())
                .unwrap();
        j["summary"].clone()
    };
    let all: usize = rows.iter().map(|r| r.1).sum();
    assert_eq!(
        summary(&work)["train_samples"],
        all,
        "unfiltered: every training sample"
    );
    let (scene, n) = &rows[0];
    let mut a = args(&work, &["run", "--json"]);
    a.extend([
        "--set".to_string(),
        format!("train.where=scene = '{scene}'"),
    ]);
    let o = run(d.path(), &a);
    assert!(o.status.success(), "{}", stderr(&o));
    let rep = stdout(&o);
    assert!(
        ran(&rep).contains(&"train".to_string()) && !ran(&rep).contains(&"cache".to_string()),
        "{rep}"
    );
    assert_eq!(summary(&work)["train_samples"], *n, "only scene `{scene}`");
    // A predicate nothing matches is an error naming it.
    let mut a = args(&work, &["run"]);
    a.extend([
        "--set".to_string(),
        "train.where=valid_fraction > 2".to_string(),
    ]);
    let o = run(d.path(), &a);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no training samples in the cache match")
            && stderr(&o).contains("valid_fraction > 2"),
        "{}",
        stderr(&o)
    );

    // Data parallel over two CPU replicas in bf16: a real run of the stage on that placement.
    let mut a = args(&work, &["run", "--only", "train"]);
    a.extend(
        [
            "--set",
            "train.devices=[cpu, cpu]",
            "--set",
            "train.precision=bf16",
        ]
        .map(String::from),
    );
    let o = run(d.path(), &a);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("2 replica(s)") && stderr(&o).contains("Bf16"),
        "{}",
        stderr(&o)
    );
    let log = ok(run(d.path(), &args(&work, &["query", "SELECT count(*) AS n, min(total) > 0 AS pos, max(total) < 100 AS finite FROM train", "--format", "csv"])));
    assert_eq!(log.lines().nth(1), Some("6,true,true"), "{log}");
    // A device this build cannot open is named before anything runs.
    let mut a = args(&work, &["run", "--only", "train"]);
    a.extend(["--set", "train.devices=[cpu, tpu]"].map(String::from));
    let o = run(d.path(), &a);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown device `tpu`"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_corrupt_latest_checkpoint_falls_back_to_the_one_before_it() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let with = |extra: &[&str]| {
        let mut a = args(&work, extra);
        a.extend(["--set".to_string(), "train.checkpoint_every=2".to_string()]);
        a
    };
    ok(run(d.path(), &with(&["run"])));
    let log_sql = "SELECT step, lr, total, grad_norm, val_total FROM train ORDER BY step";
    let first = ok(run(d.path(), &with(&["query", log_sql, "--format", "csv"])));
    // A crash after the step-4 checkpoint, whose weights file was then truncated, and a
    // leftover of a failed write.
    let t = work.join("train");
    std::fs::remove_file(t.join("_stage.json")).unwrap();
    std::fs::remove_dir_all(t.join("_parts")).unwrap();
    std::fs::remove_dir_all(t.join("log")).unwrap();
    let root = std::fs::read_dir(t.join("_work/checkpoints"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    assert_eq!(
        std::fs::read_to_string(root.join("LATEST")).unwrap().trim(),
        "step-00000004"
    );
    let w = root.join("step-00000004/weights.safetensors");
    let len = std::fs::metadata(&w).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&w)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    std::fs::create_dir_all(root.join("step-00000006.tmp")).unwrap();
    let o = run(d.path(), &with(&["run"]));
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("step-00000004` is unusable") && err.contains("resuming at step 2"),
        "{err}"
    );
    assert!(
        !root.join("step-00000006.tmp").exists(),
        "the failed write's folder is removed"
    );
    assert_eq!(
        ok(run(d.path(), &with(&["query", log_sql, "--format", "csv"]))),
        first,
        "resumed from step 2, the same log"
    );
}

/// `select_split`: the student `train` outputs is the one of the validation whose selection
/// score (each `select_by` metric over its first value, summed) is lowest, kept beside the
/// checkpoints, and a resumed run outputs the same bytes.
#[test]
fn select_split_outputs_the_best_validations_weights_and_survives_a_resume() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let with = |extra: &[&str]| {
        let mut a = args(&work, extra);
        for s in [
            "train.val_every=1",
            "train.select_split=test",
            "train.select_samples=2",
            "train.select_by=[total, rot_err_median]",
        ] {
            a.extend(["--set".to_string(), s.to_string()]);
        }
        a
    };
    ok(run(d.path(), &with(&["run"])));
    let q = ok(run(
        d.path(),
        &with(&[
            "query",
            "SELECT step, sel_total, sel_rot_err_median FROM train WHERE sel_total IS NOT NULL ORDER BY step",
            "--format",
            "csv",
        ]),
    ));
    let rows: Vec<(usize, f64, f64)> = q
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
            )
        })
        .collect();
    assert_eq!(rows.len(), 6, "a selection validation at every step: {q}");
    let score = |r: &(usize, f64, f64)| r.1 / rows[0].1 + r.2 / rows[0].2;
    let best = rows
        .iter()
        .fold(None::<&(usize, f64, f64)>, |b, r| match b {
            Some(b) if score(b) <= score(r) => Some(b),
            _ => Some(r),
        })
        .unwrap();
    let root = std::fs::read_dir(work.join("train/_work/checkpoints"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    assert_eq!(
        std::fs::read_to_string(root.join("best/step")).unwrap(),
        best.0.to_string(),
        "the kept weights are the lowest score's: {rows:?}"
    );
    let out = std::fs::read(work.join("train/student.safetensors")).unwrap();
    assert_eq!(
        out,
        std::fs::read(root.join("best/student.safetensors")).unwrap()
    );
    // A crash after the step-3 checkpoint: the rerun resumes and outputs the same weights.
    let t = work.join("train");
    std::fs::remove_file(t.join("_stage.json")).unwrap();
    std::fs::remove_dir_all(t.join("_parts")).unwrap();
    std::fs::remove_dir_all(t.join("log")).unwrap();
    let o = run(d.path(), &with(&["run", "--only", "train"]));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("resuming at step 3"), "{}", stderr(&o));
    assert_eq!(std::fs::read(t.join("student.safetensors")).unwrap(), out);
    // The selection must not reward memorising, and a higher-is-better score is refused.
    let mut a = with(&["status"]);
    a.extend(["--set".to_string(), "train.select_split=train".to_string()]);
    let e = stderr(&run(d.path(), &a));
    assert!(
        e.contains("select_split") && e.contains("training split"),
        "{e}"
    );
    let mut a = with(&["status"]);
    a.extend(["--set".to_string(), "train.select_by=[rra5]".to_string()]);
    let e = stderr(&run(d.path(), &a));
    assert!(e.contains("higher-is-better"), "{e}");
}

/// SIGTERM in the middle of training (a scheduler ending the job): the stage writes a
/// checkpoint at the step it reached, exits 75, and the next run resumes from that step
/// instead of the last `checkpoint_every`.
#[test]
fn sigterm_during_training_checkpoints_the_step_reached_and_exits_75() {
    use std::io::BufRead;
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let mut a = args(&work, &["run"]);
    for s in [
        "train.steps=100000",
        "train.checkpoint_every=100000",
        "train.val_every=100000",
    ] {
        a.extend(["--set".to_string(), s.to_string()]);
    }
    let mut child = std::process::Command::new(bin())
        .current_dir(d.path())
        .arg("--no-progress")
        .args(&a)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let err = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
            if line.contains("`train`: running") {
                let _ = tx.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    rx.recv_timeout(std::time::Duration::from_secs(300))
        .expect("train starts");
    std::thread::sleep(std::time::Duration::from_secs(3));
    // SAFETY: kill(2) on the child this test started.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let status = child.wait().unwrap();
    let err = reader.join().unwrap();
    assert_eq!(status.code(), Some(75), "{err}");
    let at = err
        .split("stopped by SIGTERM after step ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse::<usize>().ok())
        .unwrap_or_else(|| panic!("the step reached is named: {err}"));
    assert!(at >= 1, "{err}");
    let mut status_args = a.clone();
    status_args[0] = "status".into();
    let st = ok(run(d.path(), &status_args));
    let line = st.lines().find(|l| l.starts_with("train ")).unwrap();
    assert!(
        line.contains(&format!("resumes at step {at} of 100000")),
        "the rerun starts where SIGTERM stopped it: {line}"
    );
}

/// The stages that read a `train` stage's weights (`teacher` with `model: student`, `bench`)
/// key on `student.safetensors` and `student.json` only, not on the training log, whose
/// timings differ on every run: a resumed or forced training that ends at the same weights
/// leaves them fresh, with the same part keys; other weights rerun them.
#[test]
fn a_training_that_ends_at_the_same_weights_leaves_its_consumers_fresh() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    ok(run(d.path(), &args(&work, &["run", "--only", "synthetic"])));
    ok(run(d.path(), &args(&work, &["run"])));
    let commit = |stage: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(work.join(stage).join("_stage.json")).unwrap())
            .unwrap()
    };
    let consumers = ["student", "export_student", "bench"];
    let before: Vec<serde_json::Value> = consumers.iter().map(|s| commit(s)).collect();
    let weights = || std::fs::read(work.join("train/student.safetensors")).unwrap();
    let (w0, log0) = (
        weights(),
        commit("train")["outputs"]["log"]["content"].clone(),
    );

    // A crash after the step-3 checkpoint: the resumed training writes the same weights and
    // a log with other timings. Only `train` runs.
    let t = work.join("train");
    std::fs::remove_file(t.join("_stage.json")).unwrap();
    std::fs::remove_dir_all(t.join("_parts")).unwrap();
    std::fs::remove_dir_all(t.join("log")).unwrap();
    let rep = ok(run(d.path(), &args(&work, &["run", "--json"])));
    assert_eq!(ran(&rep), ["train"], "{rep}");
    assert_eq!(
        weights(),
        w0,
        "the resumed training ends at the same weights"
    );
    assert_ne!(
        commit("train")["outputs"]["log"]["content"],
        log0,
        "the log's timings differ"
    );
    // A forced retrain: the same.
    ok(run(
        d.path(),
        &args(&work, &["run", "--only", "train", "--force"]),
    ));
    let st: serde_json::Value =
        serde_json::from_str(&ok(run(d.path(), &args(&work, &["status", "--json"])))).unwrap();
    for s in st.as_array().unwrap() {
        assert_eq!(s["state"], "fresh", "{s}");
    }
    for (s, b) in consumers.iter().zip(&before) {
        let c = commit(s);
        assert_eq!(c["fingerprint"], b["fingerprint"], "{s}");
        assert_eq!(c["part_keys"], b["part_keys"], "{s}");
    }

    // One more step: other weights, and the consumers' keys change with them.
    let mut a = args(&work, &["run", "--json"]);
    a.extend(["--set".to_string(), "train.steps=7".to_string()]);
    let rep = ok(run(d.path(), &a));
    assert_ne!(weights(), w0);
    for s in consumers {
        assert!(ran(&rep).contains(&s.to_string()), "{s}: {rep}");
    }
    let (student, b) = (commit("student"), &before[0]);
    let keys = |c: &serde_json::Value| c["part_keys"].as_array().unwrap().clone();
    assert!(!keys(b).is_empty(), "the student's parts are keyed");
    assert!(
        keys(&student).iter().all(|k| !keys(b).contains(k)),
        "every part of `student` has a new key"
    );
}
