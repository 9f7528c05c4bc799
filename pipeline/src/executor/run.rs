//! `run`: every selected stage that is not fresh, in order, each decided once its upstream
//! stages are.

use std::collections::{BTreeSet, HashMap};
use std::time::Instant;

use super::report::{Action, RunReason, RunReport, StageReport, State};
use super::{Engine, Executed, RunOptions};
use crate::dataset::StageCommit;
use crate::error::{Error, Result};
use crate::lock::Lock;
use crate::plan::PlannedStage;

/// What a run has learnt of the stages before the one it is at.
#[derive(Default)]
struct SoFar {
    /// Commits downstream stages may read: fresh ones, and for unselected stages whatever is
    /// committed (a stale unselected input is used as it is, with a warning).
    usable: HashMap<String, StageCommit>,
    /// Stages that (would) produce new output in this run.
    changed: BTreeSet<String>,
}

impl Engine<'_, '_> {
    /// Runs the recipe.
    pub fn run(&self, opts: &RunOptions) -> Result<RunReport> {
        let t0 = Instant::now();
        if let Some((i, n)) = opts.shard {
            if n == 0 || i >= n {
                return Err(Error::Usage(format!(
                    "--shard {i}/{n}: expected i/n with 0 <= i < n"
                )));
            }
        }
        let selected = self.selection(opts)?;
        let lock = if opts.dry_run {
            None
        } else {
            Some(Lock::acquire(&self.store, opts.shard)?)
        };
        let mut so_far = SoFar::default();
        let mut stages = Vec::new();
        for st in &self.plan.stages {
            let action = self.run_stage(st, opts, &selected, &mut so_far, lock.as_ref())?;
            stages.push(StageReport {
                stage: st.name.clone(),
                action,
            });
        }
        let report = RunReport {
            dry_run: opts.dry_run,
            stages,
            seconds: t0.elapsed().as_secs_f64(),
        };
        report.log_summary();
        Ok(report)
    }

    /// The stages `opts` selects (all of them without `--only` / `--from`).
    fn selection(&self, opts: &RunOptions) -> Result<BTreeSet<String>> {
        for n in opts.only.iter().chain(opts.from.iter()) {
            if self.plan.get(n).is_none() {
                let known: Vec<_> = self
                    .plan
                    .stages
                    .iter()
                    .map(|s| format!("`{}`", s.name))
                    .collect();
                return Err(Error::Usage(format!(
                    "unknown stage `{n}` (stages: {})",
                    known.join(", ")
                )));
            }
        }
        let all: BTreeSet<String> = self.plan.stages.iter().map(|s| s.name.clone()).collect();
        if opts.only.is_empty() && opts.from.is_empty() {
            return Ok(all);
        }
        let mut sel: BTreeSet<String> = opts.only.iter().cloned().collect();
        let from: BTreeSet<String> = opts.from.iter().cloned().collect();
        if !from.is_empty() {
            sel.extend(self.plan.downstream_of(&from));
        }
        Ok(sel)
    }

    /// Decides `st` and runs it if it must run.
    fn run_stage(
        &self,
        st: &PlannedStage,
        opts: &RunOptions,
        selected: &BTreeSet<String>,
        so_far: &mut SoFar,
        lock: Option<&Lock>,
    ) -> Result<Action> {
        let is_selected = selected.contains(&st.name);
        if let Some(up) = st.upstream().into_iter().find(|u| {
            !(so_far.usable.contains_key(u) || (opts.dry_run && so_far.changed.contains(u)))
        }) {
            if is_selected || opts.dry_run {
                tracing::warn!(
                    "stage `{}`: waiting for `{up}`, which is not committed",
                    st.name
                );
            }
            return Ok(Action::Waiting { on: up });
        }
        if opts.dry_run {
            if let Some(up) = st
                .upstream()
                .into_iter()
                .find(|u| so_far.changed.contains(u))
            {
                if !is_selected {
                    return Ok(Action::NotSelected);
                }
                let reason = RunReason::UpstreamReruns { upstream: up };
                return Ok(would_run(st, reason, so_far));
            }
        }
        let (state, commit, comps) = self.state_of(st, &so_far.usable, opts.verify)?;
        if !is_selected {
            if let Some(c) = commit {
                if state != State::Fresh {
                    tracing::warn!(
                        "stage `{}` is {} ({}) but not selected: downstream stages read its committed output",
                        st.name,
                        state.label(),
                        state.detail()
                    );
                }
                so_far.usable.insert(st.name.clone(), c);
            }
            return Ok(Action::NotSelected);
        }
        if state == State::Fresh && !opts.force {
            tracing::info!("`{}`: fresh", st.name);
            so_far
                .usable
                .insert(st.name.clone(), commit.expect("fresh has a commit"));
            return Ok(Action::Fresh);
        }
        let reason = if opts.force && state == State::Fresh {
            RunReason::Forced
        } else {
            RunReason::NotFresh(state)
        };
        let comps = comps.expect("non-pending stage has components");
        if opts.dry_run {
            return Ok(would_run(st, reason, so_far));
        }
        tracing::info!("`{}`: running ({reason})", st.name);
        if crate::signals::stop_requested() {
            return Err(Error::Interrupted(format!(
                "stopped by SIGTERM before stage `{}`; every committed stage and recorded part stays: rerun (or requeue) to go on",
                st.name
            )));
        }
        let executed = self.execute(st, comps, commit.is_some(), &so_far.usable, opts, lock)?;
        Ok(executed_action(st, executed, reason, so_far))
    }
}

/// A dry run's answer for a stage that would run: said on stderr, and its consumers would
/// run after it.
fn would_run(st: &PlannedStage, reason: RunReason, so_far: &mut SoFar) -> Action {
    eprintln!("would run `{}`: {reason}", st.name);
    so_far.changed.insert(st.name.clone());
    Action::would_run(reason)
}

/// What a run reports of a stage it executed, and what its consumers may now read.
fn executed_action(
    st: &PlannedStage,
    executed: Executed,
    reason: RunReason,
    so_far: &mut SoFar,
) -> Action {
    match executed {
        Executed::Committed(c, parts_run, parts_reused, secs) => {
            let parts = c.n_parts;
            tracing::info!(
                "`{}`: ran {parts_run} of {parts} parts in {secs:.2} s{}{}",
                st.name,
                if parts_reused > 0 {
                    format!(", reused {parts_reused}")
                } else {
                    String::new()
                },
                if secs > 0.0 && parts_run > 0 {
                    format!(" ({:.2} parts/s)", parts_run as f64 / secs)
                } else {
                    String::new()
                }
            );
            so_far.usable.insert(st.name.clone(), *c);
            so_far.changed.insert(st.name.clone());
            Action::Ran {
                reason,
                parts_run,
                parts_reused,
                parts,
                seconds: secs,
            }
        }
        Executed::ShardDone {
            parts_run,
            committed,
            parts,
        } => {
            tracing::info!(
                "`{}`: shard done: ran {parts_run} parts; {committed} of {parts} parts recorded (not committed: an unsharded run commits the stage)",
                st.name
            );
            Action::ShardDone {
                parts_run,
                committed,
                parts,
            }
        }
    }
}
