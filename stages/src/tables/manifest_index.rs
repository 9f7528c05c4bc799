//! The manifest by image path, for the stages that look views up in it (the ground-truth
//! `teacher`, `eval`, `colmap`). A `HashMap<String, ManifestRow>` of a 667K-row manifest costs
//! seven allocations a row to build and as many to drop (1.5 s of a 2.6 s no-op rerun,
//! measured); this index keeps the Arrow columns as read and a map from a 64-bit hash of the
//! image path to its row, and decodes a row only when it is asked for.

use std::collections::HashMap;
use std::hash::BuildHasher;
use std::sync::Arc;

use pipeline::dataset::Table;
use pipeline::fingerprint::Digest;
use pipeline::stage::{StageContext, StageResult};

use crate::tables::manifest::{Columns, ManifestRow};

/// Manifest rows by image path: the index the stages build, or a map a test builds by hand.
pub trait RowsByImage: Sync {
    /// The row of `image` (a copy), if the manifest has one.
    fn row(&self, image: &str) -> Option<ManifestRow>;
}

impl RowsByImage for HashMap<String, ManifestRow> {
    fn row(&self, image: &str) -> Option<ManifestRow> {
        self.get(image).cloned()
    }
}

/// See the module doc. Where an image is listed twice, the later row wins (as when collecting
/// rows into a map).
pub struct ManifestIndex {
    batches: Vec<Columns>,
    /// Hash of the image path -> (batch, row).
    index: HashMap<u64, (u32, u32)>,
    /// Rows whose image's hash is already taken by another image (a 64-bit collision: in
    /// practice empty, but a wrong row must never be returned).
    collided: HashMap<String, (u32, u32)>,
    hasher: std::hash::RandomState,
}

impl ManifestIndex {
    pub fn new(t: &Table) -> StageResult<ManifestIndex> {
        let batches = t
            .batches
            .iter()
            .map(Columns::new)
            .collect::<StageResult<Vec<_>>>()?;
        let mut ix = ManifestIndex {
            index: HashMap::with_capacity(t.num_rows()),
            collided: HashMap::new(),
            hasher: std::hash::RandomState::new(),
            batches: Vec::new(),
        };
        for (b, c) in batches.iter().enumerate() {
            for i in 0..c.len() {
                let img = c.image(i);
                let at = (b as u32, i as u32);
                let h = ix.hash(img);
                match ix.index.get(&h).copied() {
                    Some((b0, i0)) if batches[b0 as usize].image(i0 as usize) != img => {
                        ix.collided.insert(img.to_string(), at);
                    }
                    _ => {
                        ix.index.insert(h, at);
                    }
                }
            }
        }
        ix.batches = batches;
        Ok(ix)
    }

    fn hash(&self, image: &str) -> u64 {
        self.hasher.hash_one(image)
    }

    fn locate(&self, image: &str) -> Option<(usize, usize)> {
        let (b, i) = self.index.get(&self.hash(image))?;
        let (b, i) = (*b as usize, *i as usize);
        if self.batches[b].image(i) == image {
            return Some((b, i));
        }
        self.collided
            .get(image)
            .map(|&(b, i)| (b as usize, i as usize))
    }

    /// Adds the part-key content of `image`'s row to `d` (see `Columns::digest_row`,
    /// without decoding the row) and returns its depth path; `None` if there is no such row.
    pub fn digest_row(&self, image: &str, d: &mut Digest) -> Option<Option<&str>> {
        self.locate(image)
            .map(|(b, i)| self.batches[b].digest_row(i, d))
    }

