//! Every recipe in `recipes/` is valid: each top-level `*.yaml` (listed when the test runs, so
//! a new recipe is covered without editing this file) parses and plans against the `ott3r`
//! registry: YAML shape and names, known kinds, every param type-checked and value-checked by
//! its kind (`deny_unknown_fields`, ranges, combinations such as `model: pi3` without
//! `weights`), input slots known and required ones present, each input wired to an existing
//! stage output, and no cycle. The domain recipes must also be commented line by line.
//!
//! The recipes name the user's own files (a manifest CSV, pi3's weights, the 7-Scenes folder),
//! which a checkout does not have. What needs them:
//! - a path input (`manifest: ../data/...csv`) is checked for existence by the plan itself, so
//!   the test points each missing one at a stand-in file before planning (and lists it);
//! - files named by params (`weights`, `root`) are read only when fingerprinting or running,
//!   so the test plans and stops there: it never opens a store, fingerprints or runs.
//!
//! That is why the test calls the library (`Recipe::parse` + `plan`) instead of
//! `ott3r run R --dry-run` / `ott3r dag R`: the CLI would stop at the missing CSV (and a dry
//! run fingerprints, which reads the weights).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use pipeline::plan::plan;
use pipeline::recipe::{InputSource, Recipe};

use crate::common::repo_root;

/// Tutorial recipes, explained in docs/guide/recipe.md and docs/howto/command-stages.md rather
/// than line by line; every other recipe
/// must pass the comment check.
const COMMENT_EXEMPT: &[&str] = &["demo.yaml", "command-example.yaml"];

/// Share of the `stages:` section's lines that must be commented.
const MIN_COMMENTED: f64 = 0.8;

/// The recipes the issue asks for; the glob must find them.
const DOMAIN_RECIPES: &[&str] = &["pi3-labels.yaml", "7scenes-domain.yaml", "general.yaml"];

fn recipe_files() -> Vec<PathBuf> {
    let dir = repo_root().join("recipes");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("`{}`: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.is_file() && matches!(p.extension().and_then(|e| e.to_str()), Some("yaml" | "yml"))
        })
        .collect();
    v.sort();
    v
}

/// What validation found besides errors.
#[derive(Debug)]
struct Checked {
    name: String,
    workdir: String,
    /// Stage name -> kind, in execution order.
    stages: Vec<(String, String)>,
    /// Path inputs that do not exist here (`stage.slot: path`), replaced by a stand-in.
    stand_ins: Vec<String>,
    /// Files the params name (`stage.label: path`), not opened by the check.
    external: Vec<String>,
}

/// Parses `path` as the CLI does (file name in messages, paths relative to its folder).
fn parse(path: &Path) -> Result<Recipe, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("`{}`: {e}", path.display()))?;
    let file = path.file_name().unwrap().to_string_lossy().into_owned();
    let dir = std::fs::canonicalize(path.parent().unwrap()).unwrap();
    Recipe::parse(&text, &file, &dir).map_err(|e| e.to_string())
}

/// Plans `r` against the ott3r registry, with missing path inputs pointed at a stand-in.
fn check(mut r: Recipe) -> Result<Checked, String> {
    let tmp = tempfile::tempdir().unwrap();
    let stand_in = tmp.path().join("stand-in.csv");
    std::fs::write(&stand_in, "image,scene,dataset\n").unwrap();
    let mut stand_ins = Vec::new();
    for (name, st) in r.stages.iter_mut() {
        for (slot, input) in st.inputs.iter_mut() {
            if let InputSource::Path { written, resolved } = &mut input.source {
                if !resolved.exists() {
                    stand_ins.push(format!("{name}.{slot}: {written}"));
                    *resolved = stand_in.clone();
                }
            }
        }
    }
    let (name, workdir) = (r.name.clone(), r.workdir.clone());
    let registry = ott3r_stages::registry();
    let p = plan(r, &registry).map_err(|e| e.to_string())?;
    let stages = p
        .stages
        .iter()
        .map(|s| (s.name.clone(), s.kind.kind().to_string()))
        .collect();
    let external = p
        .stages
        .iter()
        .flat_map(|s| {
            s.stage
                .external_files()
                .into_iter()
                .map(move |f| format!("{}.{}: {}", s.name, f.label, f.path))
        })
        .collect();
    Ok(Checked {
        name,
        workdir,
        stages,
        stand_ins,
        external,
    })
}

