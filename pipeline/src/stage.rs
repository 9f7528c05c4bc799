//! The stage contract and the registry of stage kinds.
//!
//! A *kind* (e.g. `command`, `teacher`) is registered once; a recipe instantiates it as named
//! stages with typed params. Implement [`TypedStage`] and register it with
//! [`Registry::register`]:
//!
//! - `KIND` is the name recipes use; bump `VERSION` whenever the output's meaning changes
//!   (it is part of the fingerprint, so committed outputs go stale).
//! - `OUTPUTS` declares the outputs and their columns (the schema function the writer uses and
//!   a meaning per column), so a kind is documented without params (`ott3r kinds KIND`,
//!   `docs/reference/`); [`Stage::outputs`] returns [`OutputDecl::from_slots`] of them.
//! - `Params` is deserialized with `deny_unknown_fields`; every default is documented on the
//!   field (the docs become the recipe JSON schema). The params are serialized back into the
//!   fingerprint, so defaults are recorded explicitly.
//! - [`Stage::plan`] returns the number of parts from the inputs alone (every shard of a
//!   sharded run must get the same answer), then [`Stage::run_part`] is called for each part
//!   not yet committed, in any order, possibly in different processes and machines. A part
//!   must depend only on the inputs, params, seed and its index: that is what makes resume
//!   and sharding give byte-identical datasets.
//! - Errors travel as [`StageError`]; the part in flight is discarded and nothing committed
//!   is touched. Dropping a stage mid-part (kill) is always safe: the engine writes each part
//!   under its final name only when complete, then its record.

use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use indicatif::ProgressBar;
use schemars::{JsonSchema, Schema, SchemaGenerator};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use crate::dataset::{Dataset, FileRecord, Table};
use crate::error::Error;
use crate::progress::Progress;
use crate::store::Store;

/// A named input of a kind: `InputSlot::new("samples", true, "...")`, with
/// [`InputSlot::reading`] for a slot that reads less than its input's whole output.
#[derive(Debug, Clone, Copy)]
pub struct InputSlot {
    pub name: &'static str,
    pub required: bool,
    /// What the slot accepts and means (shown by `ott3r kinds` and in the schema).
    pub doc: &'static str,
    /// What of the input's stage the slot reads: exactly that counts in the consumer's
    /// fingerprint and in [`StageContext::input_content`].
    pub reads: Reads,
}

impl InputSlot {
    /// A slot that reads its input's whole output ([`Reads::Output`]).
    pub const fn new(name: &'static str, required: bool, doc: &'static str) -> InputSlot {
        InputSlot {
            name,
            required,
            doc,
            reads: Reads::Output,
        }
    }
    /// The same slot, reading `reads` of its input.
    pub const fn reading(self, reads: Reads) -> InputSlot {
        InputSlot {
            name: self.name,
            required: self.required,
            doc: self.doc,
            reads,
        }
    }
    /// What slot `name` of a kind with `slots` reads (a `*` slot's declaration for any name;
    /// the whole output for a name no slot declares).
    pub fn reads_of(slots: &[InputSlot], name: &str) -> Reads {
        slots
            .iter()
            .find(|s| s.name == name)
            .or_else(|| slots.iter().find(|s| s.name == "*"))
            .map_or(Reads::Output, |s| s.reads)
    }
}

/// What a consumer reads of an input stage. A consumer whose content is only part of what
/// its input stage commits keys on only that part, so a rerun upstream that changes the
/// rest leaves it fresh (early cutoff): a `teacher` reading a `train` stage's weights is not
/// recomputed when only the training log's timings differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reads {
    /// The dataset's rows and every artifact of its stage (a stage cannot say which of its
    /// artifacts go with which output, so all of them count).
    Output,
    /// Only these artifacts of the input's stage, named relative to its folder
    /// (`student.safetensors`); not the dataset's rows.
    Artifacts(&'static [&'static str]),
}

impl Reads {
    /// The content of `output` of the stage committed as `commit`, as far as this reads it.
    pub fn content(&self, commit: &crate::dataset::StageCommit, output: &str) -> String {
        match self {
            Reads::Output => commit.output_content(output),
            Reads::Artifacts(names) => commit.artifacts_content(names),
        }
    }
}

