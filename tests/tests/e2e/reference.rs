//! The committed reference pages (`docs/reference/`) are what `ott3r docs reference` writes
//! from the code now, file for file, and every relative link in them leads to a file.

use std::collections::BTreeSet;

use crate::common;

use common::*;
use pipeline::reference::REGENERATE;

#[test]
fn committed_reference_is_what_the_code_generates() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("reference");
    ok(ott3r(
        d.path(),
        &["docs", "reference", out.to_str().unwrap()],
    ));
    let generated = tree(&out);
    let committed_dir = repo_root().join("docs/reference");
    assert!(
        committed_dir.is_dir(),
        "docs/reference is missing: run `{REGENERATE}`"
    );
    let committed = tree(&committed_dir);
    assert!(generated.contains_key("kinds.md") && generated.contains_key("cli.md"));
    let names: BTreeSet<&String> = generated.keys().chain(committed.keys()).collect();
    let mut problems = Vec::new();
    for n in names {
        match (generated.get(n), committed.get(n)) {
            (Some(g), Some(c)) if g == c => {}
            (Some(_), Some(_)) => problems.push(format!("docs/reference/{n} differs")),
            (Some(_), None) => problems.push(format!("docs/reference/{n} is missing")),
            (None, _) => problems.push(format!("docs/reference/{n} is not generated any more")),
        }
    }
    assert!(
        problems.is_empty(),
        "the committed reference is out of date ({}): run `{REGENERATE}`",
        problems.join("; ")
    );
}

/// Targets of the Markdown links `[text](target)` in `md`.
fn link_targets(md: &str) -> Vec<&str> {
    md.match_indices("](")
        .filter_map(|(i, _)| {
            let rest = &md[i + 2..];
            rest.find(')').map(|end| &rest[..end])
        })
        .collect()
}

/// The links of the pages under `dir` (relative to the repository), each with its page:
/// `(page, target)`.
fn links_under(dir: &str) -> Vec<(std::path::PathBuf, String)> {
    let root = repo_root().join(dir);
    let mut out = Vec::new();
    for (rel, bytes) in tree(&root) {
        if !rel.ends_with(".md") {
            continue;
        }
        let md = String::from_utf8(bytes).unwrap();
        for target in link_targets(&md) {
            out.push((root.join(&rel), target.to_string()));
        }
    }
    out
}

/// Every link of the reference, and of the hand-written notes in `schemas/` that point into
/// it, is relative and leads to a file.
#[test]
fn every_link_of_the_reference_and_its_notes_leads_to_a_file() {
    let reference = links_under("docs/reference");
    let notes = links_under("schemas");
    // Every kind page from the index, the notes from the pages, and back.
    assert!(reference.len() > 20, "{} links", reference.len());
    assert!(
        notes
            .iter()
            .any(|(_, t)| t.contains("docs/reference/kinds/")),
        "{notes:?}"
    );
    for (page, target) in reference.iter().chain(&notes) {
        let at = page.strip_prefix(repo_root()).unwrap().display();
        assert!(
            !target.contains("://") && !target.starts_with('/'),
            "{at}: `{target}` is not a relative link"
        );
        let file = target.split('#').next().unwrap();
        if file.is_empty() {
            continue;
        }
        let dest = page.parent().unwrap().join(file);
        assert!(dest.exists(), "{at}: `{target}` leads to no file");
    }
}

#[test]
fn link_targets_are_read_from_markdown() {
    assert_eq!(
        link_targets("see [a](kinds/a.md) and [`b`](../../x.md#y)."),
        ["kinds/a.md", "../../x.md#y"]
    );
    assert!(link_targets("no links (here)").is_empty());
}