    /// Number of distinct images.
    pub fn len(&self) -> usize {
        self.index.len() + self.collided.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl RowsByImage for ManifestIndex {
    fn row(&self, image: &str) -> Option<ManifestRow> {
        self.locate(image).map(|(b, i)| self.batches[b].row(i))
    }
}

/// The manifest at `slot` by image path, read once per stage instance (kept in `cell`): the
/// ground truth `teacher`, `eval` and `colmap` look their views up in.
pub fn by_image(
    ctx: &StageContext,
    slot: &str,
    cell: &std::sync::OnceLock<Arc<ManifestIndex>>,
) -> StageResult<Arc<ManifestIndex>> {
    if let Some(m) = cell.get() {
        return Ok(m.clone());
    }
    // Every column but where a row was read from (`source`, `line`: a fifth of the bytes).
    let ds = ctx.dataset(slot)?;
    let full = crate::tables::manifest::schema();
    let wanted: Vec<&str> = full
        .fields()
        .iter()
        .map(|f| f.name().as_str())
        .filter(|n| *n != "source" && *n != "line")
        .collect();
    let mut batches = Vec::new();
    for i in 0..ds.num_parts() {
        batches.extend(ds.read_part_columns(i, &wanted)?.batches);
    }
    let projected = batches
        .first()
        .map_or_else(crate::tables::manifest::schema, |b| b.schema());
    let index = ManifestIndex::new(&Table::new(projected, batches))?;
    Ok(cell.get_or_init(|| Arc::new(index)).clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(image: &str, frame: u32) -> ManifestRow {
        ManifestRow {
            image: image.into(),
            scene: "s".into(),
            dataset: "d".into(),
            split: "train".into(),
            frame,
            width: 8,
            height: 6,
            intrinsics: None,
            depth: frame.is_multiple_of(2).then(|| format!("/d/{frame}.npy")),
            pose: None,
            stride: 1,
            source: "m.csv".into(),
            line: frame as u64 + 2,
        }
    }

    #[test]
    fn finds_every_row_across_batches_and_nothing_else() {
        let rows: Vec<_> = (0..50).map(|i| row(&format!("/i/{i}.png"), i)).collect();
        let mut t = crate::tables::manifest::to_table(&rows[..20]).unwrap();
        t.batches.extend(
            crate::tables::manifest::to_table(&rows[20..])
                .unwrap()
                .batches,
        );
        let ix = ManifestIndex::new(&t).unwrap();
        assert_eq!(ix.len(), 50);
        for r in &rows {
            assert_eq!(ix.row(&r.image).as_ref(), Some(r));
        }
        assert_eq!(ix.row("/i/50.png"), None);
        assert_eq!(ix.row(""), None);
    }

    #[test]
    fn a_row_digested_from_the_columns_equals_the_decoded_row_digested() {
        let mut rows: Vec<_> = (0..6).map(|i| row(&format!("/i/{i}.png"), i)).collect();
        rows[1].intrinsics = Some(crate::tables::manifest::Intrinsics {
            fx: 5.0,
            fy: 5.5,
            cx: 3.5,
            cy: 2.5,
        });
        rows[2].pose = Some(ott3r_geom::CamToWorld::from_row(&[0.5; 12]));
        let ix = ManifestIndex::new(&crate::tables::manifest::to_table(&rows).unwrap()).unwrap();
        let mut keys = std::collections::BTreeSet::new();
        for r in &rows {
            let (mut a, mut b) = (Digest::new(), Digest::new());
            r.digest_into(&mut a);
            let depth = ix.digest_row(&r.image, &mut b).unwrap();
            assert_eq!(a.finish(), b.finish(), "{}", r.image);
            assert_eq!(depth, r.depth.as_deref());
            keys.insert(a.finish());
        }
        assert_eq!(keys.len(), rows.len(), "every row has its own key");
        assert!(ix.digest_row("/nope.png", &mut Digest::new()).is_none());
    }

    #[test]
    fn a_hash_collision_returns_the_right_row() {
        let rows = vec![row("/a.png", 0), row("/b.png", 1)];
        let t = crate::tables::manifest::to_table(&rows).unwrap();
        let mut ix = ManifestIndex::new(&t).unwrap();
        // Make `/b.png`'s hash name `/a.png`'s row, as a collision would, and `/b.png` go to
        // the fallback.
        let ha = ix.hash("/a.png");
        let hb = ix.hash("/b.png");
        let at_a = ix.index[&ha];
        let at_b = ix.index.insert(hb, at_a).unwrap();
        ix.collided.insert("/b.png".into(), at_b);
        assert_eq!(ix.row("/a.png").unwrap().frame, 0);
        assert_eq!(ix.row("/b.png").unwrap().frame, 1);
    }
}
