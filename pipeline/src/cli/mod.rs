//! The command line: `run`, `status`, `dag`, `query`, `clean`, `submit`, plus `kinds`,
//! `schema` and `docs`. Stdout carries data (tables, JSON, DOT); logs and progress go to
//! stderr. Exit code 2 on any error, 75 when SIGTERM stopped a run between parts.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, CommandFactory, Parser, Subcommand};

use crate::error::{Error, Result};
use crate::executor::RunOptions;
use crate::plan::{plan, Plan};
use crate::progress::{init_logging, Progress};
use crate::query;
use crate::recipe::Recipe;
use crate::stage::Registry;

mod commands;
mod dag;

use commands::exit_without_drop;
pub use dag::{dag_dot, dag_text};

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
            let opts = RunOptions {
                only,
                from,
                force,
                shard,
                dry_run,
                verify,
            };
            let plan = load(&r, registry)?;
            commands::run(&plan, progress, &opts, json)?;
            exit_without_drop(plan);
            Ok(())
        }
        Cmd::Status { r, verify, json } => {
            let plan = load(&r, registry)?;
            commands::status(&plan, progress, verify, json)?;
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
        } => commands::query(&load(&r, registry)?, &sql, format, out.as_deref()),
        Cmd::Submit(Submit::Slurm {
            r,
            stage,
            shards,
            commit_only,
            dry_run,
            sbatch_args,
        }) => {
            let plan = load(&r, registry)?;
            let submission = crate::submit::Submission {
                recipe: &r.recipe,
                sets: &r.set,
                stage: &stage,
                shards,
                commit_only,
                sbatch_args: &sbatch_args,
                dry_run,
            };
            commands::submit(&plan, progress, &submission)?;
            exit_without_drop(plan);
            Ok(())
        }
        Cmd::Clean { r, stage, dry_run } => commands::clean(&load(&r, registry)?, &stage, dry_run),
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
            commands::list_kinds(registry);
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
