//! What export reads of its inputs: the scenes of a teacher table (their samples in chain
//! order, the parts holding each, their images), and the teacher part with its masks that the
//! samples being placed come from.

use std::collections::HashMap;

use pipeline::stage::StageResult;

use super::frames;
use crate::tables::masks::{self, ViewMask};
use crate::tables::views::{self, TeacherView};

pub(super) fn index_masks(m: Vec<ViewMask>) -> HashMap<(String, u32), ViewMask> {
    m.into_iter()
        .map(|m| ((m.sample_id.clone(), m.view), m))
        .collect()
}

/// The scenes of a teacher table, read from its small columns only: per scene (in order of
/// first appearance) its samples in the order the chain places them, with the parts that hold
/// each, and its distinct images with their frame index.
pub(super) struct SceneIndex(pub(super) Vec<IndexedScene>);

pub(super) struct IndexedScene {
    pub(super) dataset: String,
    pub(super) scene: String,
    pub(super) samples: Vec<(String, Vec<usize>)>,
    pub(super) images: Vec<(String, u32)>,
    /// Teacher rows (views) of the scene.
    pub(super) views: u64,
}

impl SceneIndex {
    pub(super) fn read(teacher: &pipeline::dataset::Dataset) -> StageResult<SceneIndex> {
        use crate::tables::columns::col;
        use arrow::array::{StringArray, UInt32Array};
        struct Acc {
            dataset: String,
            scene: String,
            frames: Vec<(String, u32)>,
            parts: HashMap<String, Vec<usize>>,
            images: HashMap<String, u32>,
        }
        let mut scenes: Vec<Acc> = Vec::new();
        let mut at: HashMap<(String, String), usize> = HashMap::new();
        for part in 0..teacher.num_parts() {
            let t = teacher
                .read_part_columns(part, &["sample_id", "dataset", "scene", "image", "frame"])?;
            for b in &t.batches {
                let what = teacher.name();
                let s = |n: &str| col::<StringArray>(b, n, &what);
                let (ids, ds, sc, im) = (s("sample_id")?, s("dataset")?, s("scene")?, s("image")?);
                let fr = col::<UInt32Array>(b, "frame", &what)?;
                for r in 0..b.num_rows() {
                    let key = (ds.value(r).to_string(), sc.value(r).to_string());
                    let k = *at.entry(key.clone()).or_insert_with(|| {
                        scenes.push(Acc {
                            dataset: key.0,
                            scene: key.1,
                            frames: Vec::new(),
                            parts: HashMap::new(),
                            images: HashMap::new(),
                        });
                        scenes.len() - 1
                    });
                    let a = &mut scenes[k];
                    let id = ids.value(r);
                    a.frames.push((id.to_string(), fr.value(r)));
                    let ps = a.parts.entry(id.to_string()).or_default();
                    if ps.last() != Some(&part) {
                        ps.push(part);
                    }
                    a.images
                        .entry(im.value(r).to_string())
                        .or_insert(fr.value(r));
                }
            }
        }
        Ok(SceneIndex(
            scenes
                .into_iter()
                .map(|mut a| {
                    let order =
                        frames::sample_order(a.frames.iter().map(|(id, f)| (id.as_str(), *f)));
                    let samples = order
                        .into_iter()
                        .map(|id| {
                            let p = a.parts.remove(&id).unwrap_or_default();
                            (id, p)
                        })
                        .collect();
                    let mut images: Vec<(String, u32)> = a.images.into_iter().collect();
                    images.sort_by(|x, y| (x.1, &x.0).cmp(&(y.1, &y.0)));
                    IndexedScene {
                        dataset: a.dataset,
                        scene: a.scene,
                        samples,
                        images,
                        views: a.frames.len() as u64,
                    }
                })
                .collect(),
        ))
    }
}

/// The teacher part (and its masks) that the samples being placed come from: parts are read
/// once each when the samples come in the teacher's order, as `sample` writes them.
pub(super) struct PartCache<'a> {
    pub(super) teacher: &'a pipeline::dataset::Dataset,
    /// The `filter` stage's masks when they come part by part beside the views.
    pub(super) masks: Option<&'a pipeline::dataset::Dataset>,
    pub(super) at: Option<(
        usize,
        HashMap<String, Vec<TeacherView>>,
        HashMap<(String, u32), ViewMask>,
    )>,
}

impl PartCache<'_> {
    /// The views of `sample_id` (held in `parts`) and their masks.
    pub(super) fn take(
        &mut self,
        sample_id: &str,
        parts: &[usize],
        whole: Option<&HashMap<(String, u32), ViewMask>>,
    ) -> StageResult<(Vec<TeacherView>, HashMap<(String, u32), ViewMask>)> {
        let mut views = Vec::new();
        let mut masks = HashMap::new();
        for &p in parts {
            if self.at.as_ref().map(|a| a.0) != Some(p) {
                let mut by: HashMap<String, Vec<TeacherView>> = HashMap::new();
                for v in views::from_table(&self.teacher.read_part(p)?)? {
                    by.entry(v.sample_id.clone()).or_default().push(v);
                }
                let m = match self.masks {
                    Some(d) => index_masks(masks::from_table(&d.read_part(p)?)?),
                    None => HashMap::new(),
                };
                self.at = Some((p, by, m));
            }
            let (_, by, m) = self.at.as_mut().expect("just loaded");
            let vs = by.remove(sample_id).unwrap_or_default();
            for v in &vs {
                let key = (v.sample_id.clone(), v.view);
                if let Some(mask) = whole.map_or_else(|| m.remove(&key), |w| w.get(&key).cloned()) {
                    masks.insert(key, mask);
                }
            }
            views.extend(vs);
        }
        Ok((views, masks))
    }
}
