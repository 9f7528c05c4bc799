//! The plan memo: a keyed stage's part keys as its last planning computed them, reused while
//! nothing they came from changed.
//!
//! Planning part keys reads what every part reads: for a 667K-row corpus, the whole manifest
//! and sample table and a `stat` per sampled file, about a second on every `run` and `status`
//! even when nothing changed. A stage's part inputs are a function of its fingerprint
//! components (kind, version, every param, seed, input contents, external files) and of the
//! files it hashes while planning (the [`Stage::part_inputs`](crate::stage::Stage::part_inputs)
//! contract). So the memo keeps, per stage, the hash of those components, the planned parts,
//! and the stat of every file the planning hashed; when the components hash is the same and
//! every file still has its stat (the stat cache's own rule), the parts are the memo's and the
//! planning costs one `stat` per file.
//!
//! It lives in `_cache/part-keys/<stage>.parquet` (a table of the files, the parts in its
//! metadata), so a user can query it like any cache. Losing it only costs one planning.
//! Plannings that hashed an object-store URL or a folder are not memoized (a `stat` cannot vouch
//! for those), and `--verify` bypasses the memo.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Int64Array, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use serde::{Deserialize, Serialize};

use crate::dataset::{decode_parquet, encode_parquet, parquet_metadata, Table};
use crate::filehash::Seen;
use crate::fingerprint::Components;
use crate::stage::PartInput;
use crate::store::Store;

/// Parquet metadata key of the memo's header.
const META: &str = "ott3r.plan_memo";

/// Store key of a stage's memo.
pub fn store_key(stage: &str) -> String {
    format!("_cache/part-keys/{stage}.parquet")
}

/// What the parts were planned from: every component (params that only decide grouping
/// included, unlike part keys) and the places relative paths resolve against.
pub fn memo_key(stage: &str, comps: &Components, workdir: &str, recipe_dir: &str) -> String {
    let mut c = comps.clone();
    c.parts = None;
    let body = serde_json::json!({
        "stage": stage,
        "components": c,
        "workdir": workdir,
        "recipe_dir": recipe_dir,
    });
    crate::fingerprint::hash_str(&body.to_string())
}

#[derive(Serialize, Deserialize)]
struct Header {
    key: String,
    n: usize,
    labels: Vec<String>,
    digests: Vec<String>,
}

/// A stage's memo: its key, the planned part count and part inputs, the files seen.
pub struct Memo {
    pub key: String,
    pub n: usize,
    pub parts: Vec<PartInput>,
    pub files: Vec<Seen>,
}

/// The stage's memo, if one was written under `key` and reads back whole (anything else is
/// `None`: the stage is planned afresh).
pub fn load(store: &Store, stage: &str, key: &str) -> Option<Memo> {
    let bytes = store.get(&store_key(stage)).ok()??;
    let meta = parquet_metadata(bytes.clone()).ok()?;
    let h: Header = serde_json::from_str(meta.get(META)?).ok()?;
    // A memo of other inputs is not decoded: its file table is a row per hashed file (212K in
    // the incremental bench), all of it useless once the key differs.
    if h.key != key || h.labels.len() != h.digests.len() || h.labels.len() != h.n {
        return None;
    }
    let t = decode_parquet(bytes, &store_key(stage)).ok()?;
    let mut files = Vec::with_capacity(t.num_rows());
    for b in &t.batches {
        let col = |name: &str| b.column_by_name(name).cloned();
        let path = col("path")?;
        let path = path.as_any().downcast_ref::<StringArray>()?;
        let size = col("size")?;
        let size = size.as_any().downcast_ref::<UInt64Array>()?;
        let mtime = col("mtime_ns")?;
        let mtime = mtime.as_any().downcast_ref::<Int64Array>()?;
        let ino = col("ino")?;
        let ino = ino.as_any().downcast_ref::<UInt64Array>()?;
        let hash = col("blake3")?;
        let hash = hash.as_any().downcast_ref::<StringArray>()?;
        if path.null_count() + hash.null_count() > 0 {
            return None;
        }
        for i in 0..b.num_rows() {
            files.push(Seen {
                path: path.value(i).to_string(),
                size: size.value(i),
                mtime_ns: mtime.value(i),
                ino: ino.value(i),
                hash: hash.value(i).to_string(),
            });
        }
    }
    let parts = h
        .labels
        .into_iter()
        .zip(h.digests)
        .map(|(label, digest)| PartInput { digest, label })
        .collect();
    Some(Memo {
        key: h.key,
        n: h.n,
        parts,
        files,
    })
}

/// Writes the stage's memo. Failure only costs a planning later: logged, not raised.
pub fn save(store: &Store, stage: &str, memo: &Memo) {
    let schema = Arc::new(Schema::new(vec![
        Field::new("path", DataType::Utf8, false),
        Field::new("size", DataType::UInt64, false),
        Field::new("mtime_ns", DataType::Int64, false),
        Field::new("ino", DataType::UInt64, false),
        Field::new("blake3", DataType::Utf8, false),
    ]));
    let f = &memo.files;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(f.iter().map(|s| &s.path))),
        Arc::new(UInt64Array::from_iter_values(f.iter().map(|s| s.size))),
        Arc::new(Int64Array::from_iter_values(f.iter().map(|s| s.mtime_ns))),
        Arc::new(UInt64Array::from_iter_values(f.iter().map(|s| s.ino))),
        Arc::new(StringArray::from_iter_values(f.iter().map(|s| &s.hash))),
    ];
    let header = Header {
        key: memo.key.clone(),
        n: memo.n,
        labels: memo.parts.iter().map(|p| p.label.clone()).collect(),
        digests: memo.parts.iter().map(|p| p.digest.clone()).collect(),
    };
    let res = RecordBatch::try_new(schema, cols)
        .map_err(|e| e.to_string())
        .and_then(|b| {
            let header = serde_json::to_string(&header).map_err(|e| e.to_string())?;
            encode_parquet(&Table::from_batch(b), &[(META, header)]).map_err(|e| e.to_string())
        })
        .and_then(|bytes| {
            store
                .put(&store_key(stage), bytes)
                .map_err(|e| e.to_string())
        });
    if let Err(e) = res {
        tracing::warn!("could not write the plan memo of `{stage}`: {e}");
    }
}
