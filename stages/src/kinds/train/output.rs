//! What a finished run outputs: the student's weights (the last step's, or the best
//! selection's) and config, the log table, and the summary.

use ott3r_nn::train::{lr_at, TrainConfig, Trainer};
use ott3r_nn::Pi3Config;
use pipeline::stage::{Context as _, PartOutput, StageError, StageResult};
use serde_json::json;

use super::fit::Run;
use crate::tables::train_log::{self, LogRow};

/// The student's weights and config (`model`), the log, and the summary.
pub(super) fn output(
    run: &Run,
    model: &Pi3Config,
    trainer: &Trainer,
    log: &[LogRow],
    cfg: &TrainConfig,
) -> StageResult<PartOutput> {
    let err = StageError::new;
    let scores = super::select::scores(&log.iter().collect::<Vec<_>>(), &run.p.select_by)?;
    let only: Vec<f64> = scores.iter().map(|s| s.1).collect();
    let selected = super::select::best_index(&only).map(|i| scores[i]);
    let bytes = match selected {
        Some((step, _)) => super::select::best_weights(run.local_root, step as usize)
            .with_context(|| format!("train `{}`", run.ctx.stage))?,
        None => last_weights(trainer)?,
    };
    if let Some((step, score)) = selected {
        tracing::info!(
            "train `{}`: output the weights of step {step} (selection score {score:.4} on {} `{}` samples; last step {})",
            run.ctx.stage,
            run.sel.len(),
            run.p.select_split.as_deref().unwrap_or(""),
            run.p.steps
        );
    }
    let (first, last_mean, last) = convergence(log);
    let mut out = PartOutput::default();
    out.summary = json!({
        "model": run.p.model, "steps": run.p.steps, "train_samples": run.train_ids.len(), "val_samples": run.val.len(),
        "first_mean_loss": first, "last_mean_loss": last_mean, "last_to_first": last_mean / first, "last_loss": last, "lr_end": lr_at(cfg, run.p.steps.saturating_sub(1)),
        "selected_step": selected.map(|s| s.0), "selection_score": selected.map(|s| s.1), "select_samples": run.sel.len(),
    });
    out.artifacts
        .push(("student.safetensors".into(), bytes::Bytes::from(bytes)));
    out.artifacts.push((
        "student.json".into(),
        bytes::Bytes::from(serde_json::to_vec_pretty(model).map_err(|e| err(e.to_string()))?),
    ));
    out.tables.insert("log".into(), train_log::table(log)?);
    Ok(out)
}

/// The trainer's current weights as safetensors bytes (written through a temp file: that is
/// the only way the trainer saves them).
fn last_weights(trainer: &Trainer) -> StageResult<Vec<u8>> {
    let err = StageError::new;
    let weights =
        std::env::temp_dir().join(format!("ott3r-student-{}.safetensors", std::process::id()));
    trainer
        .save_weights(&weights)
        .map_err(|e| err(e.to_string()))?;
    let bytes = std::fs::read(&weights).map_err(|e| err(e.to_string()))?;
    let _ = std::fs::remove_file(&weights);
    Ok(bytes)
}

/// The convergence check: the mean loss of the first and of the last 100 steps (single
/// steps are noisy: the camera term jumps with the sampled views), and the last step's loss.
fn convergence(log: &[LogRow]) -> (f64, f64, f64) {
    let window = 100.min(log.len()).max(1);
    let mean_total = |rows: &[LogRow]| {
        rows.iter().filter_map(|r| r.total()).sum::<f64>() / rows.len().max(1) as f64
    };
    let first = mean_total(&log[..window.min(log.len())]);
    let last_mean = mean_total(&log[log.len().saturating_sub(window)..]);
    let last = log.last().and_then(|r| r.total()).unwrap_or(f64::NAN);
    (first, last_mean, last)
}