/// A named output of a kind, declared on the kind ([`TypedStage::OUTPUTS`]) rather than on a
/// configured stage, so that the kind can be documented without params (`ott3r kinds KIND`,
/// `ott3r docs reference`).
#[derive(Debug, Clone, Copy)]
pub struct OutputSlot {
    pub name: &'static str,
    /// One line: what a row is.
    pub doc: &'static str,
    pub columns: Columns,
}

impl OutputSlot {
    /// The tables it documents: its fixed one, or those some params give.
    pub fn tables(&self) -> Vec<&TableDoc> {
        match &self.columns {
            Columns::Fixed(t) | Columns::Open(t, _) => vec![t],
            Columns::Varies(_, cases) => cases.iter().map(|(_, t)| t).collect(),
        }
    }
}

/// The columns of an output's table.
#[derive(Debug, Clone, Copy)]
pub enum Columns {
    /// Exactly the columns of this table.
    Fixed(TableDoc),
    /// The columns of this table and more that the params or the data decide, described in
    /// words (the train log's one column per loss term).
    Open(TableDoc, &'static str),
    /// Decided by the params, described in words; with the fixed tables some params give
    /// (`command` with `output: dir`), each after the condition it holds under.
    Varies(&'static str, &'static [(&'static str, TableDoc)]),
}

impl Columns {
    /// How the schema of a table written for this output departs from the declaration (a
    /// column missing, added, of another type or nullability); empty when it agrees, and
    /// always for [`Columns::Varies`], whose columns the recipe decides. For tests that run
    /// recipes and check what the kinds wrote against what they document.
    pub fn mismatches(&self, written: &arrow::datatypes::Schema) -> Vec<String> {
        let (declared, exact) = match self {
            Columns::Fixed(t) => ((t.schema)(), true),
            Columns::Open(t, _) => ((t.schema)(), false),
            Columns::Varies(..) => return Vec::new(),
        };
        let text = |f: &arrow::datatypes::Field| {
            let null = if f.is_nullable() { ", nullable" } else { "" };
            format!("`{}` ({}{null})", f.name(), f.data_type())
        };
        let same = |a: &arrow::datatypes::Field, b: &arrow::datatypes::Field| {
            a.name() == b.name()
                && a.data_type() == b.data_type()
                && a.is_nullable() == b.is_nullable()
        };
        let mut out = Vec::new();
        for f in declared.fields() {
            match written.field_with_name(f.name()) {
                Ok(w) if same(w, f) => {}
                Ok(w) => out.push(format!("declared {}, written {}", text(f), text(w))),
                Err(_) => out.push(format!("declared {}, not written", text(f))),
            }
        }
        if exact {
            for w in written.fields() {
                if declared.field_with_name(w.name()).is_err() {
                    out.push(format!("written {}, not declared", text(w)));
                }
            }
            let order = |s: &arrow::datatypes::Schema| -> Vec<String> {
                s.fields().iter().map(|f| f.name().clone()).collect()
            };
            if out.is_empty() && order(&declared) != order(written) {
                out.push(format!(
                    "columns in another order: declared {:?}, written {:?}",
                    order(&declared),
                    order(written)
                ));
            }
        }
        out
    }
}

/// Column meanings: (columns, one line). One entry may cover several columns that each mean
/// the same thing (`fx`, `fy`, `cx`, `cy`), as the hand-written tables used to group them.
pub type ColumnDocs = &'static [(&'static [&'static str], &'static str)];

/// A table layout with the meaning of each of its columns, stated beside the schema function
/// the writer uses. Not as Arrow field metadata: that is written into every Parquet footer, so
/// it would change the bytes (and content hashes) of every committed dataset.
#[derive(Debug, Clone, Copy)]
pub struct TableDoc {
    pub schema: fn() -> arrow::datatypes::SchemaRef,
    /// The meanings; several lists for a table that extends another's (the COLMAP baseline:
    /// eval's columns, then its own).
    pub columns: &'static [ColumnDocs],
    /// Hand-written notes on the table (rules, the codec), as a path from the repository root.
    pub notes: Option<&'static str>,
}

impl TableDoc {
    /// The meaning of column `name` and the index of the entry giving it (columns sharing an
    /// entry share its line).
    pub fn meaning(&self, name: &str) -> Option<(usize, &'static str)> {
        self.columns
            .iter()
            .flat_map(|docs| docs.iter())
            .enumerate()
            .find(|(_, (names, _))| names.contains(&name))
            .map(|(i, (_, doc))| (i, *doc))
    }

    /// What keeps this doc from being complete: a column without a meaning, a meaning for a
    /// column the schema does not have, an empty meaning. Empty when complete.
    pub fn problems(&self) -> Vec<String> {
        let schema = (self.schema)();
        let mut out: Vec<String> = schema
            .fields()
            .iter()
            .filter(|f| self.meaning(f.name()).is_none())
            .map(|f| format!("column `{}` has no meaning", f.name()))
            .collect();
        for (names, doc) in self.columns.iter().flat_map(|docs| docs.iter()) {
            for n in names.iter() {
                if schema.field_with_name(n).is_err() {
                    out.push(format!("meaning of `{n}`, which is not a column"));
                }
            }
            if doc.trim().is_empty() {
                out.push(format!("empty meaning of {names:?}"));
            }
        }
        out
    }
}

/// A named output dataset of a stage.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputDecl {
    pub name: String,
    pub doc: String,
}

impl OutputDecl {
    pub fn new(name: &str, doc: &str) -> OutputDecl {
        OutputDecl {
            name: name.into(),
            doc: doc.into(),
        }
    }

    /// The outputs of a kind's static slots: [`Stage::outputs`] of every kind whose outputs
    /// do not depend on its params (all of ours), so the two cannot disagree.
    pub fn from_slots(slots: &[OutputSlot]) -> Vec<OutputDecl> {
        slots
            .iter()
            .map(|s| OutputDecl::new(s.name, s.doc))
            .collect()
    }
}

/// A file the params name (weights, a CSV, a script) whose content is fingerprinted.
#[derive(Debug, Clone)]
pub struct ExternalFile {
    /// The param it came from, e.g. `weights`.
    pub label: String,
    /// As written (relative paths resolve against the recipe's folder).
    pub path: String,
    /// Fingerprinted only if it exists (for paths guessed from argv); a missing required
    /// file is an error.
    pub optional: bool,
}

pub use crate::error::{Context, StageError, StageResult};

pub use crate::params::ParamError;

/// An input as a stage sees it.
#[derive(Debug, Clone)]
pub enum Input {
    Dataset(Dataset),
    /// An external file or folder (absolute path).
    Path(PathBuf),
}

/// Everything a stage may use while planning, running and finishing.
pub struct StageContext<'a> {
    /// The stage's name in the recipe.
    pub stage: &'a str,
    pub recipe_dir: &'a Path,
    pub seed: Option<u64>,
    pub fingerprint: &'a str,
    pub store: &'a Store,
    pub inputs: &'a IndexMap<String, Input>,
    pub progress: &'a Progress,
    /// `run --force`: the user asked for a recomputation, so a stage that resumes from state
    /// of its own (the `train` stage's checkpoints) must start afresh.
    pub force: bool,
    /// The kind's input slots, for what each reads ([`StageContext::input_content`]).
    pub slots: &'static [InputSlot],
}

impl StageContext<'_> {
    /// The dataset wired to `slot`.
    pub fn dataset(&self, slot: &str) -> StageResult<&Dataset> {
        match self.inputs.get(slot) {
            Some(Input::Dataset(d)) => Ok(d),
            Some(Input::Path(p)) => Err(StageError::new(format!(
                "input `{slot}` must be a stage's dataset, not the path `{}`",
                p.display()
            ))),
            None => Err(StageError::new(format!("input `{slot}` is not connected"))),
        }
    }
    /// The local path wired to `slot`.
    pub fn path(&self, slot: &str) -> StageResult<&Path> {
        match self.inputs.get(slot) {
            Some(Input::Path(p)) => Ok(p),
            Some(Input::Dataset(d)) => Err(StageError::new(format!(
                "input `{slot}` must be a path, not the dataset `{}`",
                d.name()
            ))),
            None => Err(StageError::new(format!("input `{slot}` is not connected"))),
        }
    }
    /// The content of the dataset wired to `slot` as part keys should see it, the same the
    /// engine fingerprints: what the slot reads ([`InputSlot::reads`]), by default its rows
    /// and its stage's artifacts.
    pub fn input_content(&self, slot: &str) -> StageResult<String> {
        let d = self.dataset(slot)?;
        let c = crate::dataset::read_commit(self.store, &d.stage)?.ok_or_else(|| {
            StageError::new(format!(
                "input `{slot}`: stage `{}` is not committed",
                d.stage
            ))
        })?;
        Ok(InputSlot::reads_of(self.slots, slot).content(&c, &d.output))
    }
    /// The kind of the stage whose dataset is wired to `slot` (`train`, `eval`, ...), as its
    /// commit records it: how a stage that takes inputs of several kinds (`report`) tells
    /// them apart without guessing from columns. `None` when the slot holds a path, which no
    /// stage made; an error when the slot is not connected or its stage is not committed.
    pub fn input_kind(&self, slot: &str) -> StageResult<Option<String>> {
        let d = match self.inputs.get(slot) {
            Some(Input::Path(_)) => return Ok(None),
            Some(Input::Dataset(d)) => d,
            None => return Err(StageError::new(format!("input `{slot}` is not connected"))),
        };
        let c = crate::dataset::read_commit(self.store, &d.stage)?.ok_or_else(|| {
            StageError::new(format!(
                "input `{slot}`: stage `{}` is not committed",
                d.stage
            ))
        })?;
        Ok(Some(c.kind))
    }
    /// Resolves a path written in a param against the recipe's folder.
    pub fn resolve(&self, p: &str) -> PathBuf {
        let p = Path::new(p);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.recipe_dir.join(p)
        }
    }
    /// A bar for a stage's own long loop (hidden with `--no-progress` or `-q`).
    pub fn bar(&self, len: u64, unit: &str) -> ProgressBar {
        self.progress.bar(&format!("{} ", self.stage), len, unit)
    }
    /// Writes an artifact now rather than when the part returns, so a stage need not hold
    /// all of a part's files in memory; the part lists the returned record in
    /// [`PartOutput::stored`]. Until the part's record is written the file is uncommitted: a
    /// killed run recomputes the part and overwrites it, and a commit whose files changed is
    /// not trusted (its ETags no longer match).
    pub fn put_artifact(&self, rel: &str, bytes: bytes::Bytes) -> StageResult<FileRecord> {
        // A bad name is the stage's own error; after the check, only the store can fail.
        artifact_key(self.stage, rel)?;
        store_artifact(self.store, self.stage, rel, bytes)
            .map_err(|e| StageError::new(e.to_string()))
    }
    /// [`StageContext::put_artifact`] from a reader, streamed in pieces (files larger than
    /// memory).
    pub fn put_artifact_reader(
        &self,
        rel: &str,
        reader: &mut dyn std::io::Read,
    ) -> StageResult<FileRecord> {
        let key = artifact_key(self.stage, rel)?;
        let (e_tag, blake3, len) = self
            .store
            .put_reader(&key, reader)
            .map_err(|e| StageError::new(e.to_string()))?;
        Ok(FileRecord {
            key,
            rows: 0,
            bytes: len,
            blake3,
            e_tag,
        })
    }
}

