//! The command line: `run`, `status`, `dag`, `query`, `clean`, `submit`, plus `kinds`,
//! `schema` and `docs`. Stdout carries data (tables, JSON, DOT); logs and progress go to
//! stderr. Exit code 2 on any error, 75 when SIGTERM stopped a run between parts.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, CommandFactory, Parser, Subcommand};

use crate::error::{Error, Result};
use crate::executor::{Engine, RunOptions, State};
use crate::plan::{plan, Plan, Wire};
use crate::progress::{init_logging, Progress};
use crate::query;
use crate::recipe::Recipe;
use crate::stage::Registry;
use crate::store::Store;

#[derive(Parser)]
#[command(
    name = "ott3r",
    bin_name = "ott3r",
    version,
    about = "OTT3R: dense 3D supervision from unposed images, as a resumable Parquet DAG"
)]
struct Cli<E: Subcommand> {
    /// Only warnings and errors on stderr.
    #[arg(short, long, global = true)]
    quiet: bool,
    /// More logging (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// No progress bars.
    #[arg(long, global = true)]
    no_progress: bool,
    #[command(subcommand)]
    cmd: Cmd<E>,
}

/// A recipe and its overrides, for commands that read one (also for the binary's own
/// subcommands, see [`main_with`]).
#[derive(Args, Debug, Clone)]
pub struct RecipeArgs {
    /// The recipe file.
    pub recipe: PathBuf,
    /// Override a param: `stage.param=value` (YAML value), or `workdir=...` / `seed=...`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

#[derive(Subcommand)]
enum Cmd<E: Subcommand> {
    /// Run the recipe: every stage that is not fresh, in dependency order.
    Run {
        #[command(flatten)]
        r: RecipeArgs,
        /// Run only this stage (repeatable); its inputs must be committed.
        #[arg(long, value_name = "STAGE")]
        only: Vec<String>,
        /// Run this stage and everything downstream of it (repeatable).
        #[arg(long, value_name = "STAGE")]
        from: Vec<String>,
        /// Recompute the selected stages even when fresh.
        #[arg(long)]
        force: bool,
        /// Only parts with index mod n = i (e.g. `--shard 3/16`); the stage is committed by a
        /// later unsharded run once every part exists.
        #[arg(long, value_name = "I/N", value_parser = parse_shard)]
        shard: Option<(usize, usize)>,
        /// Print what would run and why; change nothing.
        #[arg(long)]
        dry_run: bool,
        /// Check the content hash of every committed file (slower: reads everything).
        #[arg(long)]
        verify: bool,
        /// Print the run report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Per stage: fresh, stale (and why), partial (k of n parts), missing or pending.
    Status {
        #[command(flatten)]
        r: RecipeArgs,
        /// Check the content hash of every committed file.
        #[arg(long)]
        verify: bool,
        /// JSON on stdout instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The stage graph as a text tree, or graphviz with `--dot`.
    Dag {
        #[command(flatten)]
        r: RecipeArgs,
        #[arg(long)]
        dot: bool,
    },
    /// SQL over committed datasets: tables `<stage>` and `"<stage>.<output>"`.
    Query {
        #[command(flatten)]
        r: RecipeArgs,
        /// The SQL statement.
        sql: String,
        #[arg(long, value_enum, default_value = "table")]
        format: query::Format,
        /// Write the result to this Parquet file instead of printing it.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
    /// Delete stage folders no longer in the recipe, or the named stages' folders.
    Clean {
        #[command(flatten)]
        r: RecipeArgs,
        /// Delete this stage's outputs (repeatable).
        #[arg(long, value_name = "STAGE")]
        stage: Vec<String>,
        /// Say what would be deleted.
        #[arg(long)]
        dry_run: bool,
    },
    /// Submit one stage to a cluster scheduler as shards plus a commit job.
    #[command(subcommand)]
    Submit(Submit),
    /// The registered stage kinds; with a KIND, its inputs, every param (type, default,
    /// meaning) and every output with its columns.
    Kinds {
        /// One kind to describe in full.
        kind: Option<String>,
    },
    /// Print the recipe JSON Schema (the content of `schemas/recipe.schema.json`).
    Schema,
    /// Generated documentation.
    #[command(subcommand)]
    Docs(Docs),
    /// The binary's own commands.
    #[command(flatten)]
    Ext(E),
}

#[derive(Subcommand, Debug, Clone)]
enum Submit {
    /// A SLURM job array (one shard per task) and a commit job after it:
    /// `ott3r submit slurm R --stage teacher --shards 16 -- -c 8 --gres=gpu:1`.
    Slurm {
        #[command(flatten)]
        r: RecipeArgs,
        /// The stage to shard (its inputs must be committed).
        #[arg(long)]
        stage: String,
        /// Number of shards (array tasks).
        #[arg(long)]
        shards: usize,
        /// The commit job runs only the stage, not the rest of the recipe.
        #[arg(long)]
        commit_only: bool,
        /// Print the two sbatch commands instead of submitting.
        #[arg(long)]
        dry_run: bool,
        /// sbatch arguments for both jobs (after `--`): `-c`, `--gres`, `--partition`, ...
        #[arg(last = true, value_name = "SBATCH_ARGS")]
        sbatch_args: Vec<String>,
    },
}

#[derive(Subcommand, Debug, Clone)]
enum Docs {
    /// Write the reference as Markdown into DIR: `kinds.md`, `kinds/<kind>.md` (inputs,
    /// params, outputs and their columns), `cli.md` (every command's help), `tables.md`. The
    /// committed copy is `docs/reference/`: `ott3r docs reference docs/reference`.
    Reference {
        /// The folder to write (created if missing; its `kinds/` holds only generated pages).
        dir: PathBuf,
    },
}

/// No extra commands.
#[derive(Subcommand, Debug, Clone)]
pub enum NoExtra {}

/// Why a `--shard` value is refused (clap prints it after the value).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
enum ShardError {
    #[error("`{0}`: expected i/n, e.g. 0/4")]
    Form(String),
    #[error("`{value}`: `{part}` is not a number")]
    NotANumber { value: String, part: String },
    #[error("`{0}`: need 0 <= i < n")]
    OutOfRange(String),
}

fn parse_shard(s: &str) -> std::result::Result<(usize, usize), ShardError> {
    let (i, n) = s
        .split_once('/')
        .ok_or_else(|| ShardError::Form(s.to_string()))?;
    let number = |part: &str| {
        part.trim()
            .parse::<usize>()
            .map_err(|_| ShardError::NotANumber {
                value: s.to_string(),
                part: part.to_string(),
            })
    };
    let (i, n) = (number(i)?, number(n)?);
    if n == 0 || i >= n {
        return Err(ShardError::OutOfRange(s.to_string()));
    }
    Ok((i, n))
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

/// Loads and validates the recipe `r` names against `registry`.
pub fn load<'r>(r: &RecipeArgs, registry: &'r Registry) -> Result<Plan<'r>> {
    let recipe = Recipe::load(&r.recipe, &r.set)?;
    plan(recipe, registry)
}

/// Entry point of the binary. Returns exit code 2 on any error, 75 after SIGTERM (the run
/// stopped between parts: rerun or requeue it).
pub fn main(registry: Registry) -> ExitCode {
    main_with::<NoExtra>(registry, |e, _, _| match e {})
}

/// Entry point with the binary's own subcommands `E` (e.g. `cache export`), run by `ext`.
pub fn main_with<E: Subcommand>(
    registry: Registry,
    ext: impl FnOnce(E, &Registry, Progress) -> Result<()>,
) -> ExitCode {
    // A closed pipe (`ott3r query ... | head`) ends the process quietly, as it ends `cat`,
    // instead of a panic in `println!`. Rust ignores SIGPIPE by default; this restores the
    // default action before anything is printed.
    #[cfg(unix)]
    // SAFETY: setting a signal disposition to the default before any other thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    threads_from_scheduler();
    let cli = match Cli::<E>::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    init_logging(cli.quiet, cli.verbose);
    let progress = Progress::new(!cli.no_progress && !cli.quiet);
    let res = match cli.cmd {
        Cmd::Ext(e) => ext(e, &registry, progress),
        cmd => dispatch(cmd, &registry, progress),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e @ Error::Interrupted(_)) => {
            eprintln!("error: {e}");
            ExitCode::from(crate::signals::EXIT_REQUEUE)
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

/// A scheduler task uses the CPUs it was given: with SLURM's `-c N` (SLURM_CPUS_PER_TASK),
/// rayon's pool (the networks, gemm, the geometry) and polars take N threads unless the user
/// set RAYON_NUM_THREADS / POLARS_MAX_THREADS. Without CPU binding on the node (SLURM's
/// `task/none`) nothing else would stop a 1-CPU task from using every core of the machine.
fn threads_from_scheduler() {
    let Some(n) = std::env::var("SLURM_CPUS_PER_TASK")
        .ok()
        .filter(|v| v.parse::<usize>().is_ok_and(|n| n > 0))
    else {
        return;
    };
    for var in ["RAYON_NUM_THREADS", "POLARS_MAX_THREADS"] {
        if std::env::var_os(var).is_none() {
            // First thing in main, before any other thread exists (set_var is not thread-safe).
            std::env::set_var(var, &n);
        }
    }
}

/// Leaves `v` to the OS at exit instead of dropping it: a plan holds its stages' tables (a
/// teacher's manifest index of every image), and freeing them one allocation at a time cost
/// 0.4 s of a 2.6 s no-op rerun on a 667K-row manifest, for memory the process gives back
/// anyway. Called on the engine first, then on the plan it borrows.
fn exit_without_drop<T>(v: T) {
    std::mem::forget(v);
}

fn dispatch<E: Subcommand>(cmd: Cmd<E>, registry: &Registry, progress: Progress) -> Result<()> {
    match cmd {
        Cmd::Run {
            r,
            only,
            from,
            force,
            shard,
            dry_run,
            verify,
            json,
        } => {
            let plan = load(&r, registry)?;
            let engine = Engine::new(&plan, progress)?;
            let report = engine.run(&RunOptions {
                only,
                from,
                force,
                shard,
                dry_run,
                verify,
            })?;
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&report).expect("report serializes")
                );
            } else if !dry_run && shard.is_none() {
                print_see(&plan)?;
            }
            exit_without_drop(engine);
            exit_without_drop(plan);
            Ok(())
        }
        Cmd::Status { r, verify, json } => {
            let plan = load(&r, registry)?;
            let engine = Engine::new(&plan, progress)?;
            let st = engine.status(verify)?;
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&st).expect("status serializes")
                );
                return Ok(());
            }
            let w = st.iter().map(|s| s.stage.len()).max().unwrap_or(5).max(5);
            let wk = st.iter().map(|s| s.kind.len()).max().unwrap_or(4).max(4);
            println!("{:w$}  {:wk$}  {:8}  detail", "stage", "kind", "state");
            for s in &st {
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
                println!(
                    "{:w$}  {:wk$}  {:8}  {detail}",
                    s.stage,
                    s.kind,
                    s.state.label()
                );
            }
            exit_without_drop(engine);
            exit_without_drop(plan);
            Ok(())
        }
        Cmd::Dag { r, dot } => {
            let plan = load(&r, registry)?;
            print!("{}", if dot { dag_dot(&plan) } else { dag_text(&plan) });
            Ok(())
        }
        Cmd::Query {
            r,
            sql,
            format,
            out,
        } => {
            let plan = load(&r, registry)?;
            let store = Store::open(&plan.recipe.workdir)?;
            let mut df = query::run_sql(&plan, &store, &sql)?;
            match out {
                Some(p) => {
                    query::write_parquet(&mut df, &p)?;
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
        Cmd::Submit(Submit::Slurm {
            r,
            stage,
            shards,
            commit_only,
            dry_run,
            sbatch_args,
        }) => {
            let plan = load(&r, registry)?;
            let engine = Engine::new(&plan, progress)?;
            crate::submit::submit_slurm(
                &plan,
                &engine,
                &crate::submit::Submission {
                    recipe: &r.recipe,
                    sets: &r.set,
                    stage: &stage,
                    shards,
                    commit_only,
                    sbatch_args: &sbatch_args,
                    dry_run,
                },
            )?;
            exit_without_drop(engine);
            exit_without_drop(plan);
            Ok(())
        }
        Cmd::Clean { r, stage, dry_run } => {
            let plan = load(&r, registry)?;
            clean(&plan, &stage, dry_run)
        }
        Cmd::Kinds { kind: Some(kind) } => {
            let k = registry.get(&kind).ok_or_else(|| {
                Error::Usage(format!(
                    "unknown kind `{kind}` (kinds: {})",
                    registry.names().join(", ")
                ))
            })?;
            print!("{}", crate::kind_doc::describe(k));
            Ok(())
        }
        Cmd::Kinds { kind: None } => {
            for k in registry.kinds() {
                println!("{} (version {})\n  {}", k.kind(), k.version(), k.doc());
                for s in k.inputs() {
                    let req = if s.required { "required" } else { "optional" };
                    println!("  input `{}` ({req}): {}", s.name, s.doc);
                }
            }
            Ok(())
        }
        Cmd::Schema => {
            print!("{}", crate::schema::recipe_schema_text(registry));
            Ok(())
        }
        Cmd::Docs(Docs::Reference { dir }) => {
            let pages = crate::reference::pages(registry, &Cli::<E>::command())?;
            let n = crate::reference::write(&dir, &pages)?;
            tracing::info!("wrote {n} pages to `{}`", dir.display());
            Ok(())
        }
        Cmd::Ext(_) => unreachable!("extension commands are dispatched by main_with"),
    }
}

fn clean(plan: &Plan, stages: &[String], dry_run: bool) -> Result<()> {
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

/// Stages from their roots down; a stage with several parents is shown once, then referred to.
pub fn dag_text(plan: &Plan) -> String {
    let mut out = format!(
        "{} ({} stages, workdir {})\n",
        plan.recipe.name,
        plan.stages.len(),
        plan.recipe.workdir
    );
    let children = |n: &str| -> Vec<&str> {
        plan.stages
            .iter()
            .filter(|s| s.upstream().contains(n))
            .map(|s| s.name.as_str())
            .collect()
    };
    let label = |n: &str| -> String {
        let st = plan.get(n).expect("stage");
        let ins: Vec<String> = st
            .inputs
            .iter()
            .map(|(slot, w)| format!("{slot} <- {}", w.describe()))
            .collect();
        if ins.is_empty() {
            format!("{n} [{}]", st.kind.kind())
        } else {
            format!("{n} [{}] ({})", st.kind.kind(), ins.join(", "))
        }
    };
    fn walk(
        n: &str,
        prefix: &str,
        last: bool,
        root: bool,
        seen: &mut BTreeSet<String>,
        out: &mut String,
        children: &dyn Fn(&str) -> Vec<String>,
        label: &dyn Fn(&str) -> String,
    ) {
        let branch = if root {
            ""
        } else if last {
            "└── "
        } else {
            "├── "
        };
        if !seen.insert(n.to_string()) {
            out.push_str(&format!("{prefix}{branch}{n} (shown above)\n"));
            return;
        }
        out.push_str(&format!("{prefix}{branch}{}\n", label(n)));
        let kids = children(n);
        let next = if root {
            String::new()
        } else {
            format!("{prefix}{}", if last { "    " } else { "│   " })
        };
        for (i, k) in kids.iter().enumerate() {
            walk(
                k,
                &next,
                i + 1 == kids.len(),
                false,
                seen,
                out,
                children,
                label,
            );
        }
    }
    let owned_children = |n: &str| {
        children(n)
            .into_iter()
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    let mut seen = BTreeSet::new();
    for st in &plan.stages {
        if st.upstream().is_empty() {
            walk(
                &st.name,
                "",
                true,
                true,
                &mut seen,
                &mut out,
                &owned_children,
                &label,
            );
        }
    }
    out
}

pub fn dag_dot(plan: &Plan) -> String {
    let mut s = format!(
        "digraph \"{}\" {{\n  rankdir=LR;\n  node [shape=box];\n",
        plan.recipe.name
    );
    for st in &plan.stages {
        s.push_str(&format!(
            "  \"{}\" [label=\"{}\\n[{}]\"];\n",
            st.name,
            st.name,
            st.kind.kind()
        ));
        for (slot, w) in &st.inputs {
            match w {
                Wire::Stage { stage, output } => {
                    s.push_str(&format!("  \"{stage}\" -> \"{}\" [label=\"{output} -> {slot}\"];\n", st.name))
                }
                Wire::Path { written, .. } => {
                    s.push_str(&format!("  \"{written}\" [shape=note];\n  \"{written}\" -> \"{}\" [label=\"{slot}\"];\n", st.name))
                }
            }
        }
    }
    s.push_str("}\n");
    s
}
