//! What the store already holds of a stage: its part records, and whether the files a
//! commit or a record names are still the ones written.

use std::collections::{BTreeMap, HashMap};

use crate::dataset::{fetch_verified, record_key, PartRecord, StageCommit};
use crate::error::Result;
use crate::stale::{FileProblem, StaleReason};
use crate::store::{ObjectInfo, Store};

/// Problems of a commit's files against one listing of the stage folder; empty when intact.
pub(super) fn integrity(
    store: &Store,
    commit: &StageCommit,
    verify: bool,
) -> Result<Vec<StaleReason>> {
    let listed: HashMap<String, ObjectInfo> = store
        .list(&commit.stage)?
        .into_iter()
        .map(|o| (o.key.clone(), o))
        .collect();
    let mut problems = Vec::new();
    for f in commit.all_files() {
        let problem = match listed.get(&f.key) {
            None => Some(FileProblem::Missing),
            Some(o) if o.size != f.bytes => Some(FileProblem::Resized {
                bytes: o.size,
                committed: f.bytes,
            }),
            Some(o) => {
                let tag_changed = o.e_tag.is_some() && f.e_tag.is_some() && o.e_tag != f.e_tag;
                ((verify || tag_changed) && fetch_verified(store, f).is_err())
                    .then_some(FileProblem::Corrupt)
            }
        };
        if let Some(problem) = problem {
            problems.push(StaleReason::CommittedFile {
                key: f.key.clone(),
                problem,
            });
        }
    }
    Ok(problems)
}

/// Every readable part record of `stage`, by index (an unreadable record counts as absent:
/// its part is redone).
pub(super) fn all_records(store: &Store, stage: &str) -> Result<BTreeMap<usize, PartRecord>> {
    let listed = store.list(&format!("{stage}/_parts"))?;
    records_listed(store, stage, listed.iter())
}

/// The part records among `listed` (a listing of the stage's folder, made once per run: a
/// stage of 3,000 parts costs 0.1 s a listing).
pub(super) fn records_listed<'a>(
    store: &Store,
    stage: &str,
    listed: impl Iterator<Item = &'a ObjectInfo>,
) -> Result<BTreeMap<usize, PartRecord>> {
    let prefix = format!("{stage}/_parts/");
    let idx: Vec<usize> = listed
        .filter(|o| o.key.starts_with(&prefix))
        .filter_map(|o| {
            o.key
                .rsplit('/')
                .next()
                .and_then(|f| f.strip_prefix("part-"))
                .and_then(|f| f.strip_suffix(".json"))
                .and_then(|n| n.parse::<usize>().ok())
        })
        .collect();
    let keys: Vec<String> = idx.iter().map(|&i| record_key(stage, i)).collect();
    let bytes = store.get_many(&keys)?;
    Ok(idx
        .into_iter()
        .zip(bytes)
        .filter_map(|(i, b)| Some((i, crate::dataset::parse_record(&b?)?)))
        .collect())
}

/// True when the record's files are all present and unchanged (per `listed`).
pub(super) fn part_intact(
    store: &Store,
    rec: &PartRecord,
    listed: &HashMap<String, ObjectInfo>,
    verify: bool,
) -> bool {
    rec.outputs
        .values()
        .chain(rec.artifacts.iter())
        .all(|f| match listed.get(&f.key) {
            None => false,
            Some(o) if o.size != f.bytes => false,
            Some(o) => {
                let tag_changed = o.e_tag.is_some() && f.e_tag.is_some() && o.e_tag != f.e_tag;
                if verify || tag_changed {
                    fetch_verified(store, f).is_ok()
                } else {
                    true
                }
            }
        })
}
