//! Stage datasets on the store: Parquet parts, part records and the stage commit.
//!
//! Layout under the workdir (see `schemas/stage-commit.md`):
//! ```text
//! <stage>/<output>/part-00000.parquet   one file per part and output (by index)
//! <stage>/<output>/part-<key>.parquet   the same, for stages that declare part inputs (by key)
//! <stage>/_parts/part-00000.json        part record: written after the part's files
//! <stage>/_stage.json                   the commit: written last
//! <stage>/<artifact>                    models, reports, PLY ... (listed in records)
//! ```
//! Every Parquet footer names the producing stage (`ott3r.stage`) and nothing run-specific:
//! the same rows give the same bytes whatever fingerprint produced them, so a stage that
//! reruns with identical output leaves its consumers fresh (early cutoff).
//! Readers verify the blake3 of every part they fetch against the commit: a corrupted or
//! truncated part is an error, never data.

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use bytes::Bytes;
use indexmap::IndexMap;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::fingerprint::{hash_bytes, hash_str, Components};
use crate::store::Store;

/// Footer key-value metadata keys.
pub const META_FINGERPRINT: &str = "ott3r.fingerprint";
pub const META_STAGE: &str = "ott3r.stage";
pub const META_PART: &str = "ott3r.part";

/// Rows of one output of one part, with an optional Parquet layout chosen by the stage
/// (encodings per column, row-group size); the engine adds compression defaults and the
/// fingerprint metadata.
#[derive(Debug, Clone)]
pub struct Table {
    pub schema: SchemaRef,
    pub batches: Vec<RecordBatch>,
    pub props: Option<WriterProperties>,
    /// One Parquet row group per batch (readers can then fetch one batch, e.g. one sample of
    /// the training cache, without decoding the others).
    pub row_group_per_batch: bool,
}

impl Table {
    pub fn new(schema: SchemaRef, batches: Vec<RecordBatch>) -> Table {
        Table {
            schema,
            batches,
            props: None,
            row_group_per_batch: false,
        }
    }
    pub fn from_batch(b: RecordBatch) -> Table {
        Table {
            schema: b.schema(),
            batches: vec![b],
            props: None,
            row_group_per_batch: false,
        }
    }
    pub fn num_rows(&self) -> usize {
        self.batches.iter().map(|b| b.num_rows()).sum()
    }
    /// All rows in one batch.
    pub fn concat(&self) -> Result<RecordBatch> {
        arrow::compute::concat_batches(&self.schema, &self.batches)
            .map_err(|e| Error::io_from("cannot concatenate batches", e))
    }
}

/// Encodes a table as Parquet (zstd level 3 unless the stage chose otherwise) with `meta` in
/// the footer. Deterministic: the same rows and metadata give the same bytes.
pub fn encode_parquet(table: &Table, meta: &[(&str, String)]) -> Result<Bytes> {
    let builder = match &table.props {
        Some(p) => p.clone().into_builder(),
        None => WriterProperties::builder().set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).expect("valid zstd level"),
        )),
    };
    let kv = meta
        .iter()
        .map(|(k, v)| KeyValue::new(k.to_string(), v.clone()))
        .collect();
    let props = builder
        .set_created_by(format!("ott3r {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata(Some(kv))
        .build();
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, table.schema.clone(), Some(props))
        .map_err(|e| Error::io_from("cannot start Parquet writer", e))?;
    for b in &table.batches {
        w.write(b)
            .map_err(|e| Error::io_from("cannot write Parquet rows", e))?;
        if table.row_group_per_batch {
            w.flush()
                .map_err(|e| Error::io_from("cannot write Parquet row group", e))?;
        }
    }
    w.close()
        .map_err(|e| Error::io_from("cannot finish Parquet file", e))?;
    Ok(Bytes::from(buf))
}

/// Decodes a Parquet file; `what` names it in errors.
pub fn decode_parquet(bytes: Bytes, what: &str) -> Result<Table> {
    let b = ParquetRecordBatchReaderBuilder::try_new(bytes)
        .map_err(|e| Error::Corrupt(format!("`{what}` is not a readable Parquet file: {e}")))?;
    let schema = b.schema().clone();
    let reader = b
        .build()
        .map_err(|e| Error::Corrupt(format!("`{what}`: {e}")))?;
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::Corrupt(format!("`{what}`: {e}")))?;
    Ok(Table::new(schema, batches))
}