/// [`store_artifact`] for each `(rel, bytes)` in order, the records appended to `into`.
pub fn store_artifacts(
    store: &Store,
    stage: &str,
    artifacts: Vec<(String, bytes::Bytes)>,
    into: &mut Vec<FileRecord>,
) -> crate::error::Result<()> {
    for (rel, bytes) in artifacts {
        into.push(store_artifact(store, stage, &rel, bytes)?);
    }
    Ok(())
}

/// Writes artifact `rel` of `stage` and returns its record (what the engine does with a part's
/// [`PartOutput::artifacts`] when the part returns, and [`StageContext::put_artifact`] at once).
pub fn store_artifact(
    store: &Store,
    stage: &str,
    rel: &str,
    bytes: bytes::Bytes,
) -> crate::error::Result<FileRecord> {
    let key = artifact_key(stage, rel).map_err(|e| Error::stage(stage, e.message()))?;
    let blake3 = crate::fingerprint::hash_bytes(&bytes);
    let len = bytes.len() as u64;
    let e_tag = store.put(&key, bytes)?;
    Ok(FileRecord {
        key,
        rows: 0,
        bytes: len,
        blake3,
        e_tag,
    })
}

/// The store key of artifact `rel` of `stage`; names that could escape the stage folder or
/// collide with the engine's own files (`_` prefix) are refused.
pub fn artifact_key(stage: &str, rel: &str) -> StageResult<String> {
    let rel = rel.trim_start_matches('/');
    if rel.starts_with('_') || rel.split('/').any(|s| s == ".." || s.is_empty()) {
        return Err(StageError::new(format!(
            "artifact name `{rel}` is not allowed (no `_` prefix, `..` or empty segments)"
        )));
    }
    Ok(format!("{stage}/{rel}"))
}

