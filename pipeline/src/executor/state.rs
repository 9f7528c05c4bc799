//! Whether a stage is fresh, and if not, why: `status`, and the first question `run` asks of
//! every stage.

use std::collections::HashMap;

use super::records::{all_records, integrity};
use super::report::{StageStatus, State};
use super::Engine;
use crate::dataset::{read_commit, PartRecord, StageCommit};
use crate::error::Result;
use crate::fingerprint::Components;
use crate::plan::PlannedStage;
use crate::stale::StaleReason;

/// A stage's state, with its commit (if any) and its components (`None` while pending).
pub(super) type Decided = (State, Option<StageCommit>, Option<Components>);

impl Engine<'_, '_> {
    /// State of `st` given the fresh commits of the stages before it.
    pub(super) fn state_of(
        &self,
        st: &PlannedStage,
        fresh: &HashMap<String, StageCommit>,
        verify: bool,
    ) -> Result<Decided> {
        let commit = read_commit(&self.store, &st.name)?;
        if let Some(up) = st.upstream().into_iter().find(|u| !fresh.contains_key(u)) {
            return Ok((State::Pending { upstream: up }, commit, None));
        }
        let (comps, keyed) = self.planned_components(st, fresh, verify)?;
        let fp = comps.fingerprint();
        let Some(c) = &commit else {
            let state = self.uncommitted_state(st, &fp)?;
            return Ok((state, None, Some(comps)));
        };
        if c.fingerprint == fp {
            let problems = integrity(&self.store, c, verify)?;
            if problems.is_empty() {
                return Ok((State::Fresh, commit, Some(comps)));
            }
            return Ok((State::Stale { reasons: problems }, commit, Some(comps)));
        }
        let mut reasons = comps.diff(&c.components);
        match &keyed {
            Ok(Some(k)) => {
                let (reused, new) = k.reuse_summary(&c.part_keys);
                if reasons.is_empty() && !new.is_empty() {
                    reasons.push(StaleReason::PartInputsChanged);
                }
                reasons.push(StaleReason::Parts { reused, new });
            }
            Ok(None) => {}
            Err(e) => reasons.push(StaleReason::Unplannable {
                error: e.to_string(),
            }),
        }
        if reasons.is_empty() {
            reasons.push(StaleReason::FingerprintChanged);
        }
        if let Some(note) = st.stage.resume_note(&self.store, &st.name, &fp) {
            reasons.push(StaleReason::Resumes { note });
        }
        Ok((State::Stale { reasons }, commit, Some(comps)))
    }

    /// State of a stage without a commit: parts already recorded under fingerprint `fp`, or
    /// resumable state of its own, or nothing.
    fn uncommitted_state(&self, st: &PlannedStage, fp: &str) -> Result<State> {
        let records = all_records(&self.store, &st.name)?;
        let done: Vec<&PartRecord> = records.values().filter(|r| r.fingerprint == fp).collect();
        if let Some(r) = done.first() {
            return Ok(State::Partial {
                done: done.len(),
                of: r.n_parts,
            });
        }
        if let Some(note) = st.stage.resume_note(&self.store, &st.name, fp) {
            return Ok(State::Resumes { note });
        }
        Ok(State::Missing)
    }

    /// Every stage's state, in topological order.
    pub fn status(&self, verify: bool) -> Result<Vec<StageStatus>> {
        let mut fresh: HashMap<String, StageCommit> = HashMap::new();
        let mut out = Vec::new();
        // Shard runs hold `_locks/shard-i-of-n` while they work (renewed, so a dead one
        // drops out after its lease): shown beside the stage that is partial.
        let shards = crate::lock::live_shards(&self.store)?.len();
        for st in &self.plan.stages {
            let (state, commit, comps) = self.state_of(st, &fresh, verify)?;
            let rows = commit
                .as_ref()
                .map(|c| c.outputs.iter().map(|(k, v)| (k.clone(), v.rows)).collect())
                .unwrap_or_default();
            let parts = commit.as_ref().map(|c| c.n_parts).unwrap_or(0);
            let content = commit
                .as_ref()
                .map(|c| {
                    c.outputs
                        .iter()
                        .map(|(k, v)| (k.clone(), v.content.clone()))
                        .collect()
                })
                .unwrap_or_default();
            if state == State::Fresh {
                fresh.insert(st.name.clone(), commit.clone().expect("fresh has a commit"));
            }
            let shards_running = matches!(state, State::Partial { .. } | State::Missing)
                .then_some(shards)
                .filter(|n| *n > 0);
            out.push(StageStatus {
                stage: st.name.clone(),
                kind: st.kind.kind().to_string(),
                shards_running,
                state,
                rows,
                parts,
                content,
                fingerprint: comps.map(|c| c.fingerprint()),
            });
        }
        Ok(out)
    }
}