/// Decodes only the named top-level columns of a Parquet file (in the file's order); a name
/// the file lacks is an error naming it. `what` names the file in errors.
pub fn decode_parquet_columns(bytes: Bytes, what: &str, columns: &[&str]) -> Result<Table> {
    let b = ParquetRecordBatchReaderBuilder::try_new(bytes)
        .map_err(|e| Error::Corrupt(format!("`{what}` is not a readable Parquet file: {e}")))?;
    let fields = b.schema().fields();
    let mut roots = Vec::new();
    for c in columns {
        match fields.iter().position(|f| f.name() == c) {
            Some(i) => roots.push(i),
            None => return Err(Error::Corrupt(format!("`{what}` has no column `{c}`"))),
        }
    }
    let mask = parquet::arrow::ProjectionMask::roots(b.parquet_schema(), roots);
    let reader = b
        .with_projection(mask)
        .build()
        .map_err(|e| Error::Corrupt(format!("`{what}`: {e}")))?;
    let schema = arrow::record_batch::RecordBatchReader::schema(&reader);
    let batches = reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| Error::Corrupt(format!("`{what}`: {e}")))?;
    Ok(Table::new(schema, batches))
}

/// The footer key-value metadata of a Parquet file.
pub fn parquet_metadata(bytes: Bytes) -> Result<BTreeMap<String, String>> {
    let b = ParquetRecordBatchReaderBuilder::try_new(bytes)
        .map_err(|e| Error::Corrupt(format!("not a readable Parquet file: {e}")))?;
    let mut m = BTreeMap::new();
    if let Some(kv) = b.metadata().file_metadata().key_value_metadata() {
        for e in kv {
            m.insert(e.key.clone(), e.value.clone().unwrap_or_default());
        }
    }
    Ok(m)
}

/// One stored file of a stage (a dataset part or an artifact).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    /// Key relative to the workdir.
    pub key: String,
    /// Rows (datasets only).
    #[serde(default)]
    pub rows: u64,
    pub bytes: u64,
    pub blake3: String,
    /// The store's version tag when written; a listing with another tag means "check the
    /// content hash before trusting this file".
    #[serde(default)]
    pub e_tag: Option<String>,
}

/// Written after all files of one part are in place; the part is committed when this exists
/// and names the stage's current fingerprint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartRecord {
    pub fingerprint: String,
    pub part: usize,
    pub n_parts: usize,
    /// output name -> its file for this part.
    pub outputs: BTreeMap<String, FileRecord>,
    #[serde(default)]
    pub artifacts: Vec<FileRecord>,
    /// Stage-defined per-part facts, merged into the stage summary.
    #[serde(default)]
    pub summary: Value,
    pub seconds: f64,
    /// The part's key, for stages that declare part inputs (`None` in older records and for
    /// other stages): a later plan's part with this key reuses this record's files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// True when this run took the part from an earlier record with the same key.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub reused: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OutputRecord {
    pub rows: u64,
    /// Hash of the part hashes in order: what a consuming stage's fingerprint records.
    pub content: String,
    pub parts: Vec<FileRecord>,
}

/// `_stage.json`: the commit of a stage. Written last; its presence with a matching
/// fingerprint is what "fresh" means.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageCommit {
    pub ott3r_version: String,
    pub stage: String,
    pub kind: String,
    pub fingerprint: String,
    pub components: Components,
    pub n_parts: usize,
    /// Output name -> record; the first output is the stage's default.
    pub outputs: IndexMap<String, OutputRecord>,
    #[serde(default)]
    pub artifacts: Vec<FileRecord>,
    #[serde(default)]
    pub summary: Value,
    /// Unix time (s) at which this commit's run started and how long it took.
    pub started_unix: f64,
    pub seconds: f64,
    /// Parts this run computed (the rest were committed by earlier or sharded runs, or reused).
    pub parts_run: usize,
    /// Parts this run took unchanged from earlier parts with the same key.
    #[serde(default)]
    pub parts_reused: usize,
    /// Each part's key, in order, for stages that declare part inputs.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub part_keys: Vec<String>,
}

