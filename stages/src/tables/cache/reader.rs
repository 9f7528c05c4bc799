//! Reading the training cache: one sample (all its views) by id, decoded to dense maps, with
//! random access through the `index` output (one part file fetched, one row group decoded),
//! and SQL selection of subsets on the metadata columns without rewriting the cache.

use std::collections::HashMap;
use std::sync::Mutex;

use bytes::Bytes;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use pipeline::dataset::{
    decode_parquet, fetch_verified, read_commit, Dataset, OutputRecord, Table,
};
use pipeline::store::Store;
use rayon::prelude::*;

use super::codec::{self, DecodedView};
use super::error::{CacheError, CacheErrorKind};
use super::table::{self, IndexEntry, ViewMeta, BLOB_COLUMNS};

/// One decoded view: its metadata (pose, intrinsics, stats ...) and its maps.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedView {
    pub meta: ViewMeta,
    pub maps: DecodedView,
}

/// All views of one sample, in the sample's view order.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedSample {
    pub sample_id: String,
    pub views: Vec<CachedView>,
}

impl CachedSample {
    /// Global (world-frame) points of view `k`: `R p + t` with the view's camera-to-world pose,
    /// for the valid pixels only, with their confidences.
    pub fn world_points(&self, k: usize) -> Vec<([f64; 3], f32)> {
        let v = &self.views[k];
        v.maps
            .local_points
            .iter()
            .zip(&v.maps.mask)
            .zip(&v.maps.conf)
            .filter(|((_, &m), _)| m)
            .map(|((q, _), &c)| (v.meta.pose.apply(*q), c))
            .collect()
    }
}

/// A committed cache (a `quantize` stage's outputs).
pub struct CacheReader {
    store: Store,
    stage: String,
    views: OutputRecord,
    index: Vec<IndexEntry>,
    by_id: HashMap<String, usize>,
    /// The last part file fetched: consecutive samples usually share it.
    last: Mutex<Option<(u32, Bytes)>>,
}

impl CacheReader {
    /// Opens the cache committed by stage `stage` in `store`.
    ///
    /// [`Missing`](CacheErrorKind::Missing) when the stage has no commit,
    /// [`NotACache`](CacheErrorKind::NotACache) when it is not a `quantize` stage,
    /// [`Corrupt`](CacheErrorKind::Corrupt) when the commit or the index does not read back,
    /// [`Io`](CacheErrorKind::Io) when the store cannot be read.
    pub fn open(store: &Store, stage: &str) -> Result<CacheReader, CacheError> {
        let commit = read_commit(store, stage)?.ok_or_else(|| {
            CacheError::missing(format!(
                "stage `{stage}` has no commit in `{}`: run it first",
                store.url()
            ))
        })?;
        if commit.kind != "quantize" {
            return Err(CacheError::not_a_cache(format!(
                "stage `{stage}` is a `{}` stage, not a cache (`quantize`)",
                commit.kind
            )));
        }
        let get =
            |o: &str| {
                commit.outputs.get(o).cloned().ok_or_else(|| {
                    CacheError::corrupt(format!("stage `{stage}` has no `{o}` output"))
                })
            };
        let (views, index_rec) = (get("views")?, get("index")?);
        let index_ds = Dataset::new(store, stage, "index", index_rec);
        if index_ds.num_parts() != views.parts.len() {
            return Err(CacheError::corrupt(format!(
                "cache `{stage}`: `index` has {} parts but `views` {}",
                index_ds.num_parts(),
                views.parts.len()
            )));
        }
        let mut index = Vec::new();
        for p in 0..index_ds.num_parts() {
            let t = index_ds.read_part(p)?;
            for b in &t.batches {
                index.extend(
                    table::index_from_batch(b, &index_ds.name(), p as u32)
                        .map_err(|e| CacheError::from_source(CacheErrorKind::Corrupt, e))?,
                );
            }
        }
        let mut by_id = HashMap::with_capacity(index.len());
        for (i, e) in index.iter().enumerate() {
            if by_id.insert(e.sample_id.clone(), i).is_some() {
                return Err(CacheError::corrupt(format!(
                    "cache `{stage}`: sample `{}` appears twice in the index",
                    e.sample_id
                )));
            }
        }
        Ok(CacheReader {
            store: store.clone(),
            stage: stage.into(),
            views,
            index,
            by_id,
            last: Mutex::new(None),
        })
    }

