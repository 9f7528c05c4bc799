//! The executor in-process, with the deterministic `seq` / `sum` test kinds.

use std::path::Path;

use pipeline::dataset::{read_commit, StageCommit};
use pipeline::executor::{Action, Engine, RunOptions, RunReport, StageStatus, State};
use pipeline::plan::plan;
use pipeline::progress::Progress;
use pipeline::recipe::Recipe;
use pipeline::stale::{FileProblem, StaleReason};
use pipeline::store::Store;
use pipeline::testkit;

const RECIPE: &str = "name: t
workdir: work
seed: 5
stages:
  gen:
    kind: seq
    with: {parts: 6, rows_per_part: 50, offset: 0.0}
  total:
    kind: sum
    inputs: {rows: gen}
    with: {scale: 1.0}
";

fn write_recipe(dir: &Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("r.yaml");
    std::fs::write(&p, text).unwrap();
    p
}

fn run(path: &Path, sets: &[&str], opts: RunOptions) -> RunReport {
    let reg = testkit::registry();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let plan = plan(Recipe::load(path, &sets).unwrap(), &reg).unwrap();
    Engine::new(&plan, Progress::hidden())
        .unwrap()
        .run(&opts)
        .unwrap()
}

fn status(path: &Path, sets: &[&str]) -> Vec<StageStatus> {
    let reg = testkit::registry();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let plan = plan(Recipe::load(path, &sets).unwrap(), &reg).unwrap();
    Engine::new(&plan, Progress::hidden())
        .unwrap()
        .status(false)
        .unwrap()
}

/// The text of each reason of a stale state; `None` for any other state.
fn reasons(state: &State) -> Option<Vec<String>> {
    match state {
        State::Stale { reasons } => Some(reasons.iter().map(|r| r.to_string()).collect()),
        _ => None,
    }
}

fn commit(dir: &Path, stage: &str) -> StageCommit {
    let s = Store::open(dir.join("work").to_str().unwrap()).unwrap();
    read_commit(&s, stage).unwrap().unwrap()
}

fn parts_run(r: &RunReport, stage: &str) -> Option<usize> {
    r.stages
        .iter()
        .find(|s| s.stage == stage)
        .and_then(|s| match s.action {
            Action::Ran { parts_run, .. } => Some(parts_run),
            _ => None,
        })
}

#[test]
fn second_run_does_nothing_and_param_change_reruns_downstream_only() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    let first = run(&r, &[], RunOptions::default());
    assert_eq!(first.ran(), vec!["gen", "total"]);
    assert_eq!(parts_run(&first, "gen"), Some(6));
    let c = commit(d.path(), "gen");
    assert_eq!(c.outputs["rows"].rows, 300);
    assert_eq!(c.summary["rows"], 300);
    assert!(c.artifacts.iter().any(|a| a.key == "gen/report.txt"));

    let again = run(&r, &[], RunOptions::default());
    assert!(again.ran().is_empty(), "{:?}", again.ran());

    // A param of the downstream stage: only it reruns.
    let st = status(&r, &["total.scale=2"]);
    assert_eq!(st[0].state, State::Fresh);
    assert_eq!(
        reasons(&st[1].state),
        Some(vec!["param `scale` changed 1.0 -> 2.0".to_string()])
    );
    let rerun = run(&r, &["total.scale=2"], RunOptions::default());
    assert_eq!(rerun.ran(), vec!["total"]);

    // A param of the upstream stage: both rerun; downstream says why.
    let st = status(&r, &["total.scale=2", "gen.offset=1.5"]);
    assert_eq!(
        reasons(&st[0].state),
        Some(vec!["param `offset` changed 0.0 -> 1.5".to_string()])
    );
    assert_eq!(
        st[1].state,
        State::Pending {
            upstream: "gen".into()
        }
    );
    let rerun = run(
        &r,
        &["total.scale=2", "gen.offset=1.5"],
        RunOptions::default(),
    );
    assert_eq!(rerun.ran(), vec!["gen", "total"]);
    let st = status(&r, &["total.scale=2"]);
    assert_eq!(
        reasons(&st[0].state),
        Some(vec!["param `offset` changed 1.5 -> 0.0".to_string()])
    );
}

