//! The training loop: optimizer steps on samples drawn from (seed, step) only, each with its
//! log row; a gradient probe and validations every `val_every` steps; checkpoints every
//! `checkpoint_every` and on SIGTERM.

use ott3r_nn::train::{Batch, Trainer};
use pipeline::stage::{Context as _, StageContext, StageError, StageResult};
use rayon::prelude::*;

use super::checkpoint;
use super::data::{pick_views, Images, Picked};
use super::params::TrainParams;
use crate::rng::{derive_seed, Rng};
use crate::tables::cache::CacheReader;
use crate::tables::train_log::LogRow;

/// What every step of one run reads.
pub(super) struct Run<'a> {
    pub(super) p: &'a TrainParams,
    pub(super) images: &'a Images,
    pub(super) ctx: &'a StageContext<'a>,
    pub(super) cache: &'a CacheReader,
    pub(super) train_ids: &'a [String],
    /// Validation samples with their fixed views.
    pub(super) val: &'a [Picked],
    /// Selection samples (`select_split`) with their fixed views; empty without selection.
    pub(super) sel: &'a [Picked],
    pub(super) local_root: &'a std::path::Path,
    pub(super) seed: u64,
}

impl Run<'_> {
    /// Steps until `steps`, each with its log row, probe and validation where due, and a
    /// checkpoint every `checkpoint_every`.
    pub(super) fn train_loop(
        &self,
        trainer: &mut Trainer,
        log: &mut Vec<LogRow>,
    ) -> StageResult<()> {
        let bar = self.ctx.bar(self.p.steps as u64, "steps");
        bar.set_position(trainer.steps_done() as u64);
        let per_step = self.p.batch_size * self.p.accumulation * self.p.devices.len();
        while trainer.steps_done() < self.p.steps {
            let (mut row, micro) = self.train_step(trainer, per_step)?;
            let done = trainer.steps_done();
            if done.is_multiple_of(self.p.val_every) || done == self.p.steps {
                self.score(trainer, log, &mut row, &micro[0], done)?;
            }
            bar.set_message(format!("loss {:.4}", row.total().unwrap_or(f64::NAN)));
            bar.inc(1);
            log.push(row);
            if done.is_multiple_of(self.p.checkpoint_every) && done < self.p.steps {
                checkpoint::save(trainer, log, self.local_root, done)?;
            }
            // SIGTERM (a scheduler ending the job): checkpoint this step and stop, so the
            // requeued run resumes here instead of at the last `checkpoint_every`.
            if pipeline::signals::stop_requested() && done < self.p.steps {
                if !done.is_multiple_of(self.p.checkpoint_every) {
                    checkpoint::save(trainer, log, self.local_root, done)?;
                }
                return Err(StageError::new(format!(
                    "stopped by SIGTERM after step {done} of {}; checkpoint written, a rerun resumes from it",
                    self.p.steps
                )));
            }
        }
        bar.finish_and_clear();
        Ok(())
    }

    /// At a validation step: the gradient probe, the validation and, with `select_split`, the
    /// selection samples' scores (keeping these weights when they are the best so far).
    fn score(
        &self,
        trainer: &Trainer,
        log: &[LogRow],
        row: &mut LogRow,
        micro: &Batch,
        done: usize,
    ) -> StageResult<()> {
        row.probe = Some(gradient_probe(trainer, micro, done)?);
        if !self.val.is_empty() {
            row.val = Some(self.validate(trainer, self.val, done)?);
        }
        if !self.sel.is_empty() {
            row.sel = Some(self.validate(trainer, self.sel, done)?);
            self.keep_if_best(trainer, log, row, done)?;
        }
        Ok(())
    }

    /// One optimizer step on samples drawn from (seed, step) only; its log row without probe
    /// or validation, and its micro-batches.
    fn train_step(
        &self,
        trainer: &mut Trainer,
        per_step: usize,
    ) -> StageResult<(LogRow, Vec<Batch>)> {
        let step = trainer.steps_done();
        let t0 = std::time::Instant::now();
        let micro = self.micro_batches(step, per_step)?;
        let stats = trainer
            .step(&micro)
            .map_err(|e| StageError::new(format!("step {step}: {e}")))?;
        let secs = t0.elapsed().as_secs_f64();
        let pairs = |v: &[(&str, f64)]| v.iter().map(|(k, v)| (k.to_string(), *v)).collect();
        let row = LogRow {
            step: stats.step as u64,
            lr: stats.lr,
            grad_norm: stats.grad_norm,
            samples_per_s: per_step as f64 / secs,
            terms: pairs(&stats.terms),
            val: None,
            sel: None,
            groups: pairs(&stats.group_norms),
            probe: None,
        };
        Ok((row, micro))
    }

    /// Step `step`'s micro-batches: `per_step` samples and their views drawn from (seed,
    /// step), mirrored where `flip_augment` says.
    fn micro_batches(&self, step: usize, per_step: usize) -> StageResult<Vec<Batch>> {
        let (cache, train_ids) = (self.cache, self.train_ids);
        let mut rng = Rng::new(derive_seed(self.seed, "train-step", step as u64));
        let picks: Vec<(String, Vec<usize>)> = (0..per_step)
            .map(|_| {
                let id = &train_ids[(rng.next_u64() % train_ids.len() as u64) as usize];
                let total = cache.entry(id).map_or(0, |e| e.views as usize);
                (id.clone(), pick_views(&mut rng, total, self.p.views))
            })
            .collect();
        let samples: Vec<Picked> = picks
            .par_iter()
            .map(|(id, v)| cache.read_sample(id).map(|s| (s, v.clone())))
            .collect::<Result<_, _>>()?;
        let mut micro: Vec<Batch> = samples
            .chunks(self.p.batch_size)
            .map(|c| self.images.batch(c))
            .collect::<StageResult<_>>()?;
        if self.p.flip_augment > 0.0 {
            // Its own stream, so the sample and view choices are those of a run without it.
            let mut flips = Rng::new(derive_seed(self.seed, "train-flip", step as u64));
            for b in &mut micro {
                for s in 0..b.b {
                    if flips.f64() < self.p.flip_augment {
                        super::augment::mirror_sample(b, s);
                    }
                }
            }
        }
        Ok(micro)
    }

    /// Keeps this step's weights as the best when its selection score is the lowest so far.
    fn keep_if_best(
        &self,
        trainer: &Trainer,
        log: &[LogRow],
        row: &LogRow,
        done: usize,
    ) -> StageResult<()> {
        let rows: Vec<&LogRow> = log.iter().chain(std::iter::once(row)).collect();
        let scores = super::select::scores(&rows, &self.p.select_by)?;
        let only: Vec<f64> = scores.iter().map(|s| s.1).collect();
        if super::select::best_index(&only) != Some(only.len() - 1) {
            return Ok(());
        }
        let tmp = self.local_root.join("best.safetensors.tmp");
        std::fs::create_dir_all(self.local_root)
            .map_err(|e| StageError::new(format!("`{}`: {e}", self.local_root.display())))?;
        trainer
            .save_weights(&tmp)
            .map_err(|e| StageError::new(format!("best weights at step {done}: {e}")))?;
        // The log's step (0-based), not `done`: the selection is read back from the log.
        super::select::keep_best(self.local_root, &tmp, row.step as usize)
            .map_err(StageError::from_source)
    }

    /// The mean loss terms over the validation samples, then their held-out scores.
    fn validate(
        &self,
        trainer: &Trainer,
        val: &[Picked],
        done: usize,
    ) -> StageResult<Vec<(String, f64)>> {
        let mut acc: Vec<(String, f64)> = Vec::new();
        let (mut outs, mut batches) = (Vec::new(), Vec::new());
        for s in val {
            let b = self.images.batch(std::slice::from_ref(s))?;
            let (terms, out) = trainer
                .evaluate(&b)
                .map_err(|e| StageError::new(format!("validation at step {done}: {e}")))?;
            for (k, v) in terms {
                match acc.iter_mut().find(|(n, _)| n == k) {
                    Some(slot) => slot.1 += v / val.len() as f64,
                    None => acc.push((k.to_string(), v / val.len() as f64)),
                }
            }
            outs.push(out);
            batches.push(b);
        }
        acc.extend(
            super::heldout::heldout_scores(&outs, &batches)
                .with_context(|| format!("validation at step {done}"))?,
        );
        Ok(acc)
    }
}

/// Which term drives which part of the network, measured after this update.
fn gradient_probe(
    trainer: &Trainer,
    micro: &Batch,
    done: usize,
) -> StageResult<Vec<(String, f64)>> {
    let probe = trainer
        .term_gradient_norms(micro)
        .map_err(|e| StageError::new(format!("gradient probe at step {done}: {e}")))?;
    Ok(probe
        .into_iter()
        .map(|(t, g, n)| (format!("{t}_{g}"), n))
        .collect())
}
