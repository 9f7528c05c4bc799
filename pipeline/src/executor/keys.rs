//! What a stage's output would depend on: its fingerprint components and, for stages that
//! declare part inputs, the key of every planned part. Computed once while deciding a stage's
//! state and handed to the run that follows.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Instant;

use super::{guard, Engine};
use crate::dataset::StageCommit;
use crate::error::{Error, Result};
use crate::fingerprint::{hash_str, Components, InputComponent};
use crate::plan::{PlannedStage, Wire};
use crate::stage::{InputSlot, PartInput, StageContext};

/// The key plan of a stage that declares part inputs.
#[derive(Debug, Clone)]
pub(super) struct KeyedParts {
    pub keys: Vec<String>,
    pub labels: Vec<String>,
}

impl KeyedParts {
    fn of(comps: &Components, plan_only: &[&str], inputs: Vec<PartInput>) -> KeyedParts {
        let keys = inputs
            .iter()
            .map(|p| comps.part_key(plan_only, &p.digest))
            .collect();
        let labels = inputs.into_iter().map(|p| p.label).collect();
        KeyedParts { keys, labels }
    }

    /// How far this plan matches what a commit holds: (parts reused, labels of the new ones).
    pub fn reuse_summary(&self, committed: &[String]) -> (usize, Vec<String>) {
        let old: BTreeSet<&str> = committed.iter().map(String::as_str).collect();
        let mut reused = 0;
        let mut new = Vec::new();
        for (k, l) in self.keys.iter().zip(&self.labels) {
            if old.contains(k.as_str()) {
                reused += 1;
            } else {
                new.push(l.clone());
            }
        }
        (reused, new)
    }
}

impl Engine<'_, '_> {
    /// Plans a stage that declares part inputs and returns its part keys; `None` for other
    /// stages. Planning errors are the stage's own (the part loop reports them again).
    pub(super) fn keyed_parts(
        &self,
        st: &PlannedStage,
        ctx: &StageContext,
        comps: &Components,
        verify: bool,
    ) -> Result<Option<KeyedParts>> {
        let t0 = Instant::now();
        let memoize = st.stage.memoize_plan() && !verify;
        let memo_key = crate::plan_memo::memo_key(
            &st.name,
            comps,
            self.store.url(),
            &self.plan.recipe.dir.display().to_string(),
        );
        let plan_only = st.stage.plan_only_params();
        if memoize {
            if let Some(m) = crate::plan_memo::load(&self.store, &st.name, &memo_key) {
                if crate::filehash::unchanged(&m.files) {
                    tracing::debug!(
                        "`{}`: {} part keys from the plan memo ({} files unchanged) in {:.3} s",
                        st.name,
                        m.n,
                        m.files.len(),
                        t0.elapsed().as_secs_f64()
                    );
                    return Ok(Some(KeyedParts::of(comps, plan_only, m.parts)));
                }
            }
        }
        let n = guard(&st.name, None, || st.stage.plan(ctx))?;
        let (inputs, seen) =
            crate::filehash::record(|| guard(&st.name, None, || st.stage.part_inputs(ctx, n)));
        let Some(inputs) = inputs? else {
            return Ok(None);
        };
        tracing::debug!(
            "`{}`: planned {n} part keys in {:.3} s",
            st.name,
            t0.elapsed().as_secs_f64()
        );
        if inputs.len() != n {
            return Err(Error::stage(
                &st.name,
                format!(
                    "declared inputs for {} parts but planned {n} (this is a bug in the stage)",
                    inputs.len()
                ),
            ));
        }
        // Flush hashes of files the stage named while declaring its inputs.
        crate::filehash::save(&self.store);
        if let (true, Some(files)) = (memoize, seen) {
            let memo = crate::plan_memo::Memo {
                key: memo_key,
                n,
                parts: inputs,
                files,
            };
            crate::plan_memo::save(&self.store, &st.name, &memo);
            return Ok(Some(KeyedParts::of(comps, plan_only, memo.parts)));
        }
        Ok(Some(KeyedParts::of(comps, plan_only, inputs)))
    }

    /// The part keys planned for `name` while its state was decided, if they still fit the
    /// fingerprint and part count the run arrived at.
    pub(super) fn take_planned(&self, name: &str, fp: &str, n_parts: usize) -> Option<KeyedParts> {
        self.planned
            .lock()
            .expect("planned keys")
            .remove(name)
            .filter(|(f, k)| f == fp && k.keys.len() == n_parts)
            .map(|(_, k)| k)
    }