#[test]
fn an_upstream_rerun_with_identical_output_leaves_downstream_fresh() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    run(&r, &[], RunOptions::default());
    // sleep_ms does not change the rows: `gen` reruns, writes the same bytes (footers carry
    // nothing run-specific), and `total`, which keys on its input's content, is fresh.
    let rerun = run(&r, &["gen.sleep_ms=1"], RunOptions::default());
    assert_eq!(rerun.ran(), vec!["gen"]);
    let st = status(&r, &["gen.sleep_ms=1"]);
    assert_eq!(
        (st[0].state.clone(), st[1].state.clone()),
        (State::Fresh, State::Fresh)
    );
    let st = status(&r, &[]);
    assert_eq!(
        reasons(&st[0].state),
        Some(vec!["param `sleep_ms` changed 1 -> 0".to_string()])
    );
    // A real change upstream still reruns downstream.
    let rerun = run(&r, &["gen.offset=2"], RunOptions::default());
    assert_eq!(rerun.ran(), vec!["gen", "total"]);
}

const KEYED: &str = "name: t
workdir: work
seed: 5
stages:
  gen:
    kind: seq
    with: {parts: 4, rows_per_part: 50, keyed: true}
  total:
    kind: sum
    inputs: {rows: gen}
    with: {keyed: true}
";

fn parts_reused(r: &RunReport, stage: &str) -> Option<usize> {
    r.stages
        .iter()
        .find(|s| s.stage == stage)
        .and_then(|s| match s.action {
            Action::Ran { parts_reused, .. } => Some(parts_reused),
            _ => None,
        })
}

fn part_hashes(dir: &Path, stage: &str) -> Vec<String> {
    commit(dir, stage)
        .outputs
        .values()
        .flat_map(|o| o.parts.iter().map(|p| p.blake3.clone()))
        .collect()
}

#[test]
fn added_parts_of_a_keyed_stage_run_alone_and_equal_a_fresh_run() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), KEYED);
    run(&r, &[], RunOptions::default());
    // `parts` is plan-only: parts 0..4 keep their keys, so only parts 4 and 5 run, in both
    // stages; status says so before the run.
    let st = status(&r, &["gen.parts=6"]);
    match &st[0].state {
        State::Stale { reasons } => assert_eq!(
            reasons.last().unwrap().to_string(),
            "4 parts reused, 2 new: part 4, part 5",
            "{reasons:?}"
        ),
        other => panic!("{other:?}"),
    }
    let grown = run(&r, &["gen.parts=6"], RunOptions::default());
    assert_eq!(
        (parts_run(&grown, "gen"), parts_reused(&grown, "gen")),
        (Some(2), Some(4))
    );
    assert_eq!(
        (parts_run(&grown, "total"), parts_reused(&grown, "total")),
        (Some(2), Some(4))
    );
    let c = commit(d.path(), "gen");
    assert_eq!((c.parts_run, c.parts_reused, c.part_keys.len()), (2, 4, 6));
    // The same datasets, file for file, as a run that had 6 parts from the start.
    let fresh = tempfile::tempdir().unwrap();
    let rf = write_recipe(fresh.path(), KEYED);
    run(&rf, &["gen.parts=6"], RunOptions::default());
    for stage in ["gen", "total"] {
        assert_eq!(
            part_hashes(d.path(), stage),
            part_hashes(fresh.path(), stage),
            "{stage}"
        );
        assert_eq!(
            commit(d.path(), stage).fingerprint,
            commit(fresh.path(), stage).fingerprint,
            "{stage}"
        );
    }
    assert!(run(&r, &["gen.parts=6"], RunOptions::default())
        .ran()
        .is_empty());
    // Back to 4: every part is an earlier one (nothing computed), the extra files removed.
    let shrunk = run(&r, &[], RunOptions::default());
    assert_eq!(
        (parts_run(&shrunk, "gen"), parts_reused(&shrunk, "gen")),
        (Some(0), Some(4))
    );
    assert_eq!(
        std::fs::read_dir(d.path().join("work/gen/rows"))
            .unwrap()
            .count(),
        4
    );
    // A param that is in the key recomputes every part; --force too.
    let changed = run(&r, &["gen.offset=1"], RunOptions::default());
    assert_eq!(
        (parts_run(&changed, "gen"), parts_reused(&changed, "gen")),
        (Some(4), Some(0))
    );
    let forced = run(
        &r,
        &["gen.offset=1"],
        RunOptions {
            force: true,
            ..Default::default()
        },
    );
    assert_eq!(
        (parts_run(&forced, "gen"), parts_reused(&forced, "gen")),
        (Some(4), Some(0))
    );
}

