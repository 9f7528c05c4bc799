//! How `teacher` splits its samples into parts and what each part's key covers: each scene's
//! samples in chunks of `samples_per_part`, so adding a scene or a dataset leaves the other
//! parts' keys alone; a part's digest holds its samples' rows, the manifest rows and depth
//! maps ground truth reads, or the images and the student's weights a network reads.

use std::collections::HashMap;
use std::sync::Arc;

use pipeline::stage::{StageContext, StageResult};

use super::stage::Teacher;
use crate::tables::manifest_index::ManifestIndex;
use crate::tables::samples::SampleRow;

impl Teacher {
    /// What one part's output depends on besides the params: its samples' rows, the manifest
    /// rows of their views (ground truth: depth path, pose, intrinsics) with the content of
    /// the depth maps, or (networks) the content of the images and of the student's weights.
    pub(super) fn part_digest(
        &self,
        ctx: &StageContext,
        samples: &[SampleRow],
        group: &[usize],
        by_image: Option<&ManifestIndex>,
        student: Option<&str>,
    ) -> StageResult<String> {
        let mut d = pipeline::fingerprint::Digest::new();
        if let Some(w) = student {
            d.field("student", w);
        }
        for &i in group {
            let s = &samples[i];
            s.digest_into(&mut d);
            for img in &s.images {
                match by_image {
                    Some(m) => match m.digest_row(img, &mut d) {
                        Some(depth) => {
                            if let Some(dp) = depth {
                                d.field(
                                    "depth",
                                    &pipeline::filehash::hash_named(dp)
                                        .unwrap_or_else(|e| format!("unreadable: {e}")),
                                );
                            }
                        }
                        None => {
                            d.field("row", "missing");
                        }
                    },
                    None => {
                        d.field(
                            "image",
                            &pipeline::filehash::hash_named(img)
                                .unwrap_or_else(|e| format!("unreadable: {e}")),
                        );
                    }
                }
            }
        }
        let _ = ctx;
        Ok(d.finish())
    }

    /// Parts: each scene's samples in table order, in chunks of `samples_per_part`, scenes in
    /// the order they first appear. Grouping by scene rather than by position keeps the parts of
    /// existing scenes (and so their keys) unchanged when a scene or a dataset is added.
    pub(super) fn groups(&self, ctx: &StageContext) -> StageResult<Arc<Vec<(String, Vec<usize>)>>> {
        if let Some(g) = self.groups.get() {
            return Ok(g.clone());
        }
        let g = self.group_samples(&self.samples(ctx)?);
        Ok(self.groups.get_or_init(|| Arc::new(g)).clone())
    }

    fn group_samples(&self, samples: &[SampleRow]) -> Vec<(String, Vec<usize>)> {
        let mut order: Vec<(String, Vec<usize>)> = Vec::new();
        let mut at: HashMap<(String, String), usize> = HashMap::new();
        for (i, s) in samples.iter().enumerate() {
            let k = (s.dataset.clone(), s.scene.clone());
            let g = *at.entry(k).or_insert_with(|| {
                order.push((format!("{}/{}", s.dataset, s.scene), Vec::new()));
                order.len() - 1
            });
            order[g].1.push(i);
        }
        let spp = self.p.common.samples_per_part;
        let mut out = Vec::new();
        for (scene, idx) in order {
            let chunks = idx.len().div_ceil(spp);
            for (c, chunk) in idx.chunks(spp).enumerate() {
                let label = if chunks == 1 {
                    format!("samples of {scene}")
                } else {
                    format!("samples {}..{} of {scene}", c * spp, c * spp + chunk.len())
                };
                out.push((label, chunk.to_vec()));
            }
        }
        if out.is_empty() {
            out.push(("no samples".into(), Vec::new()));
        }
        out
    }
}
