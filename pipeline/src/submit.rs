//! `ott3r submit slurm`: one stage as a SLURM job array plus the job that commits it.
//!
//! The job scripts are the templates of `deploy/slurm/` (compiled in), written next to the
//! workdir so the nodes read what was submitted; the array's tasks run `--shard i/n`, the
//! commit job depends on the array with `afterany` and runs the recipe unsharded (only the
//! stage with `--commit-only`). Resources are the user's sbatch arguments, passed to both.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::error::{Error, Result};
use crate::executor::{Engine, State};
use crate::plan::Plan;
use crate::store::Store;

const SHARD_ARRAY: &str = include_str!("../../deploy/slurm/shard-array.sbatch");
const COMMIT: &str = include_str!("../../deploy/slurm/commit.sbatch");

pub struct Submission<'a> {
    pub recipe: &'a Path,
    pub sets: &'a [String],
    pub stage: &'a str,
    pub shards: usize,
    pub commit_only: bool,
    pub sbatch_args: &'a [String],
    pub dry_run: bool,
}

/// Every stage `stage` reads from, directly or not, in execution order.
pub fn upstream_closure(plan: &Plan, stage: &str) -> Vec<String> {
    let mut need = plan.get(stage).map(|s| s.upstream()).unwrap_or_default();
    // Stages come in topological order: walking backwards closes the set over inputs.
    for st in plan.stages.iter().rev() {
        if need.contains(&st.name) {
            need.extend(st.upstream());
        }
    }
    plan.stages
        .iter()
        .filter(|s| need.contains(&s.name))
        .map(|s| s.name.clone())
        .collect()
}

/// Where the job scripts and logs go: `<workdir>/_slurm/<stage>` for a local workdir, else
/// `.ott3r-slurm/<recipe name>/<stage>` beside the recipe (the nodes must see that folder).
fn script_dir(plan: &Plan, store: &Store, recipe: &Path, stage: &str) -> PathBuf {
    match store.local_root() {
        Some(root) => root.join("_slurm").join(stage),
        None => recipe
            .parent()
            .unwrap_or(Path::new("."))
            .join(".ott3r-slurm")
            .join(&plan.recipe.name)
            .join(stage),
    }
}

fn write_script(path: &Path, text: &str) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::write(path, text)
        .and_then(|()| std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)))
        .map_err(|e| Error::io_from(format!("cannot write `{}`", path.display()), e))
}

fn has_output_arg(args: &[String]) -> bool {
    args.iter()
        .any(|a| a == "-o" || a.starts_with("--output") || (a.starts_with("-o") && a.len() > 2))
}

/// Runs `sbatch --parsable ARGS` and returns the job id.
fn sbatch(args: &[String], env: &[(String, String)]) -> Result<String> {
    let mut c = Command::new("sbatch");
    c.arg("--parsable").args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().map_err(|e| {
        Error::Usage(format!(
            "cannot run `sbatch` ({e}): is SLURM's client installed here and on PATH?"
        ))
    })?;
    if !o.status.success() {
        return Err(Error::Usage(format!(
            "`sbatch {}` failed ({}): {}",
            args.join(" "),
            o.status,
            String::from_utf8_lossy(&o.stderr).trim()
        )));
    }
    let out = String::from_utf8_lossy(&o.stdout);
    // `--parsable` prints `id` or `id;cluster`.
    Ok(out.trim().split(';').next().unwrap_or_default().to_string())
}

