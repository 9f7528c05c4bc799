//! Files a stage opens by the names its input tables hold (images, depth maps): their content
//! goes into the stage's part keys, so overwriting an image under the same name reruns what
//! reads it. Hashes come through the engine's stat cache (`pipeline::filehash`).

use std::collections::BTreeSet;

use pipeline::fingerprint::Digest;
use pipeline::stage::{PartInput, StageContext, StageResult};

/// One digest of named files: each distinct path with its content hash, sorted. A file that
/// cannot be read hashes as such (the stage itself reports the error when it runs).
pub fn digest<'a>(d: &mut Digest, label: &str, paths: impl IntoIterator<Item = &'a str>) {
    let paths: BTreeSet<&str> = paths.into_iter().collect();
    for p in paths {
        let h = pipeline::filehash::hash_named(p).unwrap_or_else(|e| format!("unreadable: {e}"));
        d.field(label, p).field("content", &h);
    }
}

/// The single part of a one-part stage, keyed by the content of its table inputs `slots` and
/// of the files in `paths`.
pub fn one_part<'a>(
    ctx: &StageContext,
    slots: &[&str],
    label: &str,
    paths: impl IntoIterator<Item = &'a str>,
) -> StageResult<Option<Vec<PartInput>>> {
    let mut d = Digest::new();
    for s in slots {
        if ctx.inputs.contains_key(*s) {
            d.field(s, &ctx.input_content(s)?);
        }
    }
    digest(&mut d, label, paths);
    Ok(Some(vec![PartInput {
        digest: d.finish(),
        label: "the whole stage".into(),
    }]))
}

/// The `image` column of every part of the dataset at `slot` (read alone, no blobs).
pub fn image_column(ctx: &StageContext, slot: &str, column: &str) -> StageResult<Vec<String>> {
    let ds = ctx.dataset(slot)?;
    let mut out = Vec::new();
    for i in 0..ds.num_parts() {
        out.extend(text_column(ds, i, column)?);
    }
    Ok(out)
}

/// The non-null values of text column `column` of part `part` of `ds` (read alone).
pub fn text_column(
    ds: &pipeline::dataset::Dataset,
    part: usize,
    column: &str,
) -> StageResult<Vec<String>> {
    let t = ds.read_part_columns(part, &[column])?;
    let mut out = Vec::new();
    for b in &t.batches {
        let c = crate::tables::columns::col::<arrow::array::StringArray>(b, column, &ds.name())?;
        out.extend(c.iter().flatten().map(str::to_string));
    }
    Ok(out)
}
