//! The executor: decides which stages are fresh, runs the rest part by part, commits.
//!
//! Protocol for one stage (see `dataset` for the layout):
//! 1. fingerprint = hash(kind, VERSION, resolved params, the *content* of each input (what
//!    its slot reads of an upstream stage: by default the output's content hash with its
//!    stage's artifacts, or only some artifacts (`Reads`); or a file's content), external
//!    file contents, seed when used, extras, and, for stages that declare part inputs, the
//!    hash of all part keys). A commit with this fingerprint whose files still match (size
//!    and store version tag from one listing; content hash when a tag differs, or always with
//!    `--verify`) is fresh and skipped. Because inputs count by content, a stage that reruns
//!    and writes the same bytes leaves its consumers fresh (early cutoff).
//! 2. Otherwise the stage plans its parts. A part with a record under this fingerprint is
//!    done (resume); for stages that declare part inputs, a part whose key matches an earlier
//!    record's key (from the previous commit or any earlier run) takes that record's files
//!    without running (reuse); every other part is computed, written under its final name by
//!    an atomic put, then its record is put. The old commit is removed just before the first
//!    new record is written (a half-redone stage never looks committed, and a stage that fails
//!    before writing keeps its old commit).
//! 3. When every part has a record (an unsharded run), the stage's `check_parts` sees the
//!    assembled outputs, `finish` runs, leftovers of older runs are deleted and `_stage.json`
//!    is put: the commit.
//!
//! Killing the process at any instant loses at most the part in flight.
//!
//! The submodules follow a stage through a run: `keys` computes what its output depends on
//! (components, part keys), `records` reads what the store holds of it, `state` decides
//! whether it is fresh, `run` walks the recipe, `parts` plans, reuses and computes the parts,
//! `commit` writes `_stage.json`; `report` holds what callers see.

use std::collections::HashMap;
use std::time::Instant;

use indexmap::IndexMap;

use crate::dataset::{Dataset, StageCommit};
use crate::error::{Error, Result};
use crate::fingerprint::Components;
use crate::lock::{now_unix, Lock};
use crate::plan::{Plan, PlannedStage, Wire};
use crate::progress::Progress;
use crate::stage::{Input, StageContext};
use crate::store::Store;

mod commit;
mod keys;
mod parts;
mod records;
mod report;
mod run;
mod state;

pub use report::{Action, RunReason, RunReport, StageReport, StageStatus, State};

/// Which stages a run considers, and how.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Run only these stages (their inputs must be committed).
    pub only: Vec<String>,
    /// Run these stages and everything downstream.
    pub from: Vec<String>,
    /// Recompute the selected stages even when fresh.
    pub force: bool,
    /// Only parts with index % n == i; never commits.
    pub shard: Option<(usize, usize)>,
    /// Say what would run and why; change nothing.
    pub dry_run: bool,
    /// Check the content hash of every committed file instead of trusting size + tag.
    pub verify: bool,
}

pub struct Engine<'p, 'r> {
    pub plan: &'p Plan<'r>,
    pub store: Store,
    pub progress: Progress,
    /// Part keys planned while deciding a stage's state, by stage and fingerprint: the run
    /// that follows uses them instead of hashing every named file a second time.
    planned: std::sync::Mutex<HashMap<String, (String, keys::KeyedParts)>>,
}

impl<'p, 'r> Engine<'p, 'r> {
    pub fn new(plan: &'p Plan<'r>, progress: Progress) -> Result<Engine<'p, 'r>> {
        let store = Store::open(&plan.recipe.workdir)?;
        // Relative paths in tables resolve against this workdir; its stat cache is read.
        crate::filehash::set_workdir(&store);
        Ok(Engine {
            plan,
            store,
            progress,
            planned: Default::default(),
        })
    }