fn shell_words(args: &[String]) -> String {
    args.iter()
        .map(|a| {
            if a.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_./=:,%@+".contains(c))
            {
                a.clone()
            } else {
                format!("'{}'", a.replace('\'', r"'\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn submit_slurm(plan: &Plan, engine: &Engine, s: &Submission) -> Result<()> {
    if plan.get(s.stage).is_none() {
        let known: Vec<&str> = plan.stages.iter().map(|st| st.name.as_str()).collect();
        return Err(Error::Usage(format!(
            "unknown stage `{}` (stages: {})",
            s.stage,
            known.join(", ")
        )));
    }
    if s.shards == 0 {
        return Err(Error::Usage("--shards must be at least 1".into()));
    }
    let sets: Vec<String> = s
        .sets
        .iter()
        .flat_map(|v| ["--set".to_string(), v.clone()])
        .collect();
    let recipe = std::fs::canonicalize(s.recipe)
        .map_err(|e| Error::io_from(format!("recipe `{}`", s.recipe.display()), e))?;
    let recipe_str = recipe.display().to_string();
    upstream_committed(plan, engine, s, &recipe_str, &sets)?;
    let store = Store::open(&plan.recipe.workdir)?;
    let dir = script_dir(plan, &store, &recipe, s.stage);
    std::fs::create_dir_all(&dir)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", dir.display()), e))?;
    let shard_script = dir.join("shard-array.sbatch");
    let commit_script = dir.join("commit.sbatch");
    write_script(&shard_script, SHARD_ARRAY)?;
    write_script(&commit_script, COMMIT)?;
    let jobs = Jobs {
        dir: &dir,
        recipe: &recipe_str,
        sets: &sets,
    };
    let array_args = jobs.array_args(s, &shard_script);
    let commit_args = jobs.commit_args(s, &commit_script);
    // The tasks run this very binary unless the user names another (shared filesystem).
    let mut env = Vec::new();
    if std::env::var_os("OTT3R").is_none() {
        if let Ok(exe) = std::env::current_exe() {
            env.push(("OTT3R".to_string(), exe.display().to_string()));
        }
    }
    if s.dry_run {
        let prefix: String = env.iter().map(|(k, v)| format!("{k}={v} ")).collect();
        println!("{prefix}sbatch --parsable {}", shell_words(&array_args));
        println!(
            "{prefix}sbatch --parsable --dependency=afterany:<array job id> {}",
            shell_words(&commit_args)
        );
        return Ok(());
    }
    let array = sbatch(&array_args, &env)?;
    let mut dep = vec![format!("--dependency=afterany:{array}")];
    dep.extend(commit_args);
    let commit = sbatch(&dep, &env)?;
    jobs.print_submitted(s, &array, &commit);
    Ok(())
}

/// The array's tasks run only the stage: what it reads must be committed first. An error
/// says which stages are not, and the command that commits them.
fn upstream_committed(
    plan: &Plan,
    engine: &Engine,
    s: &Submission,
    recipe: &str,
    sets: &[String],
) -> Result<()> {
    let up = upstream_closure(plan, s.stage);
    let status = engine.status(false)?;
    let not_fresh: Vec<&str> = status
        .iter()
        .filter(|st| up.contains(&st.stage) && st.state != State::Fresh)
        .map(|st| st.stage.as_str())
        .collect();
    if not_fresh.is_empty() {
        return Ok(());
    }
    let only: Vec<String> = up.iter().map(|u| format!("--only {u}")).collect();
    let mut cmd = vec!["ott3r".to_string(), "run".into(), recipe.to_string()];
    cmd.extend(sets.iter().cloned());
    Err(Error::Usage(format!(
        "stage `{}` reads {} which {} not committed and fresh; run {} once first: `{} {}`",
        s.stage,
        not_fresh
            .iter()
            .map(|n| format!("`{n}`"))
            .collect::<Vec<_>>()
            .join(", "),
        if not_fresh.len() == 1 { "is" } else { "are" },
        if up.len() == 1 { "it" } else { "them" },
        shell_words(&cmd),
        only.join(" ")
    )))
}

/// What both jobs of a submission share: the folder of their scripts and logs, the recipe
/// (absolute) and its `--set` arguments.
struct Jobs<'a> {
    dir: &'a Path,
    recipe: &'a str,
    sets: &'a [String],
}

impl Jobs<'_> {
    /// sbatch's arguments for the shard array.
    fn array_args(&self, s: &Submission, script: &Path) -> Vec<String> {
        let mut args = vec![format!("--array=0-{}", s.shards - 1)];
        if !has_output_arg(s.sbatch_args) {
            args.push(format!("--output={}/shard-%A_%a.log", self.dir.display()));
        }
        args.extend(s.sbatch_args.iter().cloned());
        args.extend([
            script.display().to_string(),
            self.recipe.to_string(),
            s.stage.to_string(),
        ]);
        args.extend(self.sets.iter().cloned());
        args
    }

    /// sbatch's arguments for the commit job (without its dependency on the array).
    fn commit_args(&self, s: &Submission, script: &Path) -> Vec<String> {
        let mut args = Vec::new();
        if !has_output_arg(s.sbatch_args) {
            args.push(format!("--output={}/commit-%j.log", self.dir.display()));
        }
        args.extend(s.sbatch_args.iter().cloned());
        args.extend([script.display().to_string(), self.recipe.to_string()]);
        if s.commit_only {
            args.extend(["--only".to_string(), s.stage.to_string()]);
        }
        args.extend(self.sets.iter().cloned());
        args
    }

    /// What was submitted and how to follow it, on stdout.
    fn print_submitted(&self, s: &Submission, array: &str, commit: &str) {
        let mut status_cmd = vec![
            "ott3r".to_string(),
            "status".into(),
            self.recipe.to_string(),
        ];
        status_cmd.extend(self.sets.iter().cloned());
        println!(
            "submitted `{}` as {} shards: array job {array} (tasks 0-{}), commit job {commit} (starts when the array has ended)",
            s.stage,
            s.shards,
            s.shards - 1
        );
        println!("  watch:  squeue -j {array},{commit}");
        println!("          {}", shell_words(&status_cmd));
        println!(
            "  logs:   {}/shard-{array}_<task>.log, {}/commit-{commit}.log",
            self.dir.display(),
            self.dir.display()
        );
        println!("  cancel: scancel {array} {commit}");
        // Machine-readable for scripts: the two ids on the last line.
        println!("{array} {commit}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_compiled_in_templates_fix_no_resources() {
        for t in [SHARD_ARRAY, COMMIT] {
            assert!(!t.contains("#SBATCH --gres"), "{t}");
            assert!(!t.contains("#SBATCH --cpus-per-task"), "{t}");
            assert!(!t.contains("#SBATCH -c"), "{t}");
        }
    }

    #[test]
    fn an_output_argument_is_noticed_in_every_spelling() {
        let a = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert!(has_output_arg(&a(&["-o", "x.log"])));
        assert!(has_output_arg(&a(&["-ox.log"])));
        assert!(has_output_arg(&a(&["--output=x.log"])));
        assert!(!has_output_arg(&a(&["-c", "4", "--open-mode=append"])));
    }
}
