//! `ott3r docs reference DIR`: the reference as Markdown pages, generated from the code so it
//! cannot drift from it. From the registry, the same facts `ott3r kinds KIND` prints (the
//! params schema, the static output slots and their column meanings); from clap's command
//! tree, every subcommand's long help. The committed copy is `docs/reference/`, and an
//! end-to-end test regenerates it and compares.
//!
//! Pages: `kinds.md` (one line per kind), `kinds/<kind>.md`, `cli.md`, `tables.md` (every
//! output table, the layouts several outputs share, and the engine's own files). Deterministic:
//! kinds sorted by name, no dates, help at a fixed width.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};
use crate::kind_doc::{self, ColumnRow};
use crate::stage::{Columns, Registry, StageKind, TableDoc};

/// Help text width: fixed, so the pages do not depend on the terminal that made them.
const HELP_WIDTH: usize = 100;

/// The repository root as seen from the reference folder. The pages are meant to be
/// committed in `docs/reference/`; links to hand-written notes (`schemas/...`) are relative
/// to there.
const ROOT_FROM_DIR: &str = "../..";

/// The command that regenerates the committed pages.
pub const REGENERATE: &str = "cargo run -p ott3r -- docs reference docs/reference";

/// The hand-written description of the engine's own files (`_stage.json`, part records).
const STAGE_COMMIT_NOTES: &str = "schemas/stage-commit.md";

fn banner() -> String {
    format!("<!-- Generated from the code by `{REGENERATE}`: edit the code, not this file. -->\n")
}

/// Every page: path relative to the reference folder -> Markdown. Refuses a kind whose
/// output docs are incomplete (a column without a meaning), naming it.
pub fn pages(registry: &Registry, cli: &clap::Command) -> Result<BTreeMap<String, String>> {
    let mut problems = Vec::new();
    for k in registry.kinds() {
        for o in k.outputs() {
            for t in o.tables() {
                for p in t.problems() {
                    problems.push(format!("kind `{}`, output `{}`: {p}", k.kind(), o.name));
                }
            }
        }
    }
    if !problems.is_empty() {
        return Err(Error::Usage(format!(
            "the output docs are incomplete:\n  {}",
            problems.join("\n  ")
        )));
    }
    let mut out = BTreeMap::new();
    out.insert("kinds.md".to_string(), kinds_index(registry));
    for k in registry.kinds() {
        out.insert(format!("kinds/{}.md", k.kind()), kind_page(k));
    }
    out.insert("cli.md".to_string(), cli_page(cli));
    out.insert("tables.md".to_string(), tables_page(registry));
    Ok(out)
}