    /// What stage code sees while planning and running.
    fn context<'a>(
        &'a self,
        st: &'a PlannedStage,
        fingerprint: &'a str,
        inputs: &'a IndexMap<String, Input>,
        force: bool,
    ) -> StageContext<'a> {
        StageContext {
            stage: &st.name,
            recipe_dir: &self.plan.recipe.dir,
            seed: self.plan.recipe.seed,
            fingerprint,
            store: &self.store,
            inputs,
            progress: &self.progress,
            force,
            slots: st.kind.inputs(),
        }
    }

    /// The inputs of `st` as its code sees them, from the given commits.
    fn stage_inputs(
        &self,
        st: &PlannedStage,
        commits: &HashMap<String, StageCommit>,
    ) -> IndexMap<String, Input> {
        let mut inputs = IndexMap::new();
        for (slot, wire) in &st.inputs {
            let input = match wire {
                Wire::Stage { stage, output } => {
                    let c = &commits[stage];
                    Input::Dataset(Dataset::new(
                        &self.store,
                        stage,
                        output,
                        c.outputs[output].clone(),
                    ))
                }
                Wire::Path { resolved, .. } => Input::Path(resolved.clone()),
            };
            inputs.insert(slot.clone(), input);
        }
        inputs
    }

    /// Runs a stage that is not fresh: plans its parts (which are recorded, which reuse an
    /// earlier part's files, which to compute), records the reused ones, computes the rest,
    /// and commits unless this is a shard.
    fn execute(
        &self,
        st: &PlannedStage,
        comps: Components,
        had_commit: bool,
        usable: &HashMap<String, StageCommit>,
        opts: &RunOptions,
        lock: Option<&Lock>,
    ) -> Result<Executed> {
        let t0 = Instant::now();
        let started_unix = now_unix();
        let fp = comps.fingerprint();
        let name = st.name.as_str();
        let mut old = parts::OldCommit {
            store: &self.store,
            stage: name,
            live: had_commit,
        };
        let inputs = self.stage_inputs(st, usable);
        let ctx = self.context(st, &fp, &inputs, opts.force);
        let mut plan = self.plan_parts(st, &ctx, &comps, opts)?;
        let parts_reused = self.record_reused(name, &mut plan, &mut old)?;
        self.run_parts(st, &ctx, &mut plan, &mut old, lock)?;
        let t_commit = Instant::now();
        crate::filehash::save(&self.store);
        parts::may_go_on(name, &plan, lock, None)?;
        let parts_run = plan.todo.len();
        if opts.shard.is_some() {
            return Ok(Executed::ShardDone {
                parts_run,
                committed: plan.recorded(),
                parts: plan.n_parts,
            });
        }
        // Every part may have been recorded already (a repaired commit): it is replaced.
        old.retire()?;
        let facts = commit::RunFacts {
            t0,
            started_unix,
            parts_run,
            parts_reused,
            t_commit,
        };
        let commit = self.commit(st, &ctx, comps, plan, &facts)?;
        let secs = t0.elapsed().as_secs_f64();
        Ok(Executed::Committed(
            Box::new(commit),
            parts_run,
            parts_reused,
            secs,
        ))
    }
}

enum Executed {
    /// The commit, parts computed, parts reused, seconds.
    Committed(Box<StageCommit>, usize, usize, f64),
    ShardDone {
        parts_run: usize,
        committed: usize,
        parts: usize,
    },
}

/// Runs stage code, turning errors and panics into an error naming the stage and part.
fn guard<T>(
    stage: &str,
    part: Option<usize>,
    f: impl FnOnce() -> Result<T, crate::stage::StageError>,
) -> Result<T> {
    let where_ = part.map(|p| format!("part {p}: ")).unwrap_or_default();
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(Error::Stage {
            stage: stage.to_string(),
            msg: format!("{where_}{e}"),
            source: Some(Box::new(e)),
        }),
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(Error::stage(
                stage,
                format!("{where_}panicked: {msg} (this is a bug in the stage)"),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::{Context, StageResult};

    #[test]
    fn a_stage_error_stays_the_source_of_the_engine_error_with_its_own_chain() {
        let io = || -> StageResult<()> {
            std::fs::read("/no/such/file/ott3r").context("cannot read `/no/such/file/ott3r`")?;
            Ok(())
        };
        let e = guard("teacher", Some(3), io).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("stage `teacher`: part 3: cannot read `/no/such/file/ott3r`: "),
            "{e}"
        );
        let stage = std::error::Error::source(&e).expect("the stage's error");
        let io = stage.source().expect("the io error");
        assert_eq!(
            io.downcast_ref::<std::io::Error>().map(|e| e.kind()),
            Some(std::io::ErrorKind::NotFound)
        );
    }
}