    /// The cache a stage input is wired to (`inputs: {cache: <quantize stage>}`); errors as
    /// [`CacheReader::open`]'s.
    pub fn from_dataset(ds: &Dataset) -> Result<CacheReader, CacheError> {
        CacheReader::open(ds.store(), &ds.stage)
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
    /// Sample ids in cache order.
    pub fn sample_ids(&self) -> impl Iterator<Item = &str> {
        self.index.iter().map(|e| e.sample_id.as_str())
    }
    pub fn entry(&self, sample_id: &str) -> Option<&IndexEntry> {
        self.by_id.get(sample_id).map(|&i| &self.index[i])
    }

    /// [`Corrupt`](CacheErrorKind::Corrupt) for a part that does not exist or does not match
    /// its commit, [`Io`](CacheErrorKind::Io) when the store cannot be read or the lock is
    /// poisoned.
    fn part_bytes(&self, part: u32) -> Result<Bytes, CacheError> {
        let mut last = self
            .last
            .lock()
            .map_err(|_| CacheError::io("cache reader lock poisoned"))?;
        if let Some((p, b)) = last.as_ref() {
            if *p == part {
                return Ok(b.clone());
            }
        }
        let rec = self.views.parts.get(part as usize).ok_or_else(|| {
            CacheError::corrupt(format!(
                "cache `{}`: the index names part {part}, which does not exist",
                self.stage
            ))
        })?;
        let b = fetch_verified(&self.store, rec)?;
        *last = Some((part, b.clone()));
        Ok(b)
    }

    /// Decodes every view of `sample_id`: [`Missing`](CacheErrorKind::Missing) when the cache
    /// has no such sample, [`Corrupt`](CacheErrorKind::Corrupt) when its part, row group or
    /// coded maps do not decode, [`Io`](CacheErrorKind::Io) when the store cannot be read.
    pub fn read_sample(&self, sample_id: &str) -> Result<CachedSample, CacheError> {
        let e = self.entry(sample_id).ok_or_else(|| {
            CacheError::missing(format!(
                "cache `{}` has no sample `{sample_id}`",
                self.stage
            ))
        })?;
        let bytes = self.part_bytes(e.part)?;
        let what = format!("cache `{}` part {}", self.stage, e.part);
        let corrupt = |err| CacheError::context(CacheErrorKind::Corrupt, &what, err);
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes)
            .and_then(|b| b.with_row_groups(vec![e.row_group as usize]).build())
            .map_err(corrupt)?;
        let mut rows = Vec::new();
        for b in reader {
            let b = b.map_err(|err| CacheError::context(CacheErrorKind::Corrupt, &what, err))?;
            rows.extend(
                table::from_batch(&b, &what)
                    .map_err(|e| CacheError::from_source(CacheErrorKind::Corrupt, e))?,
            );
        }
        if rows.len() != e.views as usize || rows.iter().any(|r| r.meta.sample_id != sample_id) {
            return Err(CacheError::corrupt(format!(
                "{what}: row group {} does not hold the {} views of `{sample_id}`",
                e.row_group, e.views
            )));
        }
        let views = rows
            .into_par_iter()
            .map(|r| {
                let maps = codec::decode(&r.code).map_err(|err| {
                    CacheError::context(
                        CacheErrorKind::Corrupt,
                        format_args!("{what}: sample `{sample_id}` view {}", r.meta.view),
                        err,
                    )
                })?;
                Ok(CachedView { meta: r.meta, maps })
            })
            .collect::<Result<Vec<_>, CacheError>>()?;
        Ok(CachedSample {
            sample_id: sample_id.into(),
            views,
        })
    }