#[test]
fn a_reused_part_is_verified_like_a_committed_one() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), KEYED);
    run(&r, &[], RunOptions::default());
    // Corrupt the file of part 1, then grow: part 1 cannot be reused and is recomputed.
    let c = commit(d.path(), "gen");
    let f = d.path().join("work").join(&c.outputs["rows"].parts[1].key);
    let mut b = std::fs::read(&f).unwrap();
    let n = b.len();
    b[n / 2] ^= 0xff;
    std::fs::write(&f, &b).unwrap();
    let grown = run(
        &r,
        &["gen.parts=5"],
        RunOptions {
            verify: true,
            ..Default::default()
        },
    );
    assert_eq!(
        (parts_run(&grown, "gen"), parts_reused(&grown, "gen")),
        (Some(2), Some(3))
    );
    let fresh = tempfile::tempdir().unwrap();
    let rf = write_recipe(fresh.path(), KEYED);
    run(&rf, &["gen.parts=5"], RunOptions::default());
    assert_eq!(
        part_hashes(d.path(), "gen"),
        part_hashes(fresh.path(), "gen")
    );
}

#[test]
fn sharded_runs_of_a_grown_keyed_stage_compute_only_the_new_parts() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), KEYED);
    run(&r, &[], RunOptions::default());
    let mut ran = 0;
    for s in 0..2 {
        let rep = run(
            &r,
            &["gen.parts=7"],
            RunOptions {
                only: vec!["gen".into()],
                shard: Some((s, 2)),
                ..Default::default()
            },
        );
        if let Action::ShardDone { parts_run, .. } = rep.stages[0].action {
            ran += parts_run;
        }
    }
    assert_eq!(ran, 3, "parts 4, 5, 6 only");
    let fin = run(&r, &["gen.parts=7"], RunOptions::default());
    assert_eq!(
        parts_run(&fin, "gen"),
        Some(0),
        "the commit run computes nothing"
    );
}

#[test]
fn seed_is_part_of_the_fingerprint_of_kinds_that_use_it() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    run(&r, &[], RunOptions::default());
    let st = status(&r, &["seed=6"]);
    assert_eq!(reasons(&st[0].state), Some(vec!["seed 5 -> 6".to_string()]));
}

#[test]
fn flipped_byte_in_a_committed_part_is_caught_and_only_that_part_redone() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    run(&r, &[], RunOptions::default());
    let before = commit(d.path(), "gen");
    let f = d.path().join("work/gen/rows/part-00003.parquet");
    let mut bytes = std::fs::read(&f).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&f, &bytes).unwrap();
    let st = status(&r, &[]);
    match &st[0].state {
        State::Stale { reasons } => assert!(
            reasons[0].to_string().contains("part-00003.parquet")
                && reasons[0].to_string().contains("hash")
                && matches!(
                    &reasons[0],
                    StaleReason::CommittedFile {
                        problem: FileProblem::Corrupt,
                        ..
                    }
                ),
            "{reasons:?}"
        ),
        s => panic!("expected stale, got {s:?}"),
    }
    let rerun = run(&r, &[], RunOptions::default());
    assert_eq!(parts_run(&rerun, "gen"), Some(1));
    // The redone part is byte-identical, so downstream stays fresh.
    assert!(matches!(rerun.stages[1].action, Action::Fresh));
    let after = commit(d.path(), "gen");
    assert_eq!(
        before.outputs["rows"].content,
        after.outputs["rows"].content
    );
}