/// What one part produced.
#[derive(Debug, Default)]
pub struct PartOutput {
    /// Output name -> rows. Every declared output must be present (possibly empty).
    pub tables: IndexMap<String, Table>,
    /// Artifacts: name relative to the stage folder -> bytes.
    pub artifacts: Vec<(String, bytes::Bytes)>,
    /// Artifacts the part already wrote with [`StageContext::put_artifact`].
    pub stored: Vec<FileRecord>,
    /// Small per-part facts (counts of skipped items ...), kept in the part record and
    /// handed to [`Stage::finish`].
    pub summary: Value,
}

/// What one planned part reads, as its stage declares it (see [`Stage::part_inputs`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PartInput {
    /// Hash of exactly the input rows and file contents the part reads (a
    /// [`crate::fingerprint::Digest`]); with the stage's kind, VERSION, params, seed and external
    /// files it makes the part's key.
    pub digest: String,
    /// What the part covers, for messages (`scene room004`, `samples 16..32 of scene s0007`).
    pub label: String,
}

impl PartOutput {
    /// Sets [`PartOutput::summary`] from a kind's typed part summary.
    pub fn set_summary(&mut self, summary: &impl Serialize) -> StageResult<()> {
        self.summary = serde_json::to_value(summary)
            .map_err(|e| StageError::new(format!("part summary does not serialize: {e}")))?;
        Ok(())
    }
}