    /// The metadata columns of every view (no blobs are decoded); errors as
    /// [`CacheReader::read_sample`]'s but never `Missing`.
    pub fn metadata(&self) -> Result<Table, CacheError> {
        let mut schema = None;
        let mut batches = Vec::new();
        for part in 0..self.views.parts.len() {
            let bytes = self.part_bytes(part as u32)?;
            let what = format!("cache `{}` part {part}", self.stage);
            let corrupt = |e| CacheError::context(CacheErrorKind::Corrupt, &what, e);
            let b = ParquetRecordBatchReaderBuilder::try_new(bytes).map_err(corrupt)?;
            let keep: Vec<usize> = b
                .parquet_schema()
                .columns()
                .iter()
                .enumerate()
                .filter(|(_, c)| !BLOB_COLUMNS.contains(&c.path().parts()[0].as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = ProjectionMask::leaves(b.parquet_schema(), keep);
            let r = b.with_projection(mask).build().map_err(corrupt)?;
            for batch in r {
                let batch =
                    batch.map_err(|e| CacheError::context(CacheErrorKind::Corrupt, &what, e))?;
                schema.get_or_insert(batch.schema());
                batches.push(batch);
            }
        }
        let schema = schema.unwrap_or_else(|| {
            let s = table::schema();
            let f: Vec<_> = s
                .fields()
                .iter()
                .filter(|f| !BLOB_COLUMNS.contains(&f.name().as_str()))
                .cloned()
                .collect();
            std::sync::Arc::new(arrow::datatypes::Schema::new(f))
        });
        Ok(Table::new(schema, batches))
    }

    /// Sample ids (cache order) with at least one view where the SQL `predicate` holds, e.g.
    /// `split = 'train' AND valid_fraction > 0.5`: [`Query`](CacheErrorKind::Query) when
    /// polars SQL rejects `predicate` or it is not a true/false condition, otherwise errors as
    /// [`CacheReader::metadata`]'s.
    pub fn select(&self, predicate: &str) -> Result<Vec<String>, CacheError> {
        let meta = self.metadata()?;
        let kept = pipeline::query::filter_where(&meta, predicate)?;
        let mut ids = std::collections::HashSet::new();
        for b in &kept.batches {
            let s = crate::tables::columns::col::<arrow::array::StringArray>(
                b,
                "sample_id",
                "cache metadata",
            )
            .map_err(|e| CacheError::from_source(CacheErrorKind::Corrupt, e))?;
            ids.extend(s.iter().flatten().map(str::to_string));
        }
        Ok(self
            .sample_ids()
            .filter(|s| ids.contains(*s))
            .map(str::to_string)
            .collect())
    }
}

/// Decodes a whole cache part (for tests and tools); every failure is
/// [`Corrupt`](CacheErrorKind::Corrupt).
pub fn decode_part(bytes: Bytes, what: &str) -> Result<Vec<CachedView>, CacheError> {
    let t = decode_parquet(bytes, what)?;
    let mut out = Vec::new();
    for b in &t.batches {
        let rows = table::from_batch(b, what)
            .map_err(|e| CacheError::from_source(CacheErrorKind::Corrupt, e))?;
        for r in rows {
            let maps = codec::decode(&r.code)
                .map_err(|e| CacheError::context(CacheErrorKind::Corrupt, what, e))?;
            out.push(CachedView { meta: r.meta, maps });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod read_errors {
    use std::error::Error as _;

    use pipeline::dataset::{
        commit_key, content_hash, encode_parquet, part_key, FileRecord, OutputRecord, StageCommit,
    };
    use pipeline::fingerprint::{hash_bytes, Components};

    use super::*;
    use crate::tables::cache::codec::{encode, EncodedView, ViewMaps};
    use crate::tables::cache::table::{CacheRow, ViewMeta};

    const W: usize = 2;
    const H: usize = 2;

    fn row(sample: &str, view: u32, code: EncodedView) -> CacheRow {
        CacheRow {
            meta: ViewMeta {
                sample_id: sample.into(),
                view,
                dataset: "synthetic".into(),
                scene: "s".into(),
                split: if sample.ends_with('1') {
                    "test"
                } else {
                    "train"
                }
                .into(),
                strategy: "strided".into(),
                image: format!("{sample}/{view}.png"),
                frame: view,
                width: W as u32,
                height: H as u32,
                image_width: W as u32,
                image_height: H as u32,
                pose: ott3r_geom::CamToWorld::from_row(&[
                    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
                ]),
                valid_fraction: 1.0,
                mean_conf: 0.9,
                depth_min: Some(1.0),
                depth_median: Some(1.0),
                depth_max: Some(1.0),
                intrinsics: None,
                model: "ground_truth".into(),
            },
            code,
        }
    }

    fn code() -> EncodedView {
        let pts = [
            [0.1, 0.2, 1.0],
            [0.2, 0.1, 1.5],
            [0.0, 0.0, 2.0],
            [0.3, 0.3, 1.0],
        ];
        encode(
            &ViewMaps {
                width: W,
                height: H,
                local_points: &pts,
                conf_logits: &[2.0; W * H],
                mask: &[true; W * H],
            },
            3,
        )
        .unwrap()
    }

    fn record(store: &Store, key: String, rows: u64, b: Bytes) -> FileRecord {
        store.put(&key, b.clone()).unwrap();
        FileRecord {
            key,
            rows,
            bytes: b.len() as u64,
            blake3: hash_bytes(&b),
            e_tag: None,
        }
    }

    /// The `views` part of samples `s/0` and `s/1` (one row group each, two views each);
    /// `bad_blob` replaces the depth stream of `s/1`'s last view.
    fn views_part(bad_blob: bool) -> (Bytes, Vec<IndexEntry>) {
        let mut batches = Vec::new();
        let mut index = Vec::new();
        for (rg, id) in ["s/0", "s/1"].into_iter().enumerate() {
            let mut rows = vec![row(id, 0, code()), row(id, 1, code())];
            if bad_blob && id == "s/1" {
                rows[1].code.depth = b"junk".to_vec();
            }
            index.push(IndexEntry {
                sample_id: id.into(),
                part: 0,
                row_group: rg as u32,
                views: rows.len() as u32,
                bytes: 0,
            });
            batches.push(table::to_batch(&rows).unwrap());
        }
        let mut t = Table::new(table::schema(), batches);
        t.props = Some(table::writer_props());
        t.row_group_per_batch = true;
        (encode_parquet(&t, &[]).unwrap(), index)
    }

    /// A committed one-part cache `cache` in a fresh local store, as `quantize` commits one.
    fn cache(bad_blob: bool) -> (tempfile::TempDir, Store) {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().to_str().unwrap()).unwrap();
        let (views, index) = views_part(bad_blob);
        let index =
            encode_parquet(&Table::from_batch(table::index_batch(&index).unwrap()), &[]).unwrap();
        let out = |name: &str, rows: u64, b: Bytes| {
            let parts = vec![record(&store, part_key("cache", name, 0), rows, b)];
            (
                name.to_string(),
                OutputRecord {
                    rows,
                    content: content_hash(&parts),
                    parts,
                },
            )
        };
        let commit = StageCommit {
            ott3r_version: "test".into(),
            stage: "cache".into(),
            kind: "quantize".into(),
            fingerprint: "f".into(),
            components: Components {
                kind: "quantize".into(),
                version: 1,
                params: serde_json::Value::Null,
                inputs: Default::default(),
                files: Default::default(),
                seed: None,
                extra: serde_json::Value::Null,
                parts: None,
            },
            n_parts: 1,
            outputs: [out("views", 4, views), out("index", 2, index)]
                .into_iter()
                .collect(),
            artifacts: Vec::new(),
            summary: serde_json::Value::Null,
            started_unix: 0.0,
            seconds: 0.0,
            parts_run: 1,
            parts_reused: 0,
            part_keys: Vec::new(),
        };
        let json = serde_json::to_vec(&commit).unwrap();
        store.put(&commit_key("cache"), json.into()).unwrap();
        (dir, store)
    }

    #[test]
    fn the_fixture_reads_back() {
        let (_d, store) = cache(false);
        let r = CacheReader::open(&store, "cache").unwrap();
        assert_eq!(r.sample_ids().collect::<Vec<_>>(), ["s/0", "s/1"]);
        assert_eq!(r.read_sample("s/1").unwrap().views.len(), 2);
        assert_eq!(r.select("split = 'test'").unwrap(), ["s/1"]);
    }

    #[test]
    fn a_stage_without_a_commit_or_a_sample_not_in_the_cache_is_missing() {
        let (_d, store) = cache(false);
        let e = CacheReader::open(&store, "nosuch").err().unwrap();
        assert_eq!(e.kind(), CacheErrorKind::Missing);
        assert_eq!(
            e.to_string(),
            format!(
                "stage `nosuch` has no commit in `{}`: run it first",
                store.url()
            )
        );
        assert!(e.source().is_none());
        let r = CacheReader::open(&store, "cache").unwrap();
        let e = r.read_sample("no/such/0000").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Missing);
        assert_eq!(e.to_string(), "cache `cache` has no sample `no/such/0000`");
        assert!(e.source().is_none());
        // What a stage's `?` on the reader prints, with the chain kept.
        let s = pipeline::stage::StageError::from(e);
        assert_eq!(s.message(), "cache `cache` has no sample `no/such/0000`");
        assert!(s.source().is_some_and(|c| c.is::<CacheError>()));
    }

    #[test]
    fn a_stage_of_another_kind_is_not_a_cache() {
        let (_d, store) = cache(false);
        let mut c = read_commit(&store, "cache").unwrap().unwrap();
        c.kind = "teacher".into();
        let json = serde_json::to_vec(&c).unwrap();
        store.put(&commit_key("cache"), json.into()).unwrap();
        let e = CacheReader::open(&store, "cache").err().unwrap();
        assert_eq!(e.kind(), CacheErrorKind::NotACache);
        assert_eq!(
            e.to_string(),
            "stage `cache` is a `teacher` stage, not a cache (`quantize`)"
        );
        assert_eq!(
            e.message(),
            "stage `cache` is a `teacher` stage, not a cache (`quantize`)"
        );
    }

    #[test]
    fn a_truncated_part_or_a_bad_blob_is_corrupt_with_the_error_underneath() {
        let (_d, store) = cache(false);
        let r = CacheReader::open(&store, "cache").unwrap();
        // The `views` part cut short after the reader opened: its commit's size check fails.
        let key = part_key("cache", "views", 0);
        let full = store.get(&key).unwrap().unwrap();
        store.put(&key, full.slice(..full.len() / 2)).unwrap();
        let e = r.read_sample("s/0").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Corrupt);
        let p = e
            .source()
            .and_then(|s| s.downcast_ref::<pipeline::error::Error>());
        assert!(
            matches!(p, Some(pipeline::error::Error::Corrupt(_))),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            format!(
                "`{}` is {} bytes, its commit says {} (truncated or replaced); rerun the stage to redo it",
                store.display(&key),
                full.len() / 2,
                full.len()
            )
        );
        // The same bytes handed to `decode_part`: Parquet cannot read them.
        let e = decode_part(full.slice(..full.len() / 2), "p").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Corrupt);
        assert!(e.source().is_some());
        assert!(e
            .to_string()
            .starts_with("`p` is not a readable Parquet file: "));
        // A view whose coded depth does not decode: the codec's error underneath.
        let (bad, _) = views_part(true);
        let e = decode_part(bad, "p").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Corrupt);
        let c = e
            .source()
            .and_then(|s| s.downcast_ref::<codec::CodecError>());
        let c = c.expect("the codec's error");
        assert_eq!(e.to_string(), format!("p: {c}"));
        let (_d, store) = cache(true);
        let r = CacheReader::open(&store, "cache").unwrap();
        let e = r.read_sample("s/1").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Corrupt);
        let c = e
            .source()
            .and_then(|s| s.downcast_ref::<codec::CodecError>());
        let c = c.expect("the codec's error");
        assert_eq!(
            e.to_string(),
            format!("cache `cache` part 0: sample `s/1` view 1: {c}")
        );
        assert!(r.read_sample("s/0").is_ok());
    }

    #[test]
    fn a_store_that_cannot_be_read_or_a_poisoned_reader_is_io() {
        let (d, store) = cache(false);
        let r = CacheReader::open(&store, "cache").unwrap();
        // The part's file replaced by a link to itself: the store's read fails underneath
        // (a loop, not a missing file).
        let key = part_key("cache", "views", 0);
        let path = d.path().join(&key);
        std::fs::remove_file(&path).unwrap();
        std::os::unix::fs::symlink(&path, &path).unwrap();
        let e = r.read_sample("s/0").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Io, "{e:?}");
        let p = e
            .source()
            .and_then(|s| s.downcast_ref::<pipeline::error::Error>());
        assert!(
            matches!(p, Some(pipeline::error::Error::Store { .. })),
            "{e:?}"
        );
        assert!(p.and_then(|p| p.source()).is_some(), "{e:?}");
        assert_eq!(e.to_string(), p.unwrap().to_string());
        // A reader thread that panicked holding the part cache.
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _held = r.last.lock().unwrap();
            panic!("a reader thread dies");
        }));
        let e = r.read_sample("s/0").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Io);
        assert_eq!(e.to_string(), "cache reader lock poisoned");
        assert!(e.source().is_none());
    }

    #[test]
    fn a_bad_select_predicate_is_a_query_error_with_the_predicate() {
        let (_d, store) = cache(false);
        let r = CacheReader::open(&store, "cache").unwrap();
        let e = r.select("nosuch > 1").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Query);
        let p = e
            .source()
            .and_then(|s| s.downcast_ref::<pipeline::error::Error>());
        assert!(matches!(p, Some(pipeline::error::Error::Query(_))), "{e:?}");
        assert!(
            e.to_string().starts_with("`where: nosuch > 1`: ") && e.to_string().contains("nosuch"),
            "{e}"
        );
        let e = r.select("split").unwrap_err();
        assert_eq!(e.kind(), CacheErrorKind::Query);
        assert_eq!(
            e.to_string(),
            "`where: split` is not a true/false condition (it gives str)"
        );
    }
}
