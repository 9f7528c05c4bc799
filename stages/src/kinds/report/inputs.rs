//! What the report's inputs hold, told apart by the kind of stage each comes from (stage and
//! slot names are the user's): models (`eval`, `colmap`), learning curves (`train`), latency
//! (`bench`), reconstructions (`export`) and ground truth for the export's error maps (a
//! manifest from `dataset`, `distill`, `ingest` or `synthetic`).

use std::collections::HashMap;

use arrow::array::{Array, Float64Array, StringArray};
use pipeline::dataset::{Dataset, Table};
use pipeline::stage::{StageContext, StageResult};

use super::model_rows::{ModelRows, METRICS};
use crate::tables::columns::col;
use crate::tables::latency::{self, LatencyRow};
use crate::tables::manifest::ManifestRow;
use crate::tables::train_log::{self, LogRow};

/// What an input is to the report, from the kind of its stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Role {
    /// Per-sample metrics: `eval`, `colmap`, or any other stage that writes `eval.samples`'s
    /// columns (a `command`).
    Model,
    /// A `train` stage's log.
    Curves,
    /// A `bench` stage's latency table.
    Bench,
    /// An `export` stage's frames.
    Export,
    /// A manifest with depth.
    Truth,
}

impl Role {
    /// The role of an input whose stage is of kind `kind`.
    pub(super) fn of(kind: &str) -> Role {
        match kind {
            "train" => Role::Curves,
            "bench" => Role::Bench,
            "export" => Role::Export,
            "dataset" | "distill" | "ingest" | "synthetic" => Role::Truth,
            _ => Role::Model,
        }
    }
}

/// An `export` input: its label, its stage and its frames table.
pub(super) struct Export {
    pub(super) label: String,
    pub(super) stage: String,
    pub(super) frames: Table,
}

/// Every input, read, in the recipe's order within each list.
#[derive(Default)]
pub(super) struct Inputs {
    pub(super) models: Vec<ModelRows>,
    /// Inputs with no rows (`label (`stage.output`)`): e.g. the COLMAP baseline where COLMAP
    /// is not installed.
    pub(super) empty: Vec<String>,
    /// Label, dataset name and rows of each training log.
    pub(super) curves: Vec<(String, String, Vec<LogRow>)>,
    /// Label and rows of each latency table.
    pub(super) benches: Vec<(String, Vec<LatencyRow>)>,
    pub(super) exports: Vec<Export>,
    /// Caption and path (relative to this stage's folder) of each exported scene's preview.
    pub(super) previews: Vec<(String, String)>,
    /// Ground-truth manifest rows by image path.
    pub(super) truth: HashMap<String, ManifestRow>,
}

impl Inputs {
    /// Reads every input of `ctx`, each table once.
    pub(super) fn gather(ctx: &StageContext) -> StageResult<Inputs> {
        let mut inputs = Inputs::default();
        for label in ctx.inputs.keys() {
            let ds = ctx.dataset(label)?;
            let t = ds.read_all()?;
            if ds.num_parts() == 0 {
                inputs.empty.push(format!("{label} (`{}`)", ds.name()));
                continue;
            }
            let kind = ctx.input_kind(label)?.unwrap_or_default();
            inputs.add(Role::of(&kind), label, ds, t)?;
        }
        Ok(inputs)
    }

    fn add(&mut self, role: Role, label: &str, ds: &Dataset, t: Table) -> StageResult<()> {
        match role {
            Role::Export => self.add_export(label, ds, t)?,
            Role::Truth => {
                let rows = crate::tables::manifest::from_table(&t)?;
                self.truth
                    .extend(rows.into_iter().map(|r| (r.image.clone(), r)));
            }
            Role::Curves => {
                let what = format!("learning curves of `{}`", ds.name());
                self.curves
                    .push((label.into(), ds.name(), train_log::read(&t, &what)?));
            }
            Role::Bench => {
                let what = format!("input `{label}` (`{}`)", ds.name());
                self.benches.push((label.into(), latency::read(&t, &what)?));
            }
            Role::Model => {
                let m = read_model(label, &ds.name(), &t)?;
                if m.scenes.is_empty() {
                    self.empty.push(format!("{label} (`{}`)", ds.name()));
                } else {
                    self.models.push(m);
                }
            }
        }
        Ok(())
    }

    /// An export: its frames, and a preview link per scene.
    fn add_export(&mut self, label: &str, ds: &Dataset, t: Table) -> StageResult<()> {
        let mut folders: Vec<String> = Vec::new();
        for b in &t.batches {
            let f = col::<StringArray>(b, "folder", &ds.name())?;
            folders.extend((0..b.num_rows()).map(|i| f.value(i).to_string()));
        }
        folders.sort();
        folders.dedup();
        let stage = ds.stage.clone();
        self.previews.extend(folders.iter().map(|f| {
            (
                format!("{label}: {f}"),
                format!("../{stage}/{f}/preview.png"),
            )
        }));
        self.exports.push(Export {
            label: label.into(),
            stage,
            frames: t,
        });
        Ok(())
    }

    /// True when nothing the report can show came in.
    pub(super) fn shows_nothing(&self) -> bool {
        self.models.is_empty()
            && self.curves.is_empty()
            && self.benches.is_empty()
            && self.exports.is_empty()
    }
}

/// An `eval.samples`-like table as one model's rows.
fn read_model(label: &str, name: &str, t: &Table) -> StageResult<ModelRows> {
    let what = format!("input `{label}` (`{name}`)");
    let mut scenes = Vec::new();
    let mut values = vec![Vec::new(); METRICS.len()];
    for b in &t.batches {
        let sc = col::<StringArray>(b, "scene", &what)?;
        scenes.extend((0..b.num_rows()).map(|i| sc.value(i).to_string()));
        for (k, (m, _)) in METRICS.iter().enumerate() {
            let c = col::<Float64Array>(b, m, &what)?;
            values[k].extend((0..b.num_rows()).map(|i| {
                if c.is_null(i) {
                    f64::NAN
                } else {
                    c.value(i)
                }
            }));
        }
    }
    Ok(ModelRows {
        label: label.into(),
        stage: name.to_string(),
        scenes,
        values,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kind the report reads is recognised by name; any other stage counts as a model
    /// (its table must have eval's columns).
    #[test]
    fn inputs_are_told_apart_by_their_stage_kind() {
        for (kind, role) in [
            ("eval", Role::Model),
            ("colmap", Role::Model),
            ("command", Role::Model),
            ("train", Role::Curves),
            ("bench", Role::Bench),
            ("export", Role::Export),
            ("distill", Role::Truth),
            ("dataset", Role::Truth),
            ("ingest", Role::Truth),
            ("synthetic", Role::Truth),
        ] {
            assert_eq!(Role::of(kind), role, "{kind}");
        }
        let r = crate::registry();
        for kind in [
            "eval",
            "colmap",
            "train",
            "bench",
            "export",
            "distill",
            "dataset",
            "ingest",
            "synthetic",
        ] {
            assert!(r.get(kind).is_some(), "no kind `{kind}`");
        }
    }
}