fn validate(path: &Path) -> Result<Checked, String> {
    check(parse(path)?)
}

/// (commented, total) over the lines of the `stages:` section that hold YAML (not blank, not
/// comment-only): a line counts as commented when it ends in a ` # ...` comment or sits right
/// below a comment line (a comment block explaining what follows).
fn comment_coverage(text: &str) -> (usize, usize) {
    let mut lines = text.lines().skip_while(|l| !l.starts_with("stages:"));
    lines.next();
    let (mut commented, mut total, mut after_comment) = (0, 0, false);
    for l in lines {
        let t = l.trim();
        if t.is_empty() {
            after_comment = false;
        } else if t.starts_with('#') {
            after_comment = true;
        } else {
            total += 1;
            if after_comment || t.contains(" #") {
                commented += 1;
            }
            after_comment = false;
        }
    }
    (commented, total)
}

#[test]
fn every_recipe_plans_against_the_registry() {
    let files = recipe_files();
    let names: Vec<String> = files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for want in DOMAIN_RECIPES {
        assert!(
            names.iter().any(|n| n == want),
            "recipes/{want} is missing (found {names:?})"
        );
    }
    let mut failures = Vec::new();
    let mut workdirs: BTreeMap<String, String> = BTreeMap::new();
    for (path, file) in files.iter().zip(&names) {
        match validate(path) {
            Ok(c) => {
                eprintln!(
                    "{file}: `{}`, {} stages ({}); stand-ins for {:?}; user files {:?}",
                    c.name,
                    c.stages.len(),
                    c.stages
                        .iter()
                        .map(|(s, k)| format!("{s}:{k}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    c.stand_ins,
                    c.external
                );
                assert!(!c.stages.is_empty(), "{file}: no stages");
                // Two recipes on one workdir would share locks, and `ott3r clean` of one would
                // delete the other's stages.
                if let Some(other) = workdirs.insert(c.workdir.clone(), file.clone()) {
                    failures.push(format!(
                        "{file} and {other} share the workdir `{}`",
                        c.workdir
                    ));
                }
            }
            Err(e) => failures.push(format!("{file}:\n{e}")),
        }
    }
    assert!(
        failures.is_empty(),
        "invalid recipes:\n{}",
        failures.join("\n\n")
    );
}

#[test]
fn the_domain_recipes_plan_the_stages_the_issue_names() {
    let kinds = |f: &str| -> Vec<String> {
        validate(&repo_root().join("recipes").join(f))
            .unwrap_or_else(|e| panic!("{f}: {e}"))
            .stages
            .into_iter()
            .map(|(_, k)| k)
            .collect()
    };
    let has_chain = |f: &str, chain: &[&str]| {
        let k = kinds(f);
        // The kinds appear in this order (execution order respects the data flow).
        let mut it = k.iter();
        for want in chain {
            assert!(
                it.any(|x| x == want),
                "{f}: no `{want}` stage after the previous ones of {chain:?} (kinds: {k:?})"
            );
        }
    };
    has_chain(
        "pi3-labels.yaml",
        &[
            "ingest", "distill", "sample", "teacher", "filter", "quantize",
        ],
    );
    has_chain(
        "7scenes-domain.yaml",
        &[
            "dataset", "sample", "teacher", "filter", "quantize", "train", "teacher", "filter",
            "quantize", "eval",
        ],
    );
    has_chain(
        "general.yaml",
        &["ingest", "sample", "teacher", "filter", "quantize", "train"],
    );
    let seven = validate(&repo_root().join("recipes/7scenes-domain.yaml")).unwrap();
    assert_eq!(
        seven.stages.iter().filter(|(_, k)| k == "eval").count(),
        2,
        "the student and the pi3 reference are both evaluated"
    );
}

#[test]
fn the_same_validation_rejects_broken_recipes() {
    // A recipe file with one misspelt param fails, naming file, line, stage and param; the
    // same file spelt correctly passes.
    let good = "name: t\nworkdir: work\nstages:\n  ingest:\n    kind: ingest\n    inputs: {manifest: ./no/such.csv}\n  sample:\n    kind: sample\n    inputs: {manifest: ingest}\n    with:\n      views: 4\n      hard_ratio: 0.5\n";
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("r.yaml");
    std::fs::write(&p, good).unwrap();
    validate(&p).unwrap_or_else(|e| panic!("the well-formed twin must pass: {e}"));
    std::fs::write(&p, good.replace("hard_ratio", "hard_ration")).unwrap();
    let e = validate(&p).expect_err("an unknown param must be rejected");
    assert!(
        e.contains("r.yaml:12:7: stage `sample`: unknown param `hard_ration`"),
        "{e}"
    );

    // Every stage of every recipe: an extra param is rejected by its kind.
    for path in recipe_files() {
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        let r = parse(&path).unwrap_or_else(|e| panic!("{e}"));
        for name in r.stages.keys() {
            let mut bad = r.clone();
            bad.stages[name]
                .params
                .insert("no_such_param".into(), serde_json::json!(1));
            let e = check(bad)
                .err()
                .unwrap_or_else(|| panic!("{file}: stage `{name}` accepted an unknown param"));
            assert!(
                e.contains(&format!("stage `{name}`: unknown param `no_such_param`")),
                "{file}: {e}"
            );
        }
        // A wire to an output that does not exist, and a wire to a stage that does not.
        if let Some((name, slot)) = r.stages.iter().find_map(|(n, s)| {
            s.inputs
                .iter()
                .find(|(_, i)| matches!(i.source, InputSource::Stage { .. }))
                .map(|(slot, _)| (n.clone(), slot.clone()))
        }) {
            let mut bad = r.clone();
            let src = &mut bad.stages[&name].inputs[&slot].source;
            let InputSource::Stage { output, .. } = src else {
                unreachable!()
            };
            *output = Some("no_such_output".into());
            let e = check(bad)
                .err()
                .unwrap_or_else(|| panic!("{file}: a wire to a missing output was accepted"));
            assert!(e.contains("has no output `no_such_output`"), "{file}: {e}");
        }
        // An unknown kind.
        let mut bad = r.clone();
        let first = bad.stages.keys().next().unwrap().clone();
        bad.stages[&first].kind = "no_such_kind".into();
        let e = check(bad)
            .err()
            .unwrap_or_else(|| panic!("{file}: an unknown kind was accepted"));
        assert!(e.contains("unknown kind `no_such_kind`"), "{file}: {e}");
    }
}

#[test]
fn domain_recipes_are_commented_line_by_line() {
    let mut failures = Vec::new();
    for path in recipe_files() {
        let file = path.file_name().unwrap().to_string_lossy().into_owned();
        if COMMENT_EXEMPT.contains(&file.as_str()) {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let (commented, total) = comment_coverage(&text);
        let share = commented as f64 / total.max(1) as f64;
        eprintln!(
            "{file}: {commented} of {total} lines of `stages:` commented ({:.0}%)",
            share * 100.0
        );
        if total == 0 || share < MIN_COMMENTED {
            failures.push(format!(
                "{file}: {commented} of {total} lines commented, need {:.0}%",
                MIN_COMMENTED * 100.0
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    // The check itself sees the difference.
    let bare = "name: t\nstages:\n  a:\n    kind: x\n    with:\n      v: 1\n";
    assert_eq!(comment_coverage(bare), (0, 4));
    let commented = "name: t\nstages:\n  # stage a\n  a:\n    kind: x   # why\n    with:     # why\n      v: 1    # why\n";
    assert_eq!(comment_coverage(commented), (4, 4));
}
