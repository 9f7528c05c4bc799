//! Checkpoints of a training run: weights, optimizer state, step and the log so far, in
//! `<stage>/_work/checkpoints/<fingerprint>/step-N/`, with `LATEST` naming the newest. A killed
//! run resumes from the newest one of its configuration that loads.

use std::path::{Path, PathBuf};

use ott3r_nn::train::{TrainConfig, Trainer};
use ott3r_nn::Pi3Config;
use pipeline::stage::{StageContext, StageError, StageResult};

use crate::tables::train_log::LogRow;

/// The store key of one configuration's checkpoints: a fingerprint prefix is enough to keep
/// configurations apart and keeps paths short.
fn key(stage: &str, fingerprint: &str) -> String {
    format!(
        "{stage}/_work/checkpoints/{}",
        &fingerprint[..16.min(fingerprint.len())]
    )
}

/// "resumes at step N of M" when a local checkpoint of this configuration exists.
pub(super) fn resume_note(
    store: &pipeline::store::Store,
    stage: &str,
    fingerprint: &str,
    steps: usize,
) -> Option<String> {
    let root = store.local_path(&key(stage, fingerprint))?;
    let latest = std::fs::read_to_string(root.join("LATEST")).ok()?;
    let step: u64 = latest.trim().strip_prefix("step-")?.parse().ok()?;
    Some(format!(
        "resumes at step {step} of {steps} (checkpoint `{}`)",
        root.join(latest.trim()).display()
    ))
}

/// This configuration's checkpoint folder (a temp folder for a store with no local path),
/// emptied first under `--force`.
pub(super) fn checkpoint_root(ctx: &StageContext) -> StageResult<PathBuf> {
    let err = StageError::new;
    let ckpt_root = key(ctx.stage, ctx.fingerprint);
    let local_root: PathBuf = ctx.store.local_path(&ckpt_root).unwrap_or_else(|| {
        std::env::temp_dir()
            .join("ott3r-checkpoints")
            .join(&ckpt_root)
    });
    // `--force` means recompute: the checkpoints of this configuration may come from an
    // older binary (the fingerprint covers the recipe and inputs, not the code).
    if ctx.force && local_root.exists() {
        std::fs::remove_dir_all(&local_root).map_err(|e| {
            err(format!(
                "--force: removing the checkpoints `{}`: {e}",
                local_root.display()
            ))
        })?;
        tracing::info!(
            "train `{}`: forced, starting from step 0 (checkpoints removed)",
            ctx.stage
        );
    }
    Ok(local_root)
}

/// Checkpoint folders of one configuration to try, newest first: the one `LATEST` names, then
/// every `step-N` by step. Folders of interrupted writes (`step-N.tmp`) are removed; a
/// `step-N.old` is left for the checkpoint loader (the only copy between its two renames).
fn candidates(root: &Path, stage: &str) -> Vec<String> {
    let mut steps: Vec<(u64, String)> = Vec::new();
    for e in std::fs::read_dir(root).into_iter().flatten().flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.ends_with(".tmp") && e.path().is_dir() {
            match std::fs::remove_dir_all(e.path()) {
                Ok(()) => tracing::info!(
                    "train `{stage}`: removed `{}`, left by an interrupted checkpoint write",
                    e.path().display()
                ),
                Err(err) => tracing::warn!(
                    "train `{stage}`: cannot remove `{}`: {err}",
                    e.path().display()
                ),
            }
            continue;
        }
        if let Some(n) = name
            .strip_prefix("step-")
            .and_then(|n| n.parse::<u64>().ok())
        {
            steps.push((n, name));
        }
    }
    steps.sort();
    let mut out: Vec<String> = std::fs::read_to_string(root.join("LATEST"))
        .ok()
        .map(|s| s.trim().to_string())
        .into_iter()
        .collect();
    for (_, name) in steps.into_iter().rev() {
        if !out.contains(&name) {
            out.push(name);
        }
    }
    out
}

/// Resume from the newest checkpoint of this exact configuration that loads: a
/// truncated or corrupt one (a full disk, a bad sector) is skipped with a warning, and
/// leftovers of failed writes are removed. Returns its folder name and the trainer.
pub(super) fn resume(
    model: &Pi3Config,
    cfg: &TrainConfig,
    stage: &str,
    local_root: &Path,
) -> Option<(String, Trainer)> {
    for name in candidates(local_root, stage) {
        let dir = local_root.join(&name);
        let loaded = Trainer::load_checkpoint(model, cfg.clone(), &dir)
            .map_err(|e| e.to_string())
            .and_then(|t| {
                std::fs::read(dir.join("log.json"))
                    .map_err(|e| format!("no log: {e}"))
                    .map(|_| t)
            });
        match loaded {
            Ok(t) => {
                tracing::info!(
                    "train `{stage}`: resuming at step {} from `{}`",
                    t.steps_done(),
                    dir.display()
                );
                return Some((name, t));
            }
            Err(e) => tracing::warn!(
                "train `{stage}`: checkpoint `{}` is unusable ({e}); trying the one before it",
                dir.display()
            ),
        }
    }
    None
}

/// The log up to the resumed checkpoint (empty when starting at step 0).
pub(super) fn resumed_log(local_root: &Path, latest: Option<&str>) -> StageResult<Vec<LogRow>> {
    let err = StageError::new;
    Ok(match latest {
        Some(name) => serde_json::from_slice(
            &std::fs::read(local_root.join(name).join("log.json"))
                .map_err(|e| err(format!("checkpoint `{name}` has no log: {e}")))?,
        )
        .map_err(|e| err(e.to_string()))?,
        None => Vec::new(),
    })
}

/// Weights, optimizer state and the log so far to `step-<done>`, then `LATEST` names it.
pub(super) fn save(
    trainer: &Trainer,
    log: &[LogRow],
    local_root: &Path,
    done: usize,
) -> StageResult<()> {
    let err = StageError::new;
    let name = format!("step-{done:08}");
    let dir = local_root.join(&name);
    trainer
        .save_checkpoint(&dir)
        .map_err(|e| err(format!("checkpoint at step {done}: {e}")))?;
    std::fs::write(
        dir.join("log.json"),
        serde_json::to_vec(&log).map_err(|e| err(e.to_string()))?,
    )
    .map_err(|e| err(e.to_string()))?;
    // LATEST is replaced atomically, after the checkpoint is complete.
    let tmp = local_root.join("LATEST.tmp");
    std::fs::write(&tmp, &name)
        .and_then(|_| std::fs::rename(&tmp, local_root.join("LATEST")))
        .map_err(|e| err(e.to_string()))
}