/// The part summaries [`Stage::finish`] is handed, read as the kind's typed part summary. A
/// part recorded by an older run may lack a newer key, so `T` should be `#[serde(default)]`.
pub fn part_summaries<T: DeserializeOwned>(parts: &[Value]) -> StageResult<Vec<T>> {
    parts
        .iter()
        .enumerate()
        .map(|(i, v)| {
            T::deserialize(v)
                .map_err(|e| StageError::new(format!("summary of part {i} does not read: {e}")))
        })
        .collect()
}

/// What [`Stage::finish`] produced: artifacts and the summary for `_stage.json`.
#[derive(Debug, Default)]
pub struct Finished {
    /// Artifacts: name relative to the stage folder -> bytes.
    pub artifacts: Vec<(String, bytes::Bytes)>,
    pub summary: Value,
}

impl Finished {
    /// No artifacts and this summary.
    pub fn summary(summary: &impl Serialize) -> StageResult<Finished> {
        let summary = serde_json::to_value(summary)
            .map_err(|e| StageError::new(format!("stage summary does not serialize: {e}")))?;
        Ok(Finished {
            artifacts: Vec::new(),
            summary,
        })
    }
    /// Adds artifact `name` (relative to the stage folder).
    pub fn with_artifact(mut self, name: impl Into<String>, bytes: bytes::Bytes) -> Finished {
        self.artifacts.push((name.into(), bytes));
        self
    }
}

