//! The commit phase: once every part is recorded, the stage checks and finishes its assembled
//! outputs, leftovers of older runs go, and `_stage.json` is put last.

use std::collections::{BTreeSet, HashMap};
use std::time::Instant;

use bytes::Bytes;
use indexmap::IndexMap;
use serde_json::Value;

use super::parts::PartPlan;
use super::{guard, Engine};
use crate::dataset::{
    commit_key, content_hash, record_key, Dataset, FileRecord, OutputRecord, PartRecord,
    StageCommit,
};
use crate::error::Result;
use crate::fingerprint::Components;
use crate::plan::PlannedStage;
use crate::stage::StageContext;
use crate::store::ObjectInfo;

/// When the run of a stage started, and what it did before the commit phase.
pub(super) struct RunFacts {
    pub t0: Instant,
    pub started_unix: f64,
    pub parts_run: usize,
    pub parts_reused: usize,
    /// When the commit phase began (before the stat cache was saved).
    pub t_commit: Instant,
}

impl Engine<'_, '_> {
    /// Assembles, checks, finishes and commits a stage whose parts are all recorded.
    pub(super) fn commit(
        &self,
        st: &PlannedStage,
        ctx: &StageContext,
        comps: Components,
        plan: PartPlan,
        facts: &RunFacts,
    ) -> Result<StageCommit> {
        let name = st.name.as_str();
        let records: Vec<PartRecord> = plan
            .records
            .into_iter()
            .map(|r| r.expect("unsharded run fills every part"))
            .collect();
        let assembled = self.assemble(st, &records);
        guard(name, None, || st.stage.check_parts(ctx, &assembled))?;
        let summaries: Vec<Value> = records.iter().map(|r| r.summary.clone()).collect();
        let crate::stage::Finished {
            artifacts: finish_artifacts,
            summary,
        } = guard(name, None, || st.stage.finish(ctx, &summaries))?;
        let mut artifacts: Vec<FileRecord> = records
            .iter()
            .flat_map(|r| r.artifacts.iter().cloned())
            .collect();
        crate::stage::store_artifacts(&self.store, name, finish_artifacts, &mut artifacts)?;
        let outputs: IndexMap<String, OutputRecord> =
            assembled.into_iter().map(|(o, d)| (o, d.record)).collect();
        let commit = StageCommit {
            ott3r_version: env!("CARGO_PKG_VERSION").to_string(),
            stage: name.to_string(),
            kind: st.kind.kind().to_string(),
            fingerprint: ctx.fingerprint.to_string(),
            components: comps,
            n_parts: plan.n_parts,
            outputs,
            artifacts,
            summary,
            started_unix: facts.started_unix,
            seconds: facts.t0.elapsed().as_secs_f64(),
            parts_run: facts.parts_run,
            parts_reused: facts.parts_reused,
            part_keys: plan.keyed.map(|k| k.keys).unwrap_or_default(),
        };
        self.remove_leftovers(&commit, &plan.listed)?;
        self.store.put(
            &commit_key(name),
            Bytes::from(serde_json::to_vec_pretty(&commit).expect("commit serializes")),
        )?;
        tracing::debug!(
            "`{name}`: committed in {:.3} s (stat cache, checks, leftovers, commit file)",
            facts.t_commit.elapsed().as_secs_f64()
        );
        Ok(commit)
    }

    /// Each declared output of `st` as one dataset over the parts' files, in part order.
    fn assemble(&self, st: &PlannedStage, records: &[PartRecord]) -> IndexMap<String, Dataset> {
        st.outputs
            .iter()
            .map(|o| {
                let o = &o.name;
                let parts: Vec<FileRecord> = records.iter().map(|r| r.outputs[o].clone()).collect();
                let record = OutputRecord {
                    rows: parts.iter().map(|p| p.rows).sum(),
                    content: content_hash(&parts),
                    parts,
                };
                (o.clone(), Dataset::new(&self.store, &st.name, o, record))
            })
            .collect()
    }

    /// Deletes what `listed` (the stage's folder before this run wrote anything) holds that
    /// the new commit does not name: parts beyond the new part count, outputs that no longer
    /// exist. Files this run wrote are all named by it; `_work/` is the stage's own scratch
    /// space.
    fn remove_leftovers(
        &self,
        c: &StageCommit,
        listed: &HashMap<String, ObjectInfo>,
    ) -> Result<()> {
        let keep: BTreeSet<&str> = c.all_files().map(|f| f.key.as_str()).collect();
        let records: BTreeSet<String> = (0..c.n_parts).map(|i| record_key(&c.stage, i)).collect();
        let work = format!("{}/_work/", c.stage);
        for o in listed.values() {
            if keep.contains(o.key.as_str()) || records.contains(&o.key) || o.key.starts_with(&work)
            {
                continue;
            }
            if o.key == commit_key(&c.stage) {
                continue;
            }
            tracing::debug!("removing leftover `{}`", o.key);
            self.store.delete(&o.key)?;
        }
        // Half-written files of a killed run (a local store's staging files; listings skip them).
        let staged = self.store.remove_staging_leftovers(&c.stage)?;
        if staged > 0 {
            tracing::debug!(
                "removed {staged} staging file(s) of an interrupted write under `{}`",
                c.stage
            );
        }
        Ok(())
    }
}