/// Writes `pages` under `dir` and removes kind pages no longer generated (a kind that was
/// removed), so that the folder is exactly the generated set. Returns the number written.
pub fn write(dir: &Path, pages: &BTreeMap<String, String>) -> Result<usize> {
    let kinds = dir.join("kinds");
    std::fs::create_dir_all(&kinds)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", kinds.display()), e))?;
    let listing = std::fs::read_dir(&kinds)
        .map_err(|e| Error::io_from(format!("cannot list `{}`", kinds.display()), e))?;
    for entry in listing {
        let entry =
            entry.map_err(|e| Error::io_from(format!("cannot list `{}`", kinds.display()), e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.ends_with(".md") && !pages.contains_key(&format!("kinds/{name}")) {
            std::fs::remove_file(entry.path()).map_err(|e| {
                Error::io_from(format!("cannot remove `{}`", entry.path().display()), e)
            })?;
        }
    }
    for (rel, text) in pages {
        let p = dir.join(rel);
        std::fs::write(&p, text)
            .map_err(|e| Error::io_from(format!("cannot write `{}`", p.display()), e))?;
    }
    Ok(pages.len())
}

/// Text for a Markdown table cell: one line, `|` escaped.
fn cell(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
}

fn code_list(names: &[String]) -> String {
    names
        .iter()
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn kinds_index(registry: &Registry) -> String {
    let mut s = format!(
        "# Stage kinds\n\n{}\nEvery kind a recipe can name (`kind:`), with its inputs, params and output \
         tables on its own page. The same facts in the terminal: `ott3r kinds KIND`.\n\n",
        banner()
    );
    for k in registry.kinds() {
        s.push_str(&format!(
            "- [`{0}`](kinds/{0}.md): {1}\n",
            k.kind(),
            cell(k.doc())
        ));
    }
    s
}

fn kind_page(k: &dyn StageKind) -> String {
    let mut s = format!(
        "# `{}`\n\n{}\n{}\n\nVersion {} (part of the fingerprint: a new version makes committed \
         outputs stale). {}\n",
        k.kind(),
        banner(),
        k.doc(),
        k.version(),
        if k.uses_seed() {
            "Uses the recipe `seed`."
        } else {
            "Uses no seed."
        }
    );
    s.push_str("\n## Inputs\n\n");
    if k.inputs().is_empty() {
        s.push_str("None.\n");
    } else {
        s.push_str("| slot | required | meaning |\n|---|---|---|\n");
        for i in k.inputs() {
            let name = if i.name == "*" {
                "any name".to_string()
            } else {
                format!("`{}`", i.name)
            };
            let req = if i.required { "yes" } else { "no" };
            s.push_str(&format!("| {name} | {req} | {} |\n", cell(i.doc)));
        }
    }
    s.push_str("\n## Params (`with:`)\n\n");
    let params = kind_doc::params(k);
    if params.is_empty() {
        s.push_str("None.\n");
    } else {
        s.push_str("| param | type | default | meaning |\n|---|---|---|---|\n");
        for p in &params {
            let default = match (&p.default, p.required) {
                (Some(d), _) => format!("`{}`", d.replace('|', "\\|")),
                (None, true) => "required".to_string(),
                (None, false) => String::new(),
            };
            let applies = if p.applies.is_empty() {
                String::new()
            } else {
                format!(
                    "(with {}) ",
                    p.applies
                        .iter()
                        .map(|a| format!("`{a}`"))
                        .collect::<Vec<_>>()
                        .join(" or ")
                )
            };
            s.push_str(&format!(
                "| `{}` | {} | {default} | {applies}{} |\n",
                p.name,
                cell(&p.ty),
                cell(&p.doc.join(" "))
            ));
        }
    }
    s.push_str("\n## Outputs\n\nThe first is the stage's default output (`inputs: {x: stage}`).\n");
    let notes_root = format!("../{ROOT_FROM_DIR}");
    for o in k.outputs() {
        s.push_str(&format!("\n### `{}`\n\n{}\n", o.name, o.doc));
        match &o.columns {
            Columns::Fixed(t) => s.push_str(&columns_md(t, &notes_root)),
            Columns::Open(t, more) => {
                s.push_str(&columns_md(t, &notes_root));
                s.push_str(&format!("\nMore columns: {more}.\n"));
            }
            Columns::Varies(text, cases) => {
                s.push_str(&format!("\nColumns: {text}.\n"));
                for (when, t) in cases.iter() {
                    s.push_str(&format!("\nColumns {when}:\n"));
                    s.push_str(&columns_md(t, &notes_root));
                }
            }
        }
    }
    s
}

/// A columns table, then the link to the table's notes; `root` is the repository root
/// relative to the page.
fn columns_md(t: &TableDoc, root: &str) -> String {
    let mut s = String::from("\n| column | Arrow type | nullable | meaning |\n|---|---|---|---|\n");
    for ColumnRow {
        names,
        ty,
        nullable,
        meaning,
    } in kind_doc::column_rows(t)
    {
        let null = if nullable { "yes" } else { "no" };
        s.push_str(&format!(
            "| {} | `{ty}` | {null} | {} |\n",
            code_list(&names),
            cell(meaning)
        ));
    }
    if let Some(n) = t.notes {
        s.push_str(&format!("\nMore on this table: [`{n}`]({root}/{n}).\n"));
    }
    s
}

fn cli_page(cli: &clap::Command) -> String {
    let mut cmd = cli.clone().term_width(HELP_WIDTH);
    // Builds the whole tree: subcommands get their full names (`ott3r submit slurm`) and the
    // width, as `ott3r SUB --help` shows them.
    cmd.build();
    let mut s = format!(
        "# Command line\n\n{}\nEvery command's `--help`. Global options (`-q`, `-v`, \
         `--no-progress`) work with every command.\n",
        banner()
    );
    help_md(&cmd, &mut s);
    s
}

fn help_md(cmd: &clap::Command, s: &mut String) {
    let name = cmd.get_bin_name().unwrap_or(cmd.get_name());
    let help = cmd.clone().render_long_help().to_string();
    let help: Vec<&str> = help.lines().map(str::trim_end).collect();
    s.push_str(&format!(
        "\n## `{name}`\n\n```text\n{}\n```\n",
        help.join("\n").trim_end()
    ));
    // clap's own `help` subcommand repeats what every page shows.
    for sub in cmd.get_subcommands().filter(|c| c.get_name() != "help") {
        help_md(sub, s);
    }
}

fn tables_page(registry: &Registry) -> String {
    let mut s = format!(
        "# Tables\n\n{}\nEvery output of every kind is a Parquet dataset \
         (`<workdir>/<stage>/<output>/part-*.parquet`); its columns are on the kind's page. \
         The files the engine writes beside them (the stage commit `_stage.json`, part records, \
         locks, the file-hash cache) are described by hand in [`{STAGE_COMMIT_NOTES}`]({ROOT_FROM_DIR}/{STAGE_COMMIT_NOTES}).\n",
        banner()
    );
    s.push_str("\n## Outputs\n\n| output | columns | a row is |\n|---|---|---|\n");
    // Layout -> outputs with it, for the shared-layout section (keyed by the schema's text:
    // equal schemas are the same layout).
    let mut layouts: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for k in registry.kinds() {
        for o in k.outputs() {
            let link = format!("[`{0}.{1}`](kinds/{0}.md)", k.kind(), o.name);
            let columns = match &o.columns {
                Columns::Fixed(t) => format!("{} fixed", (t.schema)().fields().len()),
                Columns::Open(t, _) => format!(
                    "{} fixed, more from the params or data",
                    (t.schema)().fields().len()
                ),
                Columns::Varies(..) => "from the params".to_string(),
            };
            s.push_str(&format!("| {link} | {columns} | {} |\n", cell(o.doc)));
            if let Columns::Fixed(t) = &o.columns {
                layouts
                    .entry(format!("{:?}", (t.schema)()))
                    .or_default()
                    .push(link);
            }
        }
    }
    let shared: Vec<&Vec<String>> = layouts.values().filter(|v| v.len() > 1).collect();
    if !shared.is_empty() {
        s.push_str(
            "\n## Shared layouts\n\nThese outputs have exactly the same columns (one table \
             layout written by several kinds), so a kind that reads one reads the others:\n\n",
        );
        let mut lines: Vec<String> = shared
            .iter()
            .map(|v| format!("- {}", v.join(", ")))
            .collect();
        lines.sort();
        s.push_str(&lines.join("\n"));
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_one_line_with_pipes_escaped() {
        assert_eq!(cell("a |\n  b"), "a \\| b");
    }

    /// The command kind's page has its params, its `out` output and the `dir` table; the
    /// index links every kind's page, and every page is generated.
    #[test]
    fn pages_cover_every_kind_and_link_them() {
        let r = crate::testkit::registry();
        let cli = clap::Command::new("ott3r").subcommand(clap::Command::new("run"));
        let p = pages(&r, &cli).unwrap();
        let names: Vec<&str> = p.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            [
                "cli.md",
                "kinds.md",
                "kinds/command.md",
                "kinds/seq.md",
                "kinds/sum.md",
                "tables.md"
            ]
        );
        for k in ["command", "seq", "sum"] {
            assert!(p["kinds.md"].contains(&format!("](kinds/{k}.md)")));
        }
        let c = &p["kinds/command.md"];
        assert!(c.contains("| `argv` | array of string | required |"), "{c}");
        assert!(c.contains("| `parts` | integer | `1` |"), "{c}");
        assert!(c.contains("### `out`"), "{c}");
        assert!(c.contains("Columns with `output: dir`:"), "{c}");
        assert!(
            c.contains("| `blake3` | `Utf8` | no | its content hash (hex) |"),
            "{c}"
        );
        assert!(p["cli.md"].contains("## `ott3r run`"), "{}", p["cli.md"]);
        assert!(p["tables.md"].contains("[`seq.rows`](kinds/seq.md)"));
    }

    #[test]
    fn an_undocumented_column_is_refused_by_name() {
        use crate::stage::{
            InputSlot, OutputDecl, OutputSlot, ParamError, Stage, StageContext, StageResult,
            TypedStage,
        };
        use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
        fn two() -> SchemaRef {
            std::sync::Arc::new(Schema::new(vec![
                Field::new("a", DataType::Utf8, false),
                Field::new("b", DataType::Utf8, false),
            ]))
        }
        struct Half;
        impl TypedStage for Half {
            const KIND: &'static str = "half";
            const VERSION: u32 = 1;
            const DOC: &'static str = "Documents one of its two columns.";
            const INPUTS: &'static [InputSlot] = &[];
            const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
                name: "t",
                doc: "rows",
                columns: Columns::Fixed(TableDoc {
                    schema: two,
                    columns: &[&[(&["a"], "the first")]],
                    notes: None,
                }),
            }];
            type Params = serde_json::Map<String, serde_json::Value>;
            fn new(_: Self::Params) -> std::result::Result<Self, ParamError> {
                Ok(Half)
            }
        }
        impl Stage for Half {
            fn outputs(&self) -> Vec<OutputDecl> {
                OutputDecl::from_slots(Self::OUTPUTS)
            }
            fn plan(&self, _: &StageContext) -> StageResult<usize> {
                Ok(1)
            }
            fn run_part(
                &self,
                _: &StageContext,
                _: usize,
                _: usize,
            ) -> StageResult<crate::stage::PartOutput> {
                Ok(Default::default())
            }
        }
        let mut r = Registry::default();
        r.register::<Half>();
        let e = pages(&r, &clap::Command::new("ott3r"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("kind `half`, output `t`: column `b` has no meaning"),
            "{e}"
        );
    }
}
