//! The executor: decides which stages are fresh, runs the rest part by part, commits.
//!
//! Protocol for one stage (see `dataset` for the layout):
//! 1. fingerprint = hash(kind, VERSION, resolved params, the *content* of each input (an
//!    upstream output's content hash with its stage's artifacts, or a file's content), external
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

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Instant;

use bytes::Bytes;
use indexmap::IndexMap;
use serde::Serialize;
use serde_json::Value;

use crate::dataset::{
    commit_key, content_hash, encode_parquet, fetch_verified, keyed_part_key, part_key,
    read_commit, record_key, Dataset, FileRecord, OutputRecord, PartRecord, StageCommit,
    META_STAGE,
};
use crate::error::{Error, Result};
use crate::fingerprint::{hash_bytes, hash_str, Components, InputComponent};
use crate::lock::{now_unix, Lock};
use crate::plan::{Plan, PlannedStage, Wire};
use crate::progress::Progress;
use crate::stage::{Input, PartInput, StageContext};
use crate::store::{ObjectInfo, Store};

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

/// The state of one stage relative to the recipe.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum State {
    Fresh,
    Stale {
        reasons: Vec<String>,
    },
    Partial {
        done: usize,
        of: usize,
    },
    /// Not committed, but the stage holds resumable state of its own (`train` checkpoints).
    Resumes {
        note: String,
    },
    Missing,
    /// An upstream stage is not fresh; this one is decided after it runs.
    Pending {
        upstream: String,
    },
}