/// A configured stage: a kind with validated params.
pub trait Stage: Send + Sync {
    /// Output datasets; the first is the default one (`inputs: {x: stage}`).
    fn outputs(&self) -> Vec<OutputDecl>;
    /// Files named by params whose content decides the output.
    fn external_files(&self) -> Vec<ExternalFile> {
        Vec::new()
    }
    /// Extra fingerprint material not in params (e.g. environment variable values, a folder
    /// listing). `recipe_dir` resolves relative paths the params name.
    fn extra_fingerprint(&self, _recipe_dir: &Path) -> Value {
        Value::Null
    }
    /// Number of parts; must depend only on the inputs and params.
    fn plan(&self, ctx: &StageContext) -> StageResult<usize>;
    /// Per-part inputs, one per part of [`Stage::plan`] in order, for stages whose parts each
    /// read a known subset of the inputs (a scene's samples, the teacher part a filter part
    /// masks). A part whose key (these inputs plus the stage's kind, VERSION, params, seed and
    /// external files) equals that of a committed part is reused without running, wherever
    /// that part sat before; so a part's output must depend on nothing but its key, not on
    /// its index or on rows it does not declare. `None` (the default): every part is keyed by
    /// the stage fingerprint and its index, and any input change reruns all of them.
    ///
    /// With [`Stage::plan`], this must be a function of the fingerprint components and of the
    /// files it hashes through [`crate::filehash`]: the engine memoizes both on exactly those
    /// (`crate::plan_memo`). A stage that decides its parts from anything else (a file read
    /// directly, the clock) returns `false` from [`Stage::memoize_plan`].
    fn part_inputs(
        &self,
        _ctx: &StageContext,
        _n_parts: usize,
    ) -> StageResult<Option<Vec<PartInput>>> {
        Ok(None)
    }
    /// Whether the engine may reuse this stage's planned parts while its components and the
    /// files its planning hashed are unchanged (see [`Stage::part_inputs`]). Default `true`.
    fn memoize_plan(&self) -> bool {
        true
    }
    /// Resumable state the stage keeps of its own for the run with `fingerprint` (the `train`
    /// stage's checkpoints), for `status`: `Some("resumes at step 300")`.
    fn resume_note(&self, _store: &Store, _stage: &str, _fingerprint: &str) -> Option<String> {
        None
    }
    /// Params that decide only how many parts there are or how the work is split, never what
    /// a part with given inputs produces (`synthetic.scenes`): left out of part keys, so
    /// changing them reuses the parts that stay.
    fn plan_only_params(&self) -> &'static [&'static str] {
        &[]
    }
    /// Checks a rule no single part can see (`ingest`: one image listed in two CSVs), on the
    /// outputs assembled from every part, before `finish` and the commit. Called only by an
    /// unsharded run once every part is recorded; an error leaves the parts recorded (a rerun
    /// reuses them and checks again) and writes no commit.
    fn check_parts(
        &self,
        _ctx: &StageContext,
        _outputs: &IndexMap<String, Dataset>,
    ) -> StageResult<()> {
        Ok(())
    }
    /// Computes part `part` of `n_parts`.
    fn run_part(&self, ctx: &StageContext, part: usize, n_parts: usize) -> StageResult<PartOutput>;
    /// After every part is committed: artifacts and a summary for `_stage.json`. `parts`
    /// holds each part's summary in order. By default the summary is the one part's summary
    /// for a single-part stage, the list of non-null part summaries otherwise.
    fn finish(&self, _ctx: &StageContext, parts: &[Value]) -> StageResult<Finished> {
        let non_null: Vec<Value> = parts.iter().filter(|v| !v.is_null()).cloned().collect();
        let summary = match (parts.len(), non_null.len()) {
            (_, 0) => Value::Null,
            (1, _) => non_null[0].clone(),
            _ => Value::Array(non_null),
        };
        Ok(Finished {
            artifacts: Vec::new(),
            summary,
        })
    }
}

