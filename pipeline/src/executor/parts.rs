//! The part phase of running a stage: which planned parts are already recorded (resume),
//! which can take an earlier part's files (same key), and computing the rest, each written
//! under its final name and then recorded.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Instant;

use bytes::Bytes;

use super::keys::KeyedParts;
use super::records::{part_intact, records_listed};
use super::{guard, Engine, RunOptions};
use crate::dataset::{
    commit_key, encode_parquet, keyed_part_key, part_key, record_key, FileRecord, PartRecord,
    META_STAGE,
};
use crate::error::{Error, Result};
use crate::fingerprint::{hash_bytes, Components};
use crate::lock::Lock;
use crate::plan::PlannedStage;
use crate::stage::{PartOutput, StageContext};
use crate::store::{ObjectInfo, Store};

/// The stage's previous `_stage.json`. It stays valid until the first new record overwrites
/// its files: a stage that fails in `plan` or in its first part (a bad manifest row, say)
/// loses nothing that was committed.
pub(super) struct OldCommit<'a> {
    pub store: &'a Store,
    pub stage: &'a str,
    pub live: bool,
}

impl OldCommit<'_> {
    /// Deletes the old commit if it is still there.
    pub fn retire(&mut self) -> Result<()> {
        if self.live {
            self.store.delete(&commit_key(self.stage))?;
            self.live = false;
        }
        Ok(())
    }
}

/// What a run will do with each part of a stage.
pub(super) struct PartPlan {
    pub n_parts: usize,
    pub keyed: Option<KeyedParts>,
    /// The stage folder before this run wrote anything.
    pub listed: HashMap<String, ObjectInfo>,
    /// Each part's record, once it has one (recorded earlier, reused, or computed now).
    pub records: Vec<Option<PartRecord>>,
    /// Parts that take an earlier part's files, with the records they get (not yet written).
    pub reuse: Vec<(usize, PartRecord)>,
    /// Parts this run computes.
    pub todo: Vec<usize>,
}

impl PartPlan {
    pub fn key_of(&self, i: usize) -> Option<String> {
        self.keyed.as_ref().map(|k| k.keys[i].clone())
    }
    pub fn recorded(&self) -> usize {
        self.records.iter().filter(|r| r.is_some()).count()
    }
}

impl Engine<'_, '_> {
    /// Plans the parts of `st` and sorts them into recorded, reusable and to compute.
    pub(super) fn plan_parts(
        &self,
        st: &PlannedStage,
        ctx: &StageContext,
        comps: &Components,
        opts: &RunOptions,
    ) -> Result<PartPlan> {
        let name = st.name.as_str();
        let fp = ctx.fingerprint;
        let n_parts = guard(name, None, || st.stage.plan(ctx))?;
        let keyed = match self.take_planned(name, fp, n_parts) {
            Some(k) => Some(k),
            None => self.keyed_parts(st, ctx, comps, opts.verify)?,
        };
        let listed: HashMap<String, ObjectInfo> = self
            .store
            .list(name)?
            .into_iter()
            .map(|o| (o.key.clone(), o))
            .collect();
        let t_rec = Instant::now();
        let earlier = if opts.force {
            BTreeMap::new()
        } else {
            records_listed(&self.store, name, listed.values())?
        };
        tracing::debug!(
            "`{name}`: listed {} objects, read {} part records in {:.3} s",
            listed.len(),
            earlier.len(),
            t_rec.elapsed().as_secs_f64()
        );
        let mut plan = PartPlan {
            n_parts,
            keyed,
            listed,
            records: Vec::with_capacity(n_parts),
            reuse: Vec::new(),
            todo: Vec::new(),
        };
        self.sort_parts(&mut plan, &earlier, fp, opts);
        Ok(plan)
    }

    /// Fills `records`, `reuse` and `todo` of `plan` from the `earlier` records.
    fn sort_parts(
        &self,
        plan: &mut PartPlan,
        earlier: &BTreeMap<usize, PartRecord>,
        fp: &str,
        opts: &RunOptions,
    ) {
        let verify = opts.verify;
        // Parts of any earlier record (the previous commit, a partial run under another
        // fingerprint) by key, when their files are intact: these need not run again.
        let mut by_key: HashMap<&str, &PartRecord> = HashMap::new();
        if plan.keyed.is_some() {
            for r in earlier.values() {
                if let Some(k) = &r.key {
                    if !by_key.contains_key(k.as_str())
                        && part_intact(&self.store, r, &plan.listed, verify)
                    {
                        by_key.insert(k.as_str(), r);
                    }
                }
            }
        }
        let n_parts = plan.n_parts;
        let mine = |i: usize| opts.shard.map(|(s, n)| i % n == s).unwrap_or(true);
        for i in 0..n_parts {
            let key = plan.key_of(i);
            let done = earlier
                .get(&i)
                .filter(|r| {
                    r.fingerprint == fp && r.n_parts == n_parts && r.part == i && r.key == key
                })
                .filter(|r| part_intact(&self.store, r, &plan.listed, verify))
                .cloned();
            if done.is_none() && mine(i) {
                if let Some(r) = key.and_then(|k| by_key.get(k.as_str()).copied()) {
                    plan.reuse.push((
                        i,
                        PartRecord {
                            fingerprint: fp.to_string(),
                            part: i,
                            n_parts,
                            reused: true,
                            ..r.clone()
                        },
                    ));
                }
            }
            plan.records.push(done);
        }
        let reused_now: BTreeSet<usize> = plan.reuse.iter().map(|(i, _)| *i).collect();
        plan.todo = (0..n_parts)
            .filter(|i| plan.records[*i].is_none() && !reused_now.contains(i))
            .filter(|i| mine(*i))
            .collect();
    }