impl State {
    pub fn label(&self) -> &'static str {
        match self {
            State::Fresh => "fresh",
            State::Stale { .. } => "stale",
            State::Partial { .. } | State::Resumes { .. } => "partial",
            State::Missing => "missing",
            State::Pending { .. } => "pending",
        }
    }
    pub fn detail(&self) -> String {
        match self {
            State::Fresh => String::new(),
            State::Stale { reasons } => reasons.join("; "),
            State::Partial { done, of } => format!("{done} of {of} parts recorded"),
            State::Resumes { note } => note.clone(),
            State::Missing => "never run".into(),
            State::Pending { upstream } => format!("upstream `{upstream}` is not fresh"),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageStatus {
    pub stage: String,
    pub kind: String,
    #[serde(flatten)]
    pub state: State,
    /// Rows per output of the commit, when one exists.
    pub rows: BTreeMap<String, u64>,
    pub parts: usize,
    /// Content hash per output of the commit (equal hashes = identical datasets).
    pub content: BTreeMap<String, String>,
    pub fingerprint: Option<String>,
    /// Shard runs holding a live lock on the workdir (shown for partial or missing stages).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards_running: Option<usize>,
}

/// What happened to one stage in a run.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Action {
    /// Ran (or would run, in a dry run) because of `reason`: `parts_run` computed,
    /// `parts_reused` taken from earlier parts with the same key.
    Ran {
        reason: String,
        parts_run: usize,
        #[serde(default)]
        parts_reused: usize,
        parts: usize,
        seconds: f64,
    },
    Fresh,
    /// Not selected by `--only` / `--from`.
    NotSelected,
    /// Sharded run: this shard's parts are done; the commit waits for an unsharded run.
    ShardDone {
        parts_run: usize,
        committed: usize,
        parts: usize,
    },
    /// Could not run: an input is not committed.
    Waiting {
        on: String,
    },
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub stage: String,
    #[serde(flatten)]
    pub action: Action,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub dry_run: bool,
    pub stages: Vec<StageReport>,
    pub seconds: f64,
}

impl RunReport {
    pub fn ran(&self) -> Vec<&str> {
        self.stages
            .iter()
            .filter(|s| matches!(s.action, Action::Ran { .. } | Action::ShardDone { .. }))
            .map(|s| s.stage.as_str())
            .collect()
    }
}

pub struct Engine<'p, 'r> {
    pub plan: &'p Plan<'r>,
    pub store: Store,
    pub progress: Progress,
    /// Part keys planned while deciding a stage's state, by stage and fingerprint: the run
    /// that follows uses them instead of hashing every named file a second time.
    planned: std::sync::Mutex<HashMap<String, (String, KeyedParts)>>,
}

/// The key plan of a stage that declares part inputs.
#[derive(Debug, Clone)]
struct KeyedParts {
    keys: Vec<String>,
    labels: Vec<String>,
}

/// How far a keyed stage's new plan matches what its commit holds: (parts reused, labels of
/// the new ones).
fn reuse_summary(planned: &KeyedParts, committed: &[String]) -> (usize, Vec<String>) {
    let old: BTreeSet<&str> = committed.iter().map(String::as_str).collect();
    let mut reused = 0;
    let mut new = Vec::new();
    for (k, l) in planned.keys.iter().zip(&planned.labels) {
        if old.contains(k.as_str()) {
            reused += 1;
        } else {
            new.push(l.clone());
        }
    }
    (reused, new)
}

/// `3 parts reused, 1 new: scene room004` (at most three labels named).
fn reuse_reason(reused: usize, new: &[String]) -> String {
    let mut s = format!(
        "{reused} part{} reused, {} new",
        if reused == 1 { "" } else { "s" },
        new.len()
    );
    if !new.is_empty() {
        let shown: Vec<&str> = new.iter().take(3).map(String::as_str).collect();
        s.push_str(&format!(": {}", shown.join(", ")));
        if new.len() > 3 {
            s.push_str(&format!(" and {} more", new.len() - 3));
        }
    }
    s
}

/// Result of checking a commit's files against one listing of the stage folder.
fn integrity(store: &Store, commit: &StageCommit, verify: bool) -> Result<Vec<String>> {
    let listed: HashMap<String, ObjectInfo> = store
        .list(&commit.stage)?
        .into_iter()
        .map(|o| (o.key.clone(), o))
        .collect();
    let mut problems = Vec::new();
    for f in commit.all_files() {
        match listed.get(&f.key) {
            None => problems.push(format!("`{}` is missing", f.key)),
            Some(o) if o.size != f.bytes => problems.push(format!(
                "`{}` is {} bytes, committed {} (truncated or replaced)",
                f.key, o.size, f.bytes
            )),
            Some(o) => {
                let tag_changed = o.e_tag.is_some() && f.e_tag.is_some() && o.e_tag != f.e_tag;
                if (verify || tag_changed) && fetch_verified(store, f).is_err() {
                    problems.push(format!(
                        "`{}`: content hash mismatch (corrupted or modified)",
                        f.key
                    ));
                }
            }
        }
    }
    Ok(problems)
}

/// Every readable part record of `stage`, by index (an unreadable record counts as absent:
/// its part is redone).
fn all_records(store: &Store, stage: &str) -> Result<BTreeMap<usize, PartRecord>> {
    let listed = store.list(&format!("{stage}/_parts"))?;
    records_listed(store, stage, listed.iter())
}

/// The part records among `listed` (a listing of the stage's folder, made once per run: a
/// stage of 3,000 parts costs 0.1 s a listing).
fn records_listed<'a>(
    store: &Store,
    stage: &str,
    listed: impl Iterator<Item = &'a ObjectInfo>,
) -> Result<BTreeMap<usize, PartRecord>> {
    let prefix = format!("{stage}/_parts/");
    let idx: Vec<usize> = listed
        .filter(|o| o.key.starts_with(&prefix))
        .filter_map(|o| {
            o.key
                .rsplit('/')
                .next()
                .and_then(|f| f.strip_prefix("part-"))
                .and_then(|f| f.strip_suffix(".json"))
                .and_then(|n| n.parse::<usize>().ok())
        })
        .collect();
    let keys: Vec<String> = idx.iter().map(|&i| record_key(stage, i)).collect();
    let bytes = store.get_many(&keys)?;
    Ok(idx
        .into_iter()
        .zip(bytes)
        .filter_map(|(i, b)| Some((i, crate::dataset::parse_record(&b?)?)))
        .collect())
}

