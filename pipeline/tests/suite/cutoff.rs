//! Early cutoff for slots that read only some artifacts of their input's stage: `peek` reads
//! the `report.txt` of a `seq` stage and nothing else, so new rows with the same report leave
//! it fresh, its part key unchanged; `sum`, which reads the rows, reruns.

use std::path::Path;

use pipeline::dataset::{read_commit, Dataset, StageCommit};
use pipeline::executor::{Action, Engine, RunOptions, RunReport, StageStatus, State};
use pipeline::plan::plan;
use pipeline::progress::Progress;
use pipeline::recipe::Recipe;
use pipeline::stage::Registry;
use pipeline::store::Store;
use pipeline::testkit;

const RECIPE: &str = "name: t
workdir: work
seed: 5
stages:
  gen:
    kind: seq
    with: {parts: 2, rows_per_part: 5, offset: 0.0}
  total:
    kind: sum
    inputs: {rows: gen}
  peek:
    kind: peek
    inputs: {from: gen}
    with: {keyed: true}
";

fn registry() -> Registry {
    let mut r = testkit::registry();
    r.register::<testkit::Peek>();
    r
}

fn engine_do<T>(dir: &Path, sets: &[&str], f: impl FnOnce(&Engine) -> T) -> T {
    let p = dir.join("r.yaml");
    std::fs::write(&p, RECIPE).unwrap();
    let reg = registry();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let plan = plan(Recipe::load(&p, &sets).unwrap(), &reg).unwrap();
    f(&Engine::new(&plan, Progress::hidden()).unwrap())
}

fn run(dir: &Path, sets: &[&str], opts: RunOptions) -> RunReport {
    engine_do(dir, sets, |e| e.run(&opts).unwrap())
}

fn status(dir: &Path, sets: &[&str]) -> Vec<StageStatus> {
    engine_do(dir, sets, |e| e.status(false).unwrap())
}

fn commit(dir: &Path, stage: &str) -> StageCommit {
    let s = Store::open(dir.join("work").to_str().unwrap()).unwrap();
    read_commit(&s, stage).unwrap().unwrap()
}

/// The one row `peek` wrote.
fn peeked(dir: &Path) -> String {
    let s = Store::open(dir.join("work").to_str().unwrap()).unwrap();
    let c = commit(dir, "peek");
    let t = Dataset::new(&s, "peek", "report", c.outputs["report"].clone())
        .read_all()
        .unwrap()
        .concat()
        .unwrap();
    let col = t.column_by_name("text").unwrap();
    let col = col
        .as_any()
        .downcast_ref::<pipeline::arrow::array::StringArray>()
        .unwrap();
    col.value(0).to_string()
}

fn action<'a>(r: &'a RunReport, stage: &str) -> &'a Action {
    &r.stages.iter().find(|s| s.stage == stage).unwrap().action
}

#[test]
fn new_rows_with_the_same_artifact_leave_a_slot_that_reads_only_it_fresh() {
    let d = tempfile::tempdir().unwrap();
    let first = run(d.path(), &[], RunOptions::default());
    assert_eq!(first.ran(), vec!["gen", "total", "peek"]);
    assert_eq!(peeked(d.path()), "10 rows\n");
    let before = commit(d.path(), "peek");
    let rows_before = commit(d.path(), "gen").outputs["rows"].content.clone();

    // Other values, as many rows: the report is the same bytes. `total` reads the rows and
    // reruns; `peek` reads the report only and is fresh, with the same key for its part.
    let moved = run(d.path(), &["gen.offset=1"], RunOptions::default());
    assert_eq!(moved.ran(), vec!["gen", "total"]);
    assert!(matches!(action(&moved, "peek"), Action::Fresh));
    let st = status(d.path(), &["gen.offset=1"]);
    assert!(st.iter().all(|s| s.state == State::Fresh), "{st:?}");
    let after = commit(d.path(), "peek");
    assert_eq!(after.fingerprint, before.fingerprint);
    assert_eq!(after.part_keys, before.part_keys);
    assert_ne!(
        commit(d.path(), "gen").outputs["rows"].content,
        rows_before,
        "the rows did change"
    );

    // More rows: another report. `peek` is stale because of its input, its one part is new,
    // and once it runs it has read the new report.
    let sets = ["gen.offset=1", "gen.rows_per_part=6"];
    run(
        d.path(),
        &sets,
        RunOptions {
            only: vec!["gen".into()],
            ..Default::default()
        },
    );
    let st = status(d.path(), &sets);
    let peek = st.iter().find(|s| s.stage == "peek").unwrap();
    assert_eq!(
        peek.state.detail(),
        "input `from` changed; 0 parts reused, 1 new: report"
    );
    let grown = run(d.path(), &sets, RunOptions::default());
    assert_eq!(grown.ran(), vec!["total", "peek"]);
    assert_eq!(peeked(d.path()), "12 rows\n");
    assert_ne!(commit(d.path(), "peek").part_keys, before.part_keys);
}