    /// Writes the records of the parts `plan` reuses; returns how many.
    pub(super) fn record_reused(
        &self,
        name: &str,
        plan: &mut PartPlan,
        old: &mut OldCommit,
    ) -> Result<usize> {
        let reuse = std::mem::take(&mut plan.reuse);
        let parts_reused = reuse.len();
        let t_reuse = Instant::now();
        if parts_reused > 0 {
            tracing::info!(
                "`{name}`: reusing {parts_reused} of {} parts (same inputs as earlier parts)",
                plan.n_parts
            );
            old.retire()?;
        }
        let writes: Vec<(String, Bytes)> = reuse
            .iter()
            .map(|(i, rec)| {
                let json = serde_json::to_vec_pretty(rec).expect("record serializes");
                (record_key(name, *i), Bytes::from(json))
            })
            .collect();
        self.store.put_many(writes)?;
        for (i, rec) in reuse {
            plan.records[i] = Some(rec);
        }
        if parts_reused > 0 {
            tracing::debug!(
                "`{name}`: wrote {parts_reused} reused parts' records in {:.3} s",
                t_reuse.elapsed().as_secs_f64()
            );
        }
        Ok(parts_reused)
    }

    /// Computes and records every part of `plan.todo`, stopping between parts on a lost lock
    /// or SIGTERM (what is recorded stays).
    pub(super) fn run_parts(
        &self,
        st: &PlannedStage,
        ctx: &StageContext,
        plan: &mut PartPlan,
        old: &mut OldCommit,
        lock: Option<&Lock>,
    ) -> Result<()> {
        let name = st.name.as_str();
        let bar = self
            .progress
            .bar(&format!("{name} "), plan.todo.len() as u64, "parts");
        for i in plan.todo.clone() {
            may_go_on(name, plan, lock, Some(i))?;
            let tp = Instant::now();
            let out = match guard(name, Some(i), || st.stage.run_part(ctx, i, plan.n_parts)) {
                Ok(out) => out,
                // The scheduler signals every process of the job: a part's child process
                // (a `command` stage's program) dies of the same SIGTERM. That part is
                // abandoned, not failed; it was never recorded, so the next run redoes it.
                Err(e) if crate::signals::stop_requested() => {
                    return Err(Error::Interrupted(format!(
                        "stage `{name}`: stopped by SIGTERM; part {i}, in flight, was abandoned ({e}); {} of {} parts recorded, none lost; rerun (or requeue) to go on",
                        plan.recorded(),
                        plan.n_parts
                    )));
                }
                Err(e) => return Err(e),
            };
            old.retire()?;
            let rec = self.write_part(st, plan, i, out, ctx.fingerprint, tp)?;
            self.store.put(
                &record_key(name, i),
                Bytes::from(serde_json::to_vec_pretty(&rec).expect("record serializes")),
            )?;
            plan.records[i] = Some(rec);
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(())
    }

    /// Writes the tables and artifacts of part `i` under their final names; returns the
    /// part's record (not yet written).
    fn write_part(
        &self,
        st: &PlannedStage,
        plan: &PartPlan,
        i: usize,
        out: PartOutput,
        fp: &str,
        started: Instant,
    ) -> Result<PartRecord> {
        let name = st.name.as_str();
        for k in out.tables.keys() {
            if !st.outputs.iter().any(|o| o.name == *k) {
                return Err(Error::stage(
                    name,
                    format!("part {i}: produced undeclared output `{k}`"),
                ));
            }
        }
        let key = plan.key_of(i);
        let mut outputs = BTreeMap::new();
        for o in st.outputs.iter().map(|o| &o.name) {
            let t = out.tables.get(o).ok_or_else(|| {
                Error::stage(
                    name,
                    format!("part {i}: output `{o}` missing from the part's result"),
                )
            })?;
            // Nothing run-specific in the footer: equal rows, equal bytes (early cutoff).
            let bytes = encode_parquet(t, &[(META_STAGE, name.to_string())])?;
            let file = match &key {
                Some(k) => keyed_part_key(name, o, k),
                None => part_key(name, o, i),
            };
            let blake3 = hash_bytes(&bytes);
            let len = bytes.len() as u64;
            let e_tag = self.store.put(&file, bytes)?;
            outputs.insert(
                o.clone(),
                FileRecord {
                    key: file,
                    rows: t.num_rows() as u64,
                    bytes: len,
                    blake3,
                    e_tag,
                },
            );
        }
        let mut artifacts = out.stored;
        crate::stage::store_artifacts(&self.store, name, out.artifacts, &mut artifacts)?;
        Ok(PartRecord {
            fingerprint: fp.to_string(),
            part: i,
            n_parts: plan.n_parts,
            outputs,
            artifacts,
            summary: out.summary,
            seconds: started.elapsed().as_secs_f64(),
            key,
            reused: false,
        })
    }
}

/// Between parts: a lost lock or SIGTERM stops the run; what is recorded stays. `next` is the
/// part about to run, `None` before the commit.
pub(super) fn may_go_on(
    name: &str,
    plan: &PartPlan,
    lock: Option<&Lock>,
    next: Option<usize>,
) -> Result<()> {
    if let Some(msg) = lock.and_then(|l| l.lost()) {
        return Err(Error::Locked(msg));
    }
    if crate::signals::stop_requested() {
        let at = next
            .map(|i| format!("before part {i}"))
            .unwrap_or_else(|| "before its commit".into());
        return Err(Error::Interrupted(format!(
            "stage `{name}`: stopped by SIGTERM {at}: {} of {} parts recorded, none lost; rerun (or requeue) to go on",
            plan.recorded(),
            plan.n_parts
        )));
    }
    Ok(())
}
