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
    // The array's tasks run only the stage: what it reads must be committed first.
    let up = upstream_closure(plan, s.stage);
    let status = engine.status(false)?;
    let not_fresh: Vec<&str> = status
        .iter()
        .filter(|st| up.contains(&st.stage) && st.state != State::Fresh)
        .map(|st| st.stage.as_str())
        .collect();
    let sets: Vec<String> = s
        .sets
        .iter()
        .flat_map(|v| ["--set".to_string(), v.clone()])
        .collect();
    let recipe = std::fs::canonicalize(s.recipe)
        .map_err(|e| Error::io_from(format!("recipe `{}`", s.recipe.display()), e))?;
    let recipe_str = recipe.display().to_string();
    if !not_fresh.is_empty() {
        let only: Vec<String> = up.iter().map(|u| format!("--only {u}")).collect();
        let mut cmd = vec!["ott3r".to_string(), "run".into(), recipe_str.clone()];
        cmd.extend(sets.iter().cloned());
        return Err(Error::Usage(format!(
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
        )));
    }
    let store = Store::open(&plan.recipe.workdir)?;
    let dir = script_dir(plan, &store, &recipe, s.stage);
    std::fs::create_dir_all(&dir)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", dir.display()), e))?;
    let shard_script = dir.join("shard-array.sbatch");
    let commit_script = dir.join("commit.sbatch");
    write_script(&shard_script, SHARD_ARRAY)?;
    write_script(&commit_script, COMMIT)?;

    let mut array_args = vec![format!("--array=0-{}", s.shards - 1)];
    if !has_output_arg(s.sbatch_args) {
        array_args.push(format!("--output={}/shard-%A_%a.log", dir.display()));
    }
    array_args.extend(s.sbatch_args.iter().cloned());
    array_args.extend([
        shard_script.display().to_string(),
        recipe_str.clone(),
        s.stage.to_string(),
    ]);
    array_args.extend(sets.iter().cloned());
    let mut commit_args = Vec::new();
    if !has_output_arg(s.sbatch_args) {
        commit_args.push(format!("--output={}/commit-%j.log", dir.display()));
    }
    commit_args.extend(s.sbatch_args.iter().cloned());
    commit_args.extend([commit_script.display().to_string(), recipe_str.clone()]);
    if s.commit_only {
        commit_args.extend(["--only".to_string(), s.stage.to_string()]);
    }
    commit_args.extend(sets.iter().cloned());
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
    let mut status_cmd = vec!["ott3r".to_string(), "status".into(), recipe_str];
    status_cmd.extend(sets);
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
        dir.display(),
        dir.display()
    );
    println!("  cancel: scancel {array} {commit}");
    // Machine-readable for scripts: the two ids on the last line.
    println!("{array} {commit}");
    Ok(())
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