impl StageCommit {
    pub fn default_output(&self) -> Option<&str> {
        self.outputs.keys().next().map(String::as_str)
    }
    /// What a consuming stage records of output `output`: its content hash with the hashes
    /// of the stage's artifacts (models and files other stages read by name), so equal bytes
    /// make an equal input whatever fingerprint produced them.
    pub fn output_content(&self, output: &str) -> String {
        let mut s = format!(
            "{}\n",
            self.outputs
                .get(output)
                .map(|o| o.content.as_str())
                .unwrap_or("")
        );
        for a in &self.artifacts {
            s.push_str(&format!("{} {}\n", a.key, a.blake3));
        }
        hash_str(&s)
    }
    /// The content of the artifacts `names` (relative to the stage folder) alone, for a
    /// consumer that reads only those ([`crate::stage::Reads::Artifacts`]). Named without
    /// the stage, so renaming a stage whose files stay the same changes nothing; a name
    /// the commit lacks counts as absent, so its appearing later is a change.
    pub fn artifacts_content(&self, names: &[&str]) -> String {
        let mut s = String::from("artifacts\n");
        for n in names {
            let key = format!("{}/{n}", self.stage);
            match self.artifacts.iter().find(|a| a.key == key) {
                Some(a) => s.push_str(&format!("{n} {}\n", a.blake3)),
                None => s.push_str(&format!("{n} absent\n")),
            }
        }
        hash_str(&s)
    }
    pub fn all_files(&self) -> impl Iterator<Item = &FileRecord> {
        self.outputs
            .values()
            .flat_map(|o| o.parts.iter())
            .chain(self.artifacts.iter())
    }
}

pub fn commit_key(stage: &str) -> String {
    format!("{stage}/_stage.json")
}
pub fn record_key(stage: &str, part: usize) -> String {
    format!("{stage}/_parts/part-{part:05}.json")
}
pub fn part_key(stage: &str, output: &str, part: usize) -> String {
    format!("{stage}/{output}/part-{part:05}.parquet")
}
/// The file of a keyed part (a stage that declares part inputs): named by its key, not its
/// index, so a part that moves to another index when rows are added is the same file.
pub fn keyed_part_key(stage: &str, output: &str, key: &str) -> String {
    format!(
        "{stage}/{output}/part-{}.parquet",
        &key[..key.len().min(24)]
    )
}

pub fn content_hash(parts: &[FileRecord]) -> String {
    let mut s = String::new();
    for p in parts {
        s.push_str(&format!("{}:{}\n", p.rows, p.blake3));
    }
    hash_str(&s)
}

pub fn read_commit(store: &Store, stage: &str) -> Result<Option<StageCommit>> {
    let key = commit_key(stage);
    match store.get(&key)? {
        None => Ok(None),
        Some(b) => serde_json::from_slice(&b).map(Some).map_err(|e| {
            Error::Corrupt(format!(
                "`{}` is not a valid stage commit: {e}",
                store.display(&key)
            ))
        }),
    }
}

/// Reads a part record; an unreadable record counts as absent (the part is redone).
pub fn read_record(store: &Store, stage: &str, part: usize) -> Result<Option<PartRecord>> {
    let key = record_key(stage, part);
    Ok(store.get(&key)?.and_then(|b| parse_record(&b)))
}

/// A part record from its file's bytes; `None` when it does not parse (its part is redone).
pub fn parse_record(bytes: &[u8]) -> Option<PartRecord> {
    serde_json::from_slice(bytes).ok()
}

/// Fetches a stored file and checks it against its record.
pub fn fetch_verified(store: &Store, f: &FileRecord) -> Result<Bytes> {
    let b = store
        .get(&f.key)?
        .ok_or_else(|| Error::Corrupt(format!("`{}` is missing", store.display(&f.key))))?;
    if b.len() as u64 != f.bytes {
        return Err(Error::Corrupt(format!(
            "`{}` is {} bytes, its commit says {} (truncated or replaced); rerun the stage to redo it",
            store.display(&f.key),
            b.len(),
            f.bytes
        )));
    }
    let h = hash_bytes(&b);
    if h != f.blake3 {
        return Err(Error::Corrupt(format!(
            "`{}`: content hash mismatch (corrupted or modified after commit); rerun the stage to redo it",
            store.display(&f.key)
        )));
    }
    Ok(b)
}

/// A committed output of a stage, as consuming stages and `query` see it.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub stage: String,
    pub output: String,
    pub record: OutputRecord,
    store: Store,
}

