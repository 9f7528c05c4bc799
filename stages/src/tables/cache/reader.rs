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
        let p = &v.meta.pose;
        v.maps
            .local_points
            .iter()
            .zip(&v.maps.mask)
            .zip(&v.maps.conf)
            .filter(|((_, &m), _)| m)
            .map(|((q, _), &c)| {
                let (x, y, z) = (q[0] as f64, q[1] as f64, q[2] as f64);
                (
                    [
                        p[0] * x + p[1] * y + p[2] * z + p[3],
                        p[4] * x + p[5] * y + p[6] * z + p[7],
                        p[8] * x + p[9] * y + p[10] * z + p[11],
                    ],
                    c,
                )
            })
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
    pub fn open(store: &Store, stage: &str) -> Result<CacheReader, String> {
        let commit = read_commit(store, stage)
            .map_err(|e| e.to_string())?
            .ok_or_else(|| {
                format!(
                    "stage `{stage}` has no commit in `{}`: run it first",
                    store.url()
                )
            })?;
        if commit.kind != "quantize" {
            return Err(format!(
                "stage `{stage}` is a `{}` stage, not a cache (`quantize`)",
                commit.kind
            ));
        }
        let get = |o: &str| {
            commit
                .outputs
                .get(o)
                .cloned()
                .ok_or_else(|| format!("stage `{stage}` has no `{o}` output"))
        };
        let (views, index_rec) = (get("views")?, get("index")?);
        let index_ds = Dataset::new(store, stage, "index", index_rec);
        if index_ds.num_parts() != views.parts.len() {
            return Err(format!(
                "cache `{stage}`: `index` has {} parts but `views` {}",
                index_ds.num_parts(),
                views.parts.len()
            ));
        }
        let mut index = Vec::new();
        for p in 0..index_ds.num_parts() {
            let t = index_ds.read_part(p).map_err(|e| e.to_string())?;
            for b in &t.batches {
                index.extend(
                    table::index_from_batch(b, &index_ds.name(), p as u32)
                        .map_err(|e| e.to_string())?,
                );
            }
        }
        let mut by_id = HashMap::with_capacity(index.len());
        for (i, e) in index.iter().enumerate() {
            if by_id.insert(e.sample_id.clone(), i).is_some() {
                return Err(format!(
                    "cache `{stage}`: sample `{}` appears twice in the index",
                    e.sample_id
                ));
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

    /// The cache a stage input is wired to (`inputs: {cache: <quantize stage>}`).
    pub fn from_dataset(ds: &Dataset) -> Result<CacheReader, String> {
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

    fn part_bytes(&self, part: u32) -> Result<Bytes, String> {
        let mut last = self
            .last
            .lock()
            .map_err(|_| "cache reader lock poisoned".to_string())?;
        if let Some((p, b)) = last.as_ref() {
            if *p == part {
                return Ok(b.clone());
            }
        }
        let rec = self.views.parts.get(part as usize).ok_or_else(|| {
            format!(
                "cache `{}`: the index names part {part}, which does not exist",
                self.stage
            )
        })?;
        let b = fetch_verified(&self.store, rec).map_err(|e| e.to_string())?;
        *last = Some((part, b.clone()));
        Ok(b)
    }

    /// Decodes every view of `sample_id`.
    pub fn read_sample(&self, sample_id: &str) -> Result<CachedSample, String> {
        let e = self
            .entry(sample_id)
            .ok_or_else(|| format!("cache `{}` has no sample `{sample_id}`", self.stage))?;
        let bytes = self.part_bytes(e.part)?;
        let what = format!("cache `{}` part {}", self.stage, e.part);
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes)
            .and_then(|b| b.with_row_groups(vec![e.row_group as usize]).build())
            .map_err(|err| format!("{what}: {err}"))?;
        let mut rows = Vec::new();
        for b in reader {
            let b = b.map_err(|err| format!("{what}: {err}"))?;
            rows.extend(table::from_batch(&b, &what).map_err(|e| e.to_string())?);
        }
        if rows.len() != e.views as usize || rows.iter().any(|r| r.meta.sample_id != sample_id) {
            return Err(format!(
                "{what}: row group {} does not hold the {} views of `{sample_id}`",
                e.row_group, e.views
            ));
        }
        let views = rows
            .into_par_iter()
            .map(|r| {
                let maps = codec::decode(&r.code).map_err(|err| {
                    format!("{what}: sample `{sample_id}` view {}: {err}", r.meta.view)
                })?;
                Ok(CachedView { meta: r.meta, maps })
            })
            .collect::<Result<Vec<_>, String>>()?;
        Ok(CachedSample {
            sample_id: sample_id.into(),
            views,
        })
    }

    /// The metadata columns of every view (no blobs are decoded).
    pub fn metadata(&self) -> Result<Table, String> {
        let mut schema = None;
        let mut batches = Vec::new();
        for part in 0..self.views.parts.len() {
            let bytes = self.part_bytes(part as u32)?;
            let what = format!("cache `{}` part {part}", self.stage);
            let b = ParquetRecordBatchReaderBuilder::try_new(bytes)
                .map_err(|e| format!("{what}: {e}"))?;
            let keep: Vec<usize> = b
                .parquet_schema()
                .columns()
                .iter()
                .enumerate()
                .filter(|(_, c)| !BLOB_COLUMNS.contains(&c.path().parts()[0].as_str()))
                .map(|(i, _)| i)
                .collect();
            let mask = ProjectionMask::leaves(b.parquet_schema(), keep);
            let r = b
                .with_projection(mask)
                .build()
                .map_err(|e| format!("{what}: {e}"))?;
            for batch in r {
                let batch = batch.map_err(|e| format!("{what}: {e}"))?;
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
    /// `split = 'train' AND valid_fraction > 0.5`.
    pub fn select(&self, predicate: &str) -> Result<Vec<String>, String> {
        let meta = self.metadata()?;
        let kept = pipeline::query::filter_where(&meta, predicate).map_err(|e| e.to_string())?;
        let mut ids = std::collections::HashSet::new();
        for b in &kept.batches {
            let s = crate::tables::columns::col::<arrow::array::StringArray>(
                b,
                "sample_id",
                "cache metadata",
            )
            .map_err(|e| e.to_string())?;
            ids.extend(s.iter().flatten().map(str::to_string));
        }
        Ok(self
            .sample_ids()
            .filter(|s| ids.contains(*s))
            .map(str::to_string)
            .collect())
    }
}

/// Decodes a whole cache part (for tests and tools).
pub fn decode_part(bytes: Bytes, what: &str) -> Result<Vec<CachedView>, String> {
    let t = decode_parquet(bytes, what).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    for b in &t.batches {
        for r in table::from_batch(b, what).map_err(|e| e.to_string())? {
            let maps = codec::decode(&r.code).map_err(|e| format!("{what}: {e}"))?;
            out.push(CachedView { meta: r.meta, maps });
        }
    }
    Ok(out)
}
