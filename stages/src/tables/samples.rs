//! `sample.samples` as its consumers read it: one [`SampleRow`] per sample (`teacher`,
//! `colmap`). Its columns are declared beside
//! `crate::kinds::sample::stage::samples_schema`; the sampling rules: `schemas/samples.md`.

use arrow::array::{StringArray, UInt32Array, UInt64Array};
use pipeline::stage::{StageError, StageResult};

/// One row of `sample.samples`, as consumers (the teacher) read it.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleRow {
    pub sample_id: String,
    pub dataset: String,
    pub scene: String,
    pub split: String,
    pub strategy: String,
    pub seed: u64,
    pub frames: Vec<u32>,
    pub images: Vec<String>,
}

impl SampleRow {
    /// Adds the whole row to a part key (every field, length-prefixed; frames as their bits).
    pub fn digest_into(&self, d: &mut pipeline::fingerprint::Digest) {
        d.field("sample_id", &self.sample_id)
            .field("dataset", &self.dataset)
            .field("scene", &self.scene)
            .field("split", &self.split)
            .field("strategy", &self.strategy)
            .bytes("seed", &self.seed.to_le_bytes());
        let frames: Vec<u8> = self.frames.iter().flat_map(|f| f.to_le_bytes()).collect();
        d.bytes("frames", &frames);
        for img in &self.images {
            d.field("image", img);
        }
    }
}

/// Reads every sample of a samples dataset, in order.
pub fn read_samples(ds: &pipeline::dataset::Dataset) -> StageResult<Vec<SampleRow>> {
    read_samples_where(ds, None)
}

/// Reads the samples of a samples dataset for which the SQL `predicate` holds (all without
/// one), in order. A predicate that does not parse or names no column of the table is an error
/// naming it.
pub fn read_samples_where(
    ds: &pipeline::dataset::Dataset,
    predicate: Option<&str>,
) -> StageResult<Vec<SampleRow>> {
    use crate::tables::columns::col;
    use arrow::array::{Array, ListArray};
    let w = format!("samples table `{}`", ds.name());
    let mut t = ds.read_all()?;
    if let Some(p) = predicate {
        t = pipeline::query::filter_where(&t, p)
            .map_err(|e| StageError::new(format!("{w}: {e}")))?;
    }
    let mut out = Vec::with_capacity(t.num_rows());
    for b in &t.batches {
        let s = |n: &str| col::<StringArray>(b, n, &w);
        let (id, d, sc, sp, st) = (
            s("sample_id")?,
            s("dataset")?,
            s("scene")?,
            s("split")?,
            s("strategy")?,
        );
        let seed = col::<UInt64Array>(b, "seed", &w)?;
        let frames = col::<ListArray>(b, "frames", &w)?;
        let images = col::<ListArray>(b, "images", &w)?;
        for i in 0..b.num_rows() {
            let f = frames.value(i);
            let f = f
                .as_any()
                .downcast_ref::<UInt32Array>()
                .ok_or_else(|| StageError::new(format!("{w}: `frames` must be List<UInt32>")))?;
            let im = images.value(i);
            let im = im
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| StageError::new(format!("{w}: `images` must be List<Utf8>")))?;
            out.push(SampleRow {
                sample_id: id.value(i).into(),
                dataset: d.value(i).into(),
                scene: sc.value(i).into(),
                split: sp.value(i).into(),
                strategy: st.value(i).into(),
                seed: seed.value(i),
                frames: f.values().to_vec(),
                images: (0..im.len()).map(|j| im.value(j).to_string()).collect(),
            });
        }
    }
    Ok(out)
}
