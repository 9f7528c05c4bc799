//! Helpers for driving the CLI.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_ott3r-e2e")
}

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Runs `ott3r ARGS` in `dir` without progress bars.
pub fn ott3r(dir: &Path, args: &[&str]) -> Output {
    ott3r_env(dir, args, &[])
}

pub fn ott3r_env(dir: &Path, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(bin());
    c.current_dir(dir)
        .arg("--no-progress")
        .args(args)
        .env_remove("RUST_LOG");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("the ott3r binary runs")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts success and returns stdout.
pub fn ok(o: Output) -> String {
    assert!(
        o.status.success(),
        "ott3r failed ({:?})\nstdout:\n{}\nstderr:\n{}",
        o.status,
        stdout(&o),
        stderr(&o)
    );
    stdout(&o)
}

/// Asserts failure and returns stderr.
pub fn fails(o: Output) -> String {
    assert!(
        !o.status.success(),
        "ott3r succeeded where it should fail\nstdout:\n{}",
        stdout(&o)
    );
    stderr(&o)
}

/// Stage names that ran, from `run --json`.
pub fn ran(report_json: &str) -> Vec<String> {
    let v: serde_json::Value = serde_json::from_str(report_json).expect("run --json prints JSON");
    v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["action"] == "ran" || s["action"] == "shard_done")
        .map(|s| s["stage"].as_str().unwrap().to_string())
        .collect()
}

pub fn parts_run(report_json: &str, stage: &str) -> Option<u64> {
    let v: serde_json::Value = serde_json::from_str(report_json).unwrap();
    v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == stage)
        .and_then(|s| s["parts_run"].as_u64())
}

/// A recipe of command stages: `frames` (CSV, one part per scene) -> `strided` (awk over
/// the CSV view of `frames`) -> `listing` (a folder output).
pub const CHAIN: &str = r#"name: chain
workdir: work
seed: 3
stages:
  frames:
    kind: command
    with:
      output: csv
      parts: 4
      argv: [sh, -c, "awk -v s={part} 'BEGIN{print \"image,scene,frame\"; for(i=0;i<30;i++) printf \"scene%d/%04d.png,scene%d,%d\\n\", s, i, s, i}' > {output}"]
  strided:
    kind: command
    inputs: {frames: frames}
    with:
      output: csv
      argv: [sh, -c, "awk -F, -v k=10 'NR==1{print $0; next} $3 % k == 0' {input.frames:csv} > {output}"]
  listing:
    kind: command
    inputs: {picked: strided}
    with:
      output: dir
      argv: [sh, -c, "cp {input.picked:csv} {output}/picked.csv && echo done > {output}/note.txt"]
"#;

/// A slow many-part stage (each part logs its index to `$OTT3R_TEST_LOG`, sleeps 0.3 s and
/// writes one row) and a stage reading it: the subject of the kill / resume tests.
pub fn slow_recipe(workdir: &str, parts: usize) -> String {
    format!(
        r#"name: slow
workdir: {workdir}
stages:
  slow:
    kind: command
    with:
      output: csv
      parts: {parts}
      argv: [sh, -c, "echo {{part}} >> \"$OTT3R_TEST_LOG\"; sleep 0.3; printf 'part,sq\n{{part}},%d\n' $(({{part}}*{{part}})) > {{output}}"]
  after:
    kind: command
    inputs: {{s: slow}}
    with:
      output: csv
      argv: [sh, -c, "cp {{input.s:csv}} {{output}}"]
"#
    )
}

/// Starts `ott3r ARGS` in `dir` in the background (quiet, no output captured).
pub fn spawn(dir: &Path, args: &[&str], env: &[(&str, &str)]) -> std::process::Child {
    let mut c = Command::new(bin());
    c.current_dir(dir)
        .args(["--no-progress", "-q"])
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    for (k, v) in env {
        c.env(k, v);
    }
    c.spawn().expect("the ott3r binary starts")
}

/// Writes `text` as `r.yaml` in a fresh temp dir.
pub fn recipe_dir(text: &str) -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("r.yaml");
    std::fs::write(&p, text).unwrap();
    (d, p)
}

/// Every file under `dir` (relative path -> bytes), for byte-identity checks.
pub fn tree(dir: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut std::collections::BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let e = e.unwrap();
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut out = Default::default();
    walk(dir, dir, &mut out);
    out
}

/// The entry of `stage` in a `run --json` report.
pub fn stage_report(report: &serde_json::Value, stage: &str) -> serde_json::Value {
    report["stages"]
        .as_array()
        .expect("run --json has `stages`")
        .iter()
        .find(|s| s["stage"] == stage)
        .unwrap_or_else(|| panic!("no stage `{stage}` in the report"))
        .clone()
}

/// `ott3r query r.yaml SQL --format csv` in `dir`, asserting success; its stdout.
pub fn query_csv(dir: &Path, sql: &str) -> String {
    ok(ott3r(dir, &["query", "r.yaml", sql, "--format", "csv"]))
}

/// The demo with small frames and one sample per teacher part, so a sharded teacher has many
/// parts to share out: `KEY=VALUE` overrides (without `--set`), `workdir` last.
pub fn small_teacher_sets(workdir: &str) -> Vec<String> {
    [
        "synthetic.frames=16",
        "synthetic.width=70",
        "synthetic.height=42",
        "sample.views=4",
        "teacher.samples_per_part=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("workdir={workdir}")])
    .collect()
}

/// Checks every committed output of the recipe's stages against the columns its kind declares
/// (`ott3r kinds KIND`, `docs/reference/`): what the reference says is what was written.
/// Returns the number of outputs checked.
pub fn assert_outputs_as_declared(recipe: &Path, sets: &[String]) -> usize {
    let registry = ott3r_stages::registry();
    let args = pipeline::cli::RecipeArgs {
        recipe: recipe.to_path_buf(),
        set: sets.to_vec(),
    };
    let plan = pipeline::cli::load(&args, &registry).expect("the recipe plans");
    let store = pipeline::store::Store::open(&plan.recipe.workdir).unwrap();
    let mut checked = 0;
    for st in &plan.stages {
        let Some(commit) = pipeline::dataset::read_commit(&store, &st.name).unwrap() else {
            continue;
        };
        for slot in st.kind.outputs() {
            let record = commit
                .outputs
                .get(slot.name)
                .unwrap_or_else(|| panic!("stage `{}` has no output `{}`", st.name, slot.name));
            let ds = pipeline::dataset::Dataset::new(&store, &st.name, slot.name, record.clone());
            for part in 0..ds.num_parts() {
                let t = ds.read_part(part).unwrap();
                let m = slot.columns.mismatches(&t.schema);
                assert!(
                    m.is_empty(),
                    "`{}.{}` part {part} differs from what kind `{}` declares: {}",
                    st.name,
                    slot.name,
                    st.kind.kind(),
                    m.join("; ")
                );
            }
            checked += 1;
        }
    }
    checked
}