/// True when the record's files are all present and unchanged (per `listed`).
fn part_intact(
    store: &Store,
    rec: &PartRecord,
    listed: &HashMap<String, ObjectInfo>,
    verify: bool,
) -> bool {
    rec.outputs
        .values()
        .chain(rec.artifacts.iter())
        .all(|f| match listed.get(&f.key) {
            None => false,
            Some(o) if o.size != f.bytes => false,
            Some(o) => {
                let tag_changed = o.e_tag.is_some() && f.e_tag.is_some() && o.e_tag != f.e_tag;
                if verify || tag_changed {
                    fetch_verified(store, f).is_ok()
                } else {
                    true
                }
            }
        })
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

    fn hash_file(&self, p: &std::path::Path) -> std::io::Result<String> {
        crate::filehash::hash_path(p)
    }

    /// What stage code sees while planning and running.
    fn context<'a>(
        &'a self,
        stage: &'a str,
        fingerprint: &'a str,
        inputs: &'a IndexMap<String, Input>,
        force: bool,
    ) -> StageContext<'a> {
        StageContext {
            stage,
            recipe_dir: &self.plan.recipe.dir,
            seed: self.plan.recipe.seed,
            fingerprint,
            store: &self.store,
            inputs,
            progress: &self.progress,
            force,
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

    /// Plans a stage that declares part inputs and returns its part keys; `None` for other
    /// stages. Planning errors are the stage's own (the part loop reports them again).
    fn keyed_parts(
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
        let keyed = |inputs: Vec<PartInput>| {
            let keys = inputs
                .iter()
                .map(|p| comps.part_key(plan_only, &p.digest))
                .collect();
            let labels = inputs.into_iter().map(|p| p.label).collect();
            KeyedParts { keys, labels }
        };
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
                    return Ok(Some(keyed(m.parts)));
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
            return Ok(Some(keyed(memo.parts)));
        }
        Ok(Some(keyed(inputs)))
    }

    /// Fingerprint components of `st` given the commits of its upstream stages.
    fn components(
        &self,
        st: &PlannedStage,
        commits: &HashMap<String, StageCommit>,
    ) -> Result<Components> {
        let mut inputs = BTreeMap::new();
        for (slot, wire) in &st.inputs {
            let content = match wire {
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
                    // The upstream content, not its fingerprint: a stage that reran with the
                    // same output leaves this one fresh.
                    c.output_content(output)
                }
                Wire::Path { written, resolved } => self.hash_file(resolved).map_err(|e| {
                    Error::stage(
                        &st.name,
                        format!("input `{slot}`: cannot read `{written}`: {e}"),
                    )
                })?,
            };
            inputs.insert(
                slot.clone(),
                InputComponent {
                    from: wire.describe(),
                    content,
                },
            );
        }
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
        Ok(Components {
            kind: st.kind.kind().to_string(),
            version: st.kind.version(),
            params: st.params.clone(),
            inputs,
            files,
            seed: if st.kind.uses_seed() {
                self.plan.recipe.seed
            } else {
                None
            },
            extra: st.stage.extra_fingerprint(&self.plan.recipe.dir),
            parts: None,
        })
    }

    /// The components of `st` with, for stages that declare part inputs, their part keys
    /// folded in. A stage that cannot plan (a bad input) gets `Err` as its key plan; it is
    /// then stale and the run reports the error from the stage itself.
    fn planned_components(
        &self,
        st: &PlannedStage,
        commits: &HashMap<String, StageCommit>,
        verify: bool,
    ) -> Result<(Components, Result<Option<KeyedParts>>)> {
        let mut comps = self.components(st, commits)?;
        let inputs = self.stage_inputs(st, commits);
        let fp = comps.fingerprint();
        let ctx = self.context(&st.name, &fp, &inputs, false);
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

    /// State of `st` given the fresh commits of the stages before it.
    fn state_of(
        &self,
        st: &PlannedStage,
        fresh: &HashMap<String, StageCommit>,
        verify: bool,
    ) -> Result<(State, Option<StageCommit>, Option<Components>)> {
        let commit = read_commit(&self.store, &st.name)?;
        if let Some(up) = st.upstream().into_iter().find(|u| !fresh.contains_key(u)) {
            return Ok((State::Pending { upstream: up }, commit, None));
        }
        let (comps, keyed) = self.planned_components(st, fresh, verify)?;
        let fp = comps.fingerprint();
        if let Some(c) = &commit {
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
                    let (reused, new) = reuse_summary(k, &c.part_keys);
                    if reasons.is_empty() && !new.is_empty() {
                        reasons.push(
                            "what its parts read changed (input rows or file contents)".into(),
                        );
                    }
                    reasons.push(reuse_reason(reused, &new));
                }
                Ok(None) => {}
                Err(e) => reasons.push(format!("cannot plan its parts: {e}")),
            }
            if reasons.is_empty() {
                reasons.push("fingerprint changed".into());
            }
            if let Some(note) = st.stage.resume_note(&self.store, &st.name, &fp) {
                reasons.push(note);
            }
            return Ok((State::Stale { reasons }, commit, Some(comps)));
        }
        // No commit: count parts already recorded under this fingerprint.
        let records = all_records(&self.store, &st.name)?;
        let done: Vec<&PartRecord> = records.values().filter(|r| r.fingerprint == fp).collect();
        if let Some(r) = done.first() {
            return Ok((
                State::Partial {
                    done: done.len(),
                    of: r.n_parts,
                },
                None,
                Some(comps),
            ));
        }
        if let Some(note) = st.stage.resume_note(&self.store, &st.name, &fp) {
            return Ok((State::Resumes { note }, None, Some(comps)));
        }
        Ok((State::Missing, None, Some(comps)))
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
        let _lock = if opts.dry_run {
            None
        } else {
            Some(Lock::acquire(&self.store, opts.shard)?)
        };
        // Commits downstream stages may read: fresh ones, and for unselected stages whatever
        // is committed (a stale unselected input is used as it is, with a warning).
        let mut usable: HashMap<String, StageCommit> = HashMap::new();
        // Stages that (would) produce new output in this run.
        let mut changed: BTreeSet<String> = BTreeSet::new();
        let mut reports = Vec::new();
        for st in &self.plan.stages {
            let name = st.name.clone();
            let report = |action| StageReport {
                stage: name.clone(),
                action,
            };
            if let Some(up) = st
                .upstream()
                .into_iter()
                .find(|u| !(usable.contains_key(u) || (opts.dry_run && changed.contains(u))))
            {
                if selected.contains(&st.name) || opts.dry_run {
                    tracing::warn!(
                        "stage `{}`: waiting for `{up}`, which is not committed",
                        st.name
                    );
                }
                reports.push(report(Action::Waiting { on: up }));
                continue;
            }
            if opts.dry_run {
                if let Some(up) = st.upstream().into_iter().find(|u| changed.contains(u)) {
                    if selected.contains(&st.name) {
                        let reason = format!("upstream `{up}` reruns first");
                        eprintln!("would run `{}`: {reason}", st.name);
                        changed.insert(st.name.clone());
                        reports.push(report(Action::Ran {
                            reason,
                            parts_run: 0,
                            parts_reused: 0,
                            parts: 0,
                            seconds: 0.0,
                        }));
                    } else {
                        reports.push(report(Action::NotSelected));
                    }
                    continue;
                }
            }
            let (state, commit, comps) = self.state_of(st, &usable, opts.verify)?;
            if !selected.contains(&st.name) {
                if let Some(c) = commit {
                    if state != State::Fresh {
                        tracing::warn!(
                            "stage `{}` is {} ({}) but not selected: downstream stages read its committed output",
                            st.name,
                            state.label(),
                            state.detail()
                        );
                    }
                    usable.insert(st.name.clone(), c);
                }
                reports.push(report(Action::NotSelected));
                continue;
            }
            if state == State::Fresh && !opts.force {
                tracing::info!("`{}`: fresh", st.name);
                usable.insert(st.name.clone(), commit.expect("fresh has a commit"));
                reports.push(report(Action::Fresh));
                continue;
            }
            let reason = if opts.force && state == State::Fresh {
                "forced".to_string()
            } else {
                format!("{}: {}", state.label(), state.detail())
            };
            let comps = comps.expect("non-pending stage has components");
            if opts.dry_run {
                eprintln!("would run `{}`: {reason}", st.name);
                changed.insert(st.name.clone());
                reports.push(report(Action::Ran {
                    reason,
                    parts_run: 0,
                    parts_reused: 0,
                    parts: 0,
                    seconds: 0.0,
                }));
                continue;
            }
            tracing::info!("`{}`: running ({reason})", st.name);
            if crate::signals::stop_requested() {
                return Err(Error::Interrupted(format!(
                    "stopped by SIGTERM before stage `{name}`; every committed stage and recorded part stays: rerun (or requeue) to go on"
                )));
            }
            match self.execute(st, comps, commit.is_some(), &usable, opts, _lock.as_ref())? {
                Executed::Committed(c, parts_run, parts_reused, secs) => {
                    let c = *c;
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
                    usable.insert(st.name.clone(), c);
                    changed.insert(st.name.clone());
                    reports.push(report(Action::Ran {
                        reason,
                        parts_run,
                        parts_reused,
                        parts,
                        seconds: secs,
                    }));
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
                    reports.push(report(Action::ShardDone {
                        parts_run,
                        committed,
                        parts,
                    }));
                }
            }
        }
        let report = RunReport {
            dry_run: opts.dry_run,
            stages: reports,
            seconds: t0.elapsed().as_secs_f64(),
        };
        let ran = report.ran().len();
        let fresh = report
            .stages
            .iter()
            .filter(|s| matches!(s.action, Action::Fresh))
            .count();
        if opts.dry_run {
            if ran == 0 {
                eprintln!("nothing would run: all selected stages are fresh");
            }
        } else if ran == 0 {
            tracing::info!(
                "nothing to do: {fresh} stages fresh ({:.3} s)",
                report.seconds
            );
        } else {
            let sharded = report
                .stages
                .iter()
                .filter(|s| matches!(s.action, Action::ShardDone { .. }))
                .count();
            let note = if sharded > 0 {
                format!(" ({sharded} sharded: not committed yet)")
            } else {
                String::new()
            };
            tracing::info!(
                "done: {ran} stages ran{note}, {fresh} fresh ({:.2} s)",
                report.seconds
            );
        }
        Ok(report)
    }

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
        let started = now_unix();
        let fp = comps.fingerprint();
        let name = st.name.as_str();
        // The old commit stays valid until the first new record overwrites its files: a stage
        // that fails in `plan` or in its first part (a bad manifest row, say) loses nothing
        // that was committed.
        let mut old_commit_live = had_commit;
        let inputs = self.stage_inputs(st, usable);
        let ctx = self.context(name, &fp, &inputs, opts.force);
        let n_parts = guard(name, None, || st.stage.plan(&ctx))?;
        let known = self
            .planned
            .lock()
            .expect("planned keys")
            .remove(name)
            .filter(|(f, k)| *f == fp && k.keys.len() == n_parts);
        let keyed = match known {
            Some((_, k)) => Some(k),
            None => self.keyed_parts(st, &ctx, &comps, opts.verify)?,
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
        // Parts of any earlier record (the previous commit, a partial run under another
        // fingerprint) by key, when their files are intact: these need not run again.
        let mut by_key: HashMap<&str, &PartRecord> = HashMap::new();
        if keyed.is_some() {
            for r in earlier.values() {
                if let Some(k) = &r.key {
                    if !by_key.contains_key(k.as_str())
                        && part_intact(&self.store, r, &listed, opts.verify)
                    {
                        by_key.insert(k.as_str(), r);
                    }
                }
            }
        }
        let key_of = |i: usize| keyed.as_ref().map(|k| k.keys[i].clone());
        let mine = |i: usize| opts.shard.map(|(s, n)| i % n == s).unwrap_or(true);
        let mut records: Vec<Option<PartRecord>> = Vec::with_capacity(n_parts);
        let mut reuse: Vec<(usize, PartRecord)> = Vec::new();
        for i in 0..n_parts {
            let done = earlier
                .get(&i)
                .filter(|r| {
                    r.fingerprint == fp && r.n_parts == n_parts && r.part == i && r.key == key_of(i)
                })
                .filter(|r| part_intact(&self.store, r, &listed, opts.verify))
                .cloned();
            if done.is_none() && mine(i) {
                if let Some(r) = key_of(i).and_then(|k| by_key.get(k.as_str()).copied()) {
                    reuse.push((
                        i,
                        PartRecord {
                            fingerprint: fp.clone(),
                            part: i,
                            n_parts,
                            reused: true,
                            ..r.clone()
                        },
                    ));
                }
            }
            records.push(done);
        }
        let reused_now: BTreeSet<usize> = reuse.iter().map(|(i, _)| *i).collect();
        let todo: Vec<usize> = (0..n_parts)
            .filter(|i| records[*i].is_none() && !reused_now.contains(i))
            .filter(|i| mine(*i))
            .collect();
        drop(by_key);
        let parts_reused = reuse.len();
        if parts_reused > 0 {
            tracing::info!("`{name}`: reusing {parts_reused} of {n_parts} parts (same inputs as earlier parts)");
        }
        let t_reuse = Instant::now();
        if !reuse.is_empty() && old_commit_live {
            self.store.delete(&commit_key(name))?;
            old_commit_live = false;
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
            records[i] = Some(rec);
        }
        if parts_reused > 0 {
            tracing::debug!(
                "`{name}`: wrote {parts_reused} reused parts' records in {:.3} s",
                t_reuse.elapsed().as_secs_f64()
            );
        }
        let bar = self
            .progress
            .bar(&format!("{name} "), todo.len() as u64, "parts");
        let declared: Vec<String> = st.outputs.iter().map(|o| o.name.clone()).collect();
        // Between parts: a lost lock or SIGTERM stops the run; what is recorded stays.
        let may_go_on = |records: &[Option<PartRecord>], next: Option<usize>| -> Result<()> {
            if let Some(msg) = lock.and_then(|l| l.lost()) {
                return Err(Error::Locked(msg));
            }
            if crate::signals::stop_requested() {
                let recorded = records.iter().filter(|r| r.is_some()).count();
                let at = next
                    .map(|i| format!("before part {i}"))
                    .unwrap_or_else(|| "before its commit".into());
                return Err(Error::Interrupted(format!(
                    "stage `{name}`: stopped by SIGTERM {at}: {recorded} of {n_parts} parts recorded, none lost; rerun (or requeue) to go on"
                )));
            }
            Ok(())
        };
        for &i in &todo {
            may_go_on(&records, Some(i))?;
            let tp = Instant::now();
            let out = match guard(name, Some(i), || st.stage.run_part(&ctx, i, n_parts)) {
                Ok(out) => out,
                // The scheduler signals every process of the job: a part's child process
                // (a `command` stage's program) dies of the same SIGTERM. That part is
                // abandoned, not failed; it was never recorded, so the next run redoes it.
                Err(e) if crate::signals::stop_requested() => {
                    let recorded = records.iter().filter(|r| r.is_some()).count();
                    return Err(Error::Interrupted(format!(
                        "stage `{name}`: stopped by SIGTERM; part {i}, in flight, was abandoned ({e}); {recorded} of {n_parts} parts recorded, none lost; rerun (or requeue) to go on"
                    )));
                }
                Err(e) => return Err(e),
            };
            if old_commit_live {
                self.store.delete(&commit_key(name))?;
                old_commit_live = false;
            }
            for k in out.tables.keys() {
                if !declared.contains(k) {
                    return Err(Error::stage(
                        name,
                        format!("part {i}: produced undeclared output `{k}`"),
                    ));
                }
            }
            let key = key_of(i);
            let mut outputs = BTreeMap::new();
            for o in &declared {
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
            for (rel, bytes) in out.artifacts {
                artifacts.push(self.put_artifact(name, &rel, bytes)?);
            }
            let rec = PartRecord {
                fingerprint: fp.clone(),
                part: i,
                n_parts,
                outputs,
                artifacts,
                summary: out.summary,
                seconds: tp.elapsed().as_secs_f64(),
                key,
                reused: false,
            };
            self.store.put(
                &record_key(name, i),
                Bytes::from(serde_json::to_vec_pretty(&rec).expect("record serializes")),
            )?;
            records[i] = Some(rec);
            bar.inc(1);
        }
        bar.finish_and_clear();
        let t_commit = Instant::now();
        crate::filehash::save(&self.store);
        let committed = records.iter().filter(|r| r.is_some()).count();
        may_go_on(&records, None)?;
        if opts.shard.is_some() {
            return Ok(Executed::ShardDone {
                parts_run: todo.len(),
                committed,
                parts: n_parts,
            });
        }
        if old_commit_live {
            // Every part was already recorded (e.g. a repaired commit): replace it below.
            self.store.delete(&commit_key(name))?;
        }
        let records: Vec<PartRecord> = records
            .into_iter()
            .map(|r| r.expect("unsharded run fills every part"))
            .collect();
        let assembled: IndexMap<String, Dataset> = declared
            .iter()
            .map(|o| {
                let parts: Vec<FileRecord> = records.iter().map(|r| r.outputs[o].clone()).collect();
                let record = OutputRecord {
                    rows: parts.iter().map(|p| p.rows).sum(),
                    content: content_hash(&parts),
                    parts,
                };
                (o.clone(), Dataset::new(&self.store, name, o, record))
            })
            .collect();
        guard(name, None, || st.stage.check_parts(&ctx, &assembled))?;
        let summaries: Vec<Value> = records.iter().map(|r| r.summary.clone()).collect();
        let crate::stage::Finished {
            artifacts: finish_artifacts,
            summary,
        } = guard(name, None, || st.stage.finish(&ctx, &summaries))?;
        let mut artifacts: Vec<FileRecord> = records
            .iter()
            .flat_map(|r| r.artifacts.iter().cloned())
            .collect();
        for (rel, bytes) in finish_artifacts {
            artifacts.push(self.put_artifact(name, &rel, bytes)?);
        }
        let outputs: IndexMap<String, OutputRecord> =
            assembled.into_iter().map(|(o, d)| (o, d.record)).collect();
        let commit = StageCommit {
            ott3r_version: env!("CARGO_PKG_VERSION").to_string(),
            stage: name.to_string(),
            kind: st.kind.kind().to_string(),
            fingerprint: fp,
            components: comps,
            n_parts,
            outputs,
            artifacts,
            summary,
            started_unix: started,
            seconds: t0.elapsed().as_secs_f64(),
            parts_run: todo.len(),
            parts_reused,
            part_keys: keyed.map(|k| k.keys).unwrap_or_default(),
        };
        self.remove_leftovers(&commit, &listed)?;
        self.store.put(
            &commit_key(name),
            Bytes::from(serde_json::to_vec_pretty(&commit).expect("commit serializes")),
        )?;
        let secs = t0.elapsed().as_secs_f64();
        tracing::debug!(
            "`{name}`: committed in {:.3} s (stat cache, checks, leftovers, commit file)",
            t_commit.elapsed().as_secs_f64()
        );
        Ok(Executed::Committed(
            Box::new(commit),
            todo.len(),
            parts_reused,
            secs,
        ))
    }

    fn put_artifact(&self, stage: &str, rel: &str, bytes: Bytes) -> Result<FileRecord> {
        crate::stage::store_artifact(&self.store, stage, rel, bytes)
    }

    /// Deletes files of older runs that the new commit does not list (parts beyond the new
    /// part count, outputs that no longer exist). `_work/` is the stage's own scratch space.
    /// Deletes what `listed` (the stage's folder before this run wrote anything) holds that
    /// the new commit does not name; files this run wrote are all named by it.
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