    /// Fingerprint components of `st` given the commits of its upstream stages.
    pub(super) fn components(
        &self,
        st: &PlannedStage,
        commits: &HashMap<String, StageCommit>,
    ) -> Result<Components> {
        let mut inputs = BTreeMap::new();
        for (slot, wire) in &st.inputs {
            let content = self.input_content(st, slot, wire, commits)?;
            inputs.insert(
                slot.clone(),
                InputComponent {
                    from: wire.describe(),
                    content,
                },
            );
        }
        Ok(Components {
            kind: st.kind.kind().to_string(),
            version: st.kind.version(),
            params: st.params.clone(),
            inputs,
            files: self.external_files(st)?,
            seed: if st.kind.uses_seed() {
                self.plan.recipe.seed
            } else {
                None
            },
            extra: st.stage.extra_fingerprint(&self.plan.recipe.dir),
            parts: None,
        })
    }

    /// The content of input `slot` of `st` as its fingerprint counts it.
    fn input_content(
        &self,
        st: &PlannedStage,
        slot: &str,
        wire: &Wire,
        commits: &HashMap<String, StageCommit>,
    ) -> Result<String> {
        match wire {
            Wire::Stage { stage, output } => {
                let c = commits.get(stage).ok_or_else(|| {
                    Error::stage(
                        &st.name,
                        format!("input `{slot}`: stage `{stage}` is not committed"),
                    )
                })?;
                if !c.outputs.contains_key(output) {
                    return Err(Error::stage(
                        &st.name,
                        format!("input `{slot}`: commit of `{stage}` has no output `{output}`"),
                    ));
                }
                // The upstream content, not its fingerprint, and only what the slot reads: a
                // stage that reran with the same output (or the same artifacts this slot
                // reads) leaves this one fresh.
                Ok(InputSlot::reads_of(st.kind.inputs(), slot).content(c, output))
            }
            Wire::Path { written, resolved } => self.hash_file(resolved).map_err(|e| {
                Error::stage(
                    &st.name,
                    format!("input `{slot}`: cannot read `{written}`: {e}"),
                )
            }),
        }
    }

    /// The content of each file the params of `st` name, by label.
    fn external_files(&self, st: &PlannedStage) -> Result<BTreeMap<String, InputComponent>> {
        let mut files = BTreeMap::new();
        for f in st.stage.external_files() {
            let resolved = if std::path::Path::new(&f.path).is_absolute() {
                std::path::PathBuf::from(&f.path)
            } else {
                self.plan.recipe.dir.join(&f.path)
            };
            if f.optional && !resolved.is_file() {
                continue;
            }
            let content = self.hash_file(&resolved).map_err(|e| {
                Error::stage(&st.name, format!("file `{}`: cannot read it: {e}", f.path))
            })?;
            files.insert(
                f.label.clone(),
                InputComponent {
                    from: f.path.clone(),
                    content,
                },
            );
        }
        Ok(files)
    }

    fn hash_file(&self, p: &std::path::Path) -> std::io::Result<String> {
        crate::filehash::hash_path(p)
    }

    /// The components of `st` with, for stages that declare part inputs, their part keys
    /// folded in. A stage that cannot plan (a bad input) gets `Err` as its key plan; it is
    /// then stale and the run reports the error from the stage itself.
    pub(super) fn planned_components(
        &self,
        st: &PlannedStage,
        commits: &HashMap<String, StageCommit>,
        verify: bool,
    ) -> Result<(Components, Result<Option<KeyedParts>>)> {
        let mut comps = self.components(st, commits)?;
        let inputs = self.stage_inputs(st, commits);
        let fp = comps.fingerprint();
        let ctx = self.context(st, &fp, &inputs, false);
        let keyed = self.keyed_parts(st, &ctx, &comps, verify);
        match &keyed {
            Ok(Some(k)) => {
                comps.parts = Some(hash_str(&k.keys.join("\n")));
                self.planned
                    .lock()
                    .expect("planned keys")
                    .insert(st.name.clone(), (comps.fingerprint(), k.clone()));
            }
            Ok(None) => {}
            Err(e) => comps.parts = Some(hash_str(&format!("unplannable: {e}"))),
        }
        Ok((comps, keyed))
    }
}
