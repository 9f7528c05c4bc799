//! What the engine-facing commands do once their arguments are parsed: `run`, `status`,
//! `query`, `submit`, `clean`, `kinds`.

use std::collections::BTreeSet;
use std::path::Path;

use crate::error::{Error, Result};
use crate::executor::{Engine, RunOptions, StageStatus, State};
use crate::plan::Plan;
use crate::progress::Progress;
use crate::query;
use crate::stage::Registry;
use crate::store::Store;

pub(super) fn run(plan: &Plan, progress: Progress, opts: &RunOptions, json: bool) -> Result<()> {
    let engine = Engine::new(plan, progress)?;
    let report = engine.run(opts)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("report serializes")
        );
    } else if !opts.dry_run && opts.shard.is_none() {
        print_see(plan)?;
    }
    exit_without_drop(engine);
    Ok(())
}

pub(super) fn status(plan: &Plan, progress: Progress, verify: bool, json: bool) -> Result<()> {
    let engine = Engine::new(plan, progress)?;
    let st = engine.status(verify)?;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&st).expect("status serializes")
        );
    } else {
        print!("{}", status_table(&st));
    }
    exit_without_drop(engine);
    Ok(())
}

/// `status` as a table: stage, kind, state, detail.
fn status_table(st: &[StageStatus]) -> String {
    let w = st.iter().map(|s| s.stage.len()).max().unwrap_or(5).max(5);
    let wk = st.iter().map(|s| s.kind.len()).max().unwrap_or(4).max(4);
    let mut out = format!("{:w$}  {:wk$}  {:8}  detail\n", "stage", "kind", "state");
    for s in st {
        let mut detail = s.state.detail();
        if s.state == State::Fresh {
            let rows: Vec<String> = s
                .rows
                .iter()
                .map(|(o, n)| format!("{o}: {n} rows"))
                .collect();
            let plural = if s.parts == 1 { "" } else { "s" };
            detail = format!("{} part{plural}; {}", s.parts, rows.join(", "));
        }
        if let Some(n) = s.shards_running {
            let plural = if n == 1 { "" } else { "s" };
            detail = format!("{detail}, {n} shard{plural} running");
        }
        out.push_str(&format!(
            "{:w$}  {:wk$}  {:8}  {detail}\n",
            s.stage,
            s.kind,
            s.state.label()
        ));
    }
    out
}

pub(super) fn query(
    plan: &Plan,
    sql: &str,
    format: query::Format,
    out: Option<&Path>,
) -> Result<()> {
    let store = Store::open(&plan.recipe.workdir)?;
    let mut df = query::run_sql(plan, &store, sql)?;
    match out {
        Some(p) => {
            query::write_parquet(&mut df, p)?;
            tracing::info!("wrote {} rows to `{}`", df.height(), p.display());
        }
        None => {
            // Tables print whole up to 100 rows; use csv/json or --out for more.
            std::env::set_var("POLARS_FMT_MAX_ROWS", "100");
            std::env::set_var("POLARS_FMT_MAX_COLS", "50");
            std::env::set_var("POLARS_FMT_STR_LEN", "80");
            query::print(&mut df, format)?;
        }
    }
    Ok(())
}

pub(super) fn submit(
    plan: &Plan,
    progress: Progress,
    submission: &crate::submit::Submission,
) -> Result<()> {
    let engine = Engine::new(plan, progress)?;
    crate::submit::submit_slurm(plan, &engine, submission)?;
    exit_without_drop(engine);
    Ok(())
}

pub(super) fn list_kinds(registry: &Registry) {
    for k in registry.kinds() {
        println!("{} (version {})\n  {}", k.kind(), k.version(), k.doc());
        for s in k.inputs() {
            let req = if s.required { "required" } else { "optional" };
            println!("  input `{}` ({req}): {}", s.name, s.doc);
        }
    }
}

/// After a run: the files committed stages point the user to (their summary's `see` list,
/// names relative to the stage folder), one per line on stdout.
fn print_see(plan: &Plan) -> Result<()> {
    let store = Store::open(&plan.recipe.workdir)?;
    for st in &plan.stages {
        let Some(c) = crate::dataset::read_commit(&store, &st.name)? else {
            continue;
        };
        let Some(see) = c.summary.get("see").and_then(|v| v.as_array()) else {
            continue;
        };
        for rel in see.iter().filter_map(|v| v.as_str()) {
            println!(
                "{}: {}",
                st.name,
                store.display(&format!("{}/{rel}", st.name))
            );
        }
    }
    Ok(())
}

pub(super) fn clean(plan: &Plan, stages: &[String], dry_run: bool) -> Result<()> {
    let store = Store::open(&plan.recipe.workdir)?;
    let _lock = if dry_run {
        None
    } else {
        Some(crate::lock::Lock::acquire(&store, None)?)
    };
    let known: BTreeSet<&str> = plan.stages.iter().map(|s| s.name.as_str()).collect();
    let targets: Vec<String> = if stages.is_empty() {
        store
            .list_children("")?
            .into_iter()
            .filter(|n| !n.starts_with('_') && !known.contains(n.as_str()))
            .collect()
    } else {
        for s in stages {
            if !known.contains(s.as_str()) {
                return Err(Error::Usage(format!(
                    "unknown stage `{s}` (stages: {})",
                    known
                        .iter()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            }
        }
        stages.to_vec()
    };
    if targets.is_empty() {
        eprintln!("nothing to clean");
    }
    for t in targets {
        if dry_run {
            eprintln!("would remove `{}`", store.display(&t));
        } else {
            let n = store.delete_prefix(&t)?;
            eprintln!("removed `{}` ({n} files)", store.display(&t));
        }
    }
    Ok(())
}

/// Leaves `v` to the OS at exit instead of dropping it: a plan holds its stages' tables (a
/// teacher's manifest index of every image), and freeing them one allocation at a time cost
/// 0.4 s of a 2.6 s no-op rerun on a 667K-row manifest, for memory the process gives back
/// anyway. Called on the engine first, then on the plan it borrows.
pub(super) fn exit_without_drop<T>(v: T) {
    std::mem::forget(v);
}
