//! Every bad-recipe case gives a message naming the file, line:column and key.

use pipeline::plan::plan;
use pipeline::recipe::Recipe;
use pipeline::testkit;

fn error_of(text: &str, sets: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.yaml");
    std::fs::write(&p, text).unwrap();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let reg = testkit::registry();
    // Name the file as a user would have typed it, so snapshots do not hold temp paths.
    let text = std::fs::read_to_string(&p).unwrap();
    let r = Recipe::parse(&text, "bad.yaml", dir.path()).and_then(|mut r| {
        r.apply_overrides(&sets)?;
        Ok(r)
    });
    match r.and_then(|r| plan(r, &reg).map(|_| ())) {
        Ok(()) => panic!("recipe was accepted:\n{text}"),
        Err(e) => e
            .to_string()
            .replace(&dir.path().display().to_string(), "<dir>"),
    }
}

const HEAD: &str = "name: t\nworkdir: work\nstages:\n";

#[test]
fn malformed_yaml() {
    insta::assert_snapshot!(error_of("name: t\nworkdir: [unclosed\nstages:\n", &[]));
}

#[test]
fn unknown_top_level_key() {
    insta::assert_snapshot!(error_of("name: t\nworkdir: w\nstagse: {}\n", &[]));
}

#[test]
fn missing_workdir() {
    insta::assert_snapshot!(error_of(
        "name: t\nstages:\n  a: {kind: seq, with: {parts: 1, rows_per_part: 1}}\n",
        &[]
    ));
}

#[test]
fn unknown_kind() {
    insta::assert_snapshot!(error_of(&format!("{HEAD}  a:\n    kind: sqe\n"), &[]));
}

#[test]
fn unknown_param() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  teacher:\n    kind: seq\n    with:\n      parts: 2\n      rows_per_part: 3\n      wieghts: w.safetensors\n"),
        &[]
    ));
}

#[test]
fn missing_param() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: seq\n    with:\n      parts: 2\n"),
        &[]
    ));
}

#[test]
fn wrong_type() {
    insta::assert_snapshot!(error_of(
        &format!(
            "{HEAD}  a:\n    kind: seq\n    with:\n      parts: many\n      rows_per_part: 3\n"
        ),
        &[]
    ));
}

#[test]
fn invalid_value() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: seq\n    with:\n      parts: 0\n      rows_per_part: 3\n"),
        &[]
    ));
}

#[test]
fn unknown_input_slot() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: seq\n    with: {{parts: 1, rows_per_part: 1}}\n  b:\n    kind: sum\n    inputs:\n      rows: a\n      extra: a\n"),
        &[]
    ));
}

#[test]
fn missing_input() {
    insta::assert_snapshot!(error_of(&format!("{HEAD}  b:\n    kind: sum\n"), &[]));
}

#[test]
fn unknown_input_reference() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  b:\n    kind: sum\n    inputs: {{rows: gen}}\n"),
        &[]
    ));
}

#[test]
fn unknown_output() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: seq\n    with: {{parts: 1, rows_per_part: 1}}\n  b:\n    kind: sum\n    inputs: {{rows: a.nope}}\n"),
        &[]
    ));
}

#[test]
fn missing_input_file() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  b:\n    kind: sum\n    inputs: {{rows: ./missing.csv}}\n"),
        &[]
    ));
}

#[test]
fn duplicate_stage_names() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: seq\n    with: {{parts: 1, rows_per_part: 1}}\n  a:\n    kind: seq\n    with: {{parts: 2, rows_per_part: 1}}\n"),
        &[]
    ));
}

#[test]
fn cycle_names_the_stages_on_it() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: sum\n    inputs: {{rows: c}}\n  b:\n    kind: sum\n    inputs: {{rows: a}}\n  c:\n    kind: sum\n    inputs: {{rows: b}}\n"),
        &[]
    ));
}

#[test]
fn set_unknown_stage_and_bad_value() {
    let ok = format!("{HEAD}  a:\n    kind: seq\n    with: {{parts: 1, rows_per_part: 1}}\n");
    insta::assert_snapshot!("set_unknown_stage", error_of(&ok, &["b.parts=2"]));
    insta::assert_snapshot!("set_wrong_type", error_of(&ok, &["a.parts=lots"]));
    insta::assert_snapshot!("set_no_equals", error_of(&ok, &["a.parts"]));
}

#[test]
fn several_errors_are_reported_together() {
    insta::assert_snapshot!(error_of(
        &format!("{HEAD}  a:\n    kind: nope\n  b:\n    kind: seq\n    with: {{parts: 1, rows_per_part: 1, extra: 1}}\n"),
        &[]
    ));
}