/// A stage kind as the registry holds it (object-safe).
pub trait StageKind: Send + Sync {
    fn kind(&self) -> &'static str;
    fn version(&self) -> u32;
    fn doc(&self) -> &'static str;
    fn inputs(&self) -> &'static [InputSlot];
    fn outputs(&self) -> &'static [OutputSlot];
    fn uses_seed(&self) -> bool;
    fn params_schema(&self, generator: &mut SchemaGenerator) -> Schema;
    /// Validates params; returns the stage and the resolved params (defaults filled in).
    fn configure(&self, params: Value) -> std::result::Result<(Box<dyn Stage>, Value), ParamError>;
}

/// The typed way to write a kind.
pub trait TypedStage: Stage + Sized + 'static {
    const KIND: &'static str;
    const VERSION: u32;
    /// One paragraph: what the stage does.
    const DOC: &'static str;
    const INPUTS: &'static [InputSlot];
    /// The outputs, the default one first, with their columns (documentation without params;
    /// [`Stage::outputs`] normally returns [`OutputDecl::from_slots`] of these).
    const OUTPUTS: &'static [OutputSlot];
    /// Whether the recipe seed is part of the fingerprint (kinds that draw random numbers).
    const USES_SEED: bool = false;
    type Params: DeserializeOwned + Serialize + JsonSchema;
    /// Reads the recipe's `with:` map. By default serde, with the offending key's path; a kind
    /// whose keys depend on a choice (`model: pi3` takes `weights`) reads it with a
    /// [`crate::params::ParamMap`] instead, so a key of another choice is named as such.
    fn parse_params(v: Value) -> std::result::Result<Self::Params, ParamError> {
        crate::params::deserialize(v)
    }
    /// Semantic checks beyond types (ranges, combinations).
    fn new(params: Self::Params) -> std::result::Result<Self, ParamError>;
}

struct Typed<S>(PhantomData<fn() -> S>);

impl<S: TypedStage> StageKind for Typed<S> {
    fn kind(&self) -> &'static str {
        S::KIND
    }
    fn version(&self) -> u32 {
        S::VERSION
    }
    fn doc(&self) -> &'static str {
        S::DOC
    }
    fn inputs(&self) -> &'static [InputSlot] {
        S::INPUTS
    }
    fn outputs(&self) -> &'static [OutputSlot] {
        S::OUTPUTS
    }
    fn uses_seed(&self) -> bool {
        S::USES_SEED
    }
    fn params_schema(&self, generator: &mut SchemaGenerator) -> Schema {
        generator.subschema_for::<S::Params>()
    }
    fn configure(&self, params: Value) -> std::result::Result<(Box<dyn Stage>, Value), ParamError> {
        let typed = S::parse_params(params)?;
        let resolved = serde_json::to_value(&typed)
            .map_err(|e| ParamError::whole(format!("params do not serialize: {e}")))?;
        Ok((Box::new(S::new(typed)?), resolved))
    }
}

/// Every kind a binary knows, by name.
#[derive(Default)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Box<dyn StageKind>>,
}

impl Registry {
    pub fn register<S: TypedStage>(&mut self) -> &mut Self {
        let prev = self
            .kinds
            .insert(S::KIND, Box::new(Typed::<S>(PhantomData)));
        assert!(prev.is_none(), "stage kind `{}` registered twice", S::KIND);
        self
    }
    pub fn get(&self, kind: &str) -> Option<&dyn StageKind> {
        self.kinds.get(kind).map(|b| b.as_ref())
    }
    pub fn kinds(&self) -> impl Iterator<Item = &dyn StageKind> {
        self.kinds.values().map(|b| b.as_ref())
    }
    pub fn names(&self) -> Vec<&'static str> {
        self.kinds.keys().copied().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

    fn ab() -> SchemaRef {
        std::sync::Arc::new(Schema::new(vec![
            Field::new("a", DataType::Utf8, false),
            Field::new("b", DataType::UInt32, true),
        ]))
    }