impl Dataset {
    pub fn new(store: &Store, stage: &str, output: &str, record: OutputRecord) -> Dataset {
        Dataset {
            stage: stage.into(),
            output: output.into(),
            record,
            store: store.clone(),
        }
    }
    pub fn name(&self) -> String {
        format!("{}.{}", self.stage, self.output)
    }
    pub fn num_rows(&self) -> u64 {
        self.record.rows
    }
    pub fn num_parts(&self) -> usize {
        self.record.parts.len()
    }
    /// Decodes part `i` after checking its content hash.
    pub fn read_part(&self, i: usize) -> Result<Table> {
        let f = self.record.parts.get(i).ok_or_else(|| {
            Error::Usage(format!(
                "dataset `{}` has {} parts, no part {i}",
                self.name(),
                self.num_parts()
            ))
        })?;
        let b = fetch_verified(&self.store, f)?;
        decode_parquet(b, &self.store.display(&f.key))
    }
    /// Decodes only `columns` of part `i` (after checking its content hash): a cheap look at
    /// the small columns of a table whose other columns are large.
    pub fn read_part_columns(&self, i: usize, columns: &[&str]) -> Result<Table> {
        let f = self.record.parts.get(i).ok_or_else(|| {
            Error::Usage(format!(
                "dataset `{}` has {} parts, no part {i}",
                self.name(),
                self.num_parts()
            ))
        })?;
        let b = fetch_verified(&self.store, f)?;
        decode_parquet_columns(b, &self.store.display(&f.key), columns)
    }
    /// Decodes every part, in order, as one table.
    pub fn read_all(&self) -> Result<Table> {
        let mut schema = None;
        let mut batches = Vec::new();
        for i in 0..self.num_parts() {
            let t = self.read_part(i)?;
            schema.get_or_insert(t.schema.clone());
            batches.extend(t.batches);
        }
        let schema = schema.unwrap_or_else(|| Arc::new(arrow::datatypes::Schema::empty()));
        Ok(Table::new(schema, batches))
    }
    /// Local files of the parts, when the workdir is local.
    pub fn local_files(&self) -> Option<Vec<std::path::PathBuf>> {
        self.record
            .parts
            .iter()
            .map(|p| self.store.local_path(&p.key))
            .collect()
    }
    /// The raw bytes of every part, verified.
    pub fn part_bytes(&self) -> Result<Vec<Bytes>> {
        self.record
            .parts
            .iter()
            .map(|f| fetch_verified(&self.store, f))
            .collect()
    }
    pub fn store(&self) -> &Store {
        &self.store
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Int64Array, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};

    fn table(n: i64) -> Table {
        let schema = Arc::new(Schema::new(vec![
            Field::new("id", DataType::Int64, false),
            Field::new("name", DataType::Utf8, false),
        ]));
        let ids = Int64Array::from_iter_values(0..n);
        let names = StringArray::from_iter_values((0..n).map(|i| format!("row{i}")));
        Table::from_batch(
            RecordBatch::try_new(schema, vec![Arc::new(ids), Arc::new(names)]).unwrap(),
        )
    }

    #[test]
    fn a_projection_decodes_only_the_named_columns() {
        let bytes = encode_parquet(&table(10), &[]).unwrap();
        let t = decode_parquet_columns(bytes.clone(), "x.parquet", &["name"]).unwrap();
        let b = t.concat().unwrap();
        assert_eq!(b.num_columns(), 1);
        assert_eq!(b.schema().field(0).name(), "name");
        assert_eq!(
            b.column(0)
                .as_any()
                .downcast_ref::<StringArray>()
                .unwrap()
                .value(9),
            "row9"
        );
        let e = decode_parquet_columns(bytes, "x.parquet", &["id", "nope"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.parquet") && e.contains("`nope`"), "{e}");
    }

    #[test]
    fn parquet_roundtrip_is_deterministic_and_carries_the_fingerprint() {
        let t = table(100);
        let a = encode_parquet(&t, &[(META_FINGERPRINT, "abc".into())]).unwrap();
        let b = encode_parquet(&t, &[(META_FINGERPRINT, "abc".into())]).unwrap();
        assert_eq!(a, b);
        let back = decode_parquet(a.clone(), "x").unwrap();
        assert_eq!(back.num_rows(), 100);
        let (b, o) = (back.concat().unwrap(), t.concat().unwrap());
        assert_eq!(b.schema().fields(), o.schema().fields());
        assert_eq!(b.columns(), o.columns());
        assert_eq!(parquet_metadata(a).unwrap()[META_FINGERPRINT], "abc");
    }

    #[test]
    fn fetch_verified_rejects_flipped_and_truncated_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path().to_str().unwrap()).unwrap();
        let data = encode_parquet(&table(10), &[]).unwrap();
        s.put("x/part.parquet", data.clone()).unwrap();
        let rec = FileRecord {
            key: "x/part.parquet".into(),
            rows: 10,
            bytes: data.len() as u64,
            blake3: hash_bytes(&data),
            e_tag: None,
        };
        assert!(fetch_verified(&s, &rec).is_ok());
        let mut bad = data.to_vec();
        bad[20] ^= 0x01;
        s.put("x/part.parquet", Bytes::from(bad)).unwrap();
        let e = fetch_verified(&s, &rec).unwrap_err().to_string();
        assert!(e.contains("content hash mismatch"), "{e}");
        s.put("x/part.parquet", data.slice(0..data.len() - 3))
            .unwrap();
        let e = fetch_verified(&s, &rec).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}