#[test]
fn shards_then_an_unsharded_commit_equal_a_plain_run() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let ra = write_recipe(a.path(), RECIPE);
    let rb = write_recipe(b.path(), RECIPE);
    run(&ra, &[], RunOptions::default());
    let s0 = run(
        &rb,
        &[],
        RunOptions {
            only: vec!["gen".into()],
            shard: Some((0, 3)),
            ..Default::default()
        },
    );
    assert!(
        matches!(
            s0.stages[0].action,
            Action::ShardDone {
                parts_run: 2,
                committed: 2,
                parts: 6
            }
        ),
        "{:?}",
        s0.stages[0].action
    );
    assert!(matches!(
        status(&rb, &[])[0].state,
        State::Partial { done: 2, of: 6 }
    ));
    run(
        &rb,
        &[],
        RunOptions {
            only: vec!["gen".into()],
            shard: Some((1, 3)),
            ..Default::default()
        },
    );
    run(
        &rb,
        &[],
        RunOptions {
            only: vec!["gen".into()],
            shard: Some((2, 3)),
            ..Default::default()
        },
    );
    let fin = run(&rb, &[], RunOptions::default());
    assert_eq!(
        parts_run(&fin, "gen"),
        Some(0),
        "the commit run computes nothing"
    );
    assert_eq!(parts_run(&fin, "total"), Some(6));
    for stage in ["gen", "total"] {
        let (ca, cb) = (commit(a.path(), stage), commit(b.path(), stage));
        assert_eq!(ca.fingerprint, cb.fingerprint);
        for (o, rec) in &ca.outputs {
            let hashes_a: Vec<_> = rec.parts.iter().map(|p| &p.blake3).collect();
            let hashes_b: Vec<_> = cb.outputs[o].parts.iter().map(|p| &p.blake3).collect();
            assert_eq!(hashes_a, hashes_b, "{stage}.{o}");
        }
    }
}

#[test]
fn only_requires_committed_inputs_and_from_selects_downstream() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    let rep = run(
        &r,
        &[],
        RunOptions {
            only: vec!["total".into()],
            ..Default::default()
        },
    );
    assert!(rep.ran().is_empty());
    assert!(matches!(rep.stages[1].action, Action::Waiting { .. }));
    let rep = run(
        &r,
        &[],
        RunOptions {
            from: vec!["gen".into()],
            ..Default::default()
        },
    );
    assert_eq!(rep.ran(), vec!["gen", "total"]);
    let rep = run(
        &r,
        &[],
        RunOptions {
            only: vec!["total".into()],
            force: true,
            ..Default::default()
        },
    );
    assert_eq!(rep.ran(), vec!["total"]);
}

#[test]
fn fewer_parts_after_a_change_removes_the_leftovers() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    run(&r, &[], RunOptions::default());
    run(&r, &["gen.parts=2"], RunOptions::default());
    let mut files: Vec<String> = std::fs::read_dir(d.path().join("work/gen/rows"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    assert_eq!(files, vec!["part-00000.parquet", "part-00001.parquet"]);
    assert_eq!(commit(d.path(), "total").outputs["sums"].rows, 2);
}

#[test]
fn dry_run_changes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let r = write_recipe(d.path(), RECIPE);
    let rep = run(
        &r,
        &[],
        RunOptions {
            dry_run: true,
            ..Default::default()
        },
    );
    assert_eq!(rep.ran(), vec!["gen", "total"]);
    assert!(!d.path().join("work/gen").exists());
}