    #[test]
    fn a_table_doc_names_its_undocumented_and_stale_columns() {
        let complete = TableDoc {
            schema: ab,
            columns: &[&[(&["a", "b"], "both")]],
            notes: None,
        };
        assert!(complete.problems().is_empty());
        assert_eq!(complete.meaning("b"), Some((0, "both")));
        let split = TableDoc {
            schema: ab,
            columns: &[
                &[(&["a"], "first")],
                &[(&["b"], "second"), (&["c"], "gone")],
            ],
            notes: None,
        };
        assert_eq!(split.meaning("b"), Some((1, "second")));
        assert_eq!(split.problems(), ["meaning of `c`, which is not a column"]);
        let missing = TableDoc {
            schema: ab,
            columns: &[&[(&["a"], " ")]],
            notes: None,
        };
        assert_eq!(
            missing.problems(),
            ["column `b` has no meaning", "empty meaning of [\"a\"]"]
        );
    }

    #[test]
    fn written_schemas_are_checked_against_the_declaration() {
        let t = TableDoc {
            schema: ab,
            columns: &[],
            notes: None,
        };
        let same = ab();
        assert!(Columns::Fixed(t).mismatches(&same).is_empty());
        let more = Schema::new(vec![
            Field::new("a", DataType::Utf8, false),
            Field::new("b", DataType::UInt32, true),
            Field::new("x", DataType::Float64, true),
        ]);
        assert!(Columns::Open(t, "x").mismatches(&more).is_empty());
        assert_eq!(
            Columns::Fixed(t).mismatches(&more),
            ["written `x` (Float64, nullable), not declared"]
        );
        let other = Schema::new(vec![
            Field::new("b", DataType::UInt32, true),
            Field::new("a", DataType::LargeUtf8, false),
        ]);
        assert_eq!(
            Columns::Fixed(t).mismatches(&other),
            ["declared `a` (Utf8), written `a` (LargeUtf8)"]
        );
        let swapped = Schema::new(vec![
            Field::new("b", DataType::UInt32, true),
            Field::new("a", DataType::Utf8, false),
        ]);
        assert_eq!(Columns::Fixed(t).mismatches(&swapped).len(), 1);
        assert!(Columns::Varies("any", &[]).mismatches(&other).is_empty());
    }

    #[test]
    fn an_input_kind_is_the_kind_its_stage_committed_as() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().to_str().unwrap()).unwrap();
        let record = crate::dataset::OutputRecord {
            rows: 0,
            content: String::new(),
            parts: Vec::new(),
        };
        let commit = crate::dataset::StageCommit {
            ott3r_version: "test".into(),
            stage: "fit".into(),
            kind: "train".into(),
            fingerprint: "f".into(),
            components: crate::fingerprint::Components {
                kind: "train".into(),
                version: 1,
                params: Value::Null,
                inputs: BTreeMap::new(),
                files: BTreeMap::new(),
                seed: None,
                extra: Value::Null,
                parts: None,
            },
            n_parts: 0,
            outputs: IndexMap::from([("log".to_string(), record.clone())]),
            artifacts: Vec::new(),
            summary: Value::Null,
            started_unix: 0.0,
            seconds: 0.0,
            parts_run: 0,
            parts_reused: 0,
            part_keys: Vec::new(),
        };
        store
            .put(
                &crate::dataset::commit_key("fit"),
                serde_json::to_vec(&commit).unwrap().into(),
            )
            .unwrap();
        let inputs = IndexMap::from([
            (
                "curves".to_string(),
                Input::Dataset(Dataset::new(&store, "fit", "log", record.clone())),
            ),
            (
                "pending".to_string(),
                Input::Dataset(Dataset::new(&store, "later", "log", record)),
            ),
            ("file".to_string(), Input::Path(dir.path().to_path_buf())),
        ]);
        let progress = Progress::hidden();
        let ctx = StageContext {
            stage: "report",
            recipe_dir: dir.path(),
            seed: None,
            fingerprint: "r",
            store: &store,
            inputs: &inputs,
            progress: &progress,
            force: false,
            slots: &[],
        };
        assert_eq!(ctx.input_kind("curves").unwrap().as_deref(), Some("train"));
        assert_eq!(ctx.input_kind("file").unwrap(), None);
        let e = ctx.input_kind("pending").unwrap_err().to_string();
        assert!(e.contains("`later` is not committed"), "{e}");
        let e = ctx.input_kind("other").unwrap_err().to_string();
        assert!(e.contains("`other` is not connected"), "{e}");
    }
}
