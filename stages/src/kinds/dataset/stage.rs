//! The `dataset` stage: an evaluation dataset's folder (7-Scenes, DTU) -> the manifest with
//! ground truth, plus the ground-truth clouds and foreground masks it ships. The parsing is
//! in the adapters; this file is the engine wrapper (params, outputs, fingerprint).

use pipeline::stage::Context as _;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage, StageContext,
    StageError, StageResult, TableDoc, TypedStage,
};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::common::{self, Adapted, GtCloud, Mask};
use super::{dtu, sevenscenes};
use crate::tables::manifest::{self, Intrinsics};

/// Which layout `root` has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub enum Format {
    /// Microsoft RGB-D 7-Scenes (`<scene>/seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt}`).
    #[serde(rename = "7scenes")]
    SevenScenes,
    /// DTU in the MVSNet evaluation layout (`scanNN/{images,cams,mask}`, `Points/stl`).
    #[serde(rename = "dtu")]
    Dtu,
}

fn yes() -> bool {
    true
}

/// Params of `dataset`.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DatasetParams {
    /// `7scenes` or `dtu`.
    pub format: Format,
    /// The dataset's folder (relative to the recipe's folder, or absolute).
    pub root: String,
    /// Keep only these scenes: 7-Scenes scene folders (`chess`) or sequences
    /// (`chess/seq-01`), DTU scan folders (`scan24`). Default: all.
    #[serde(default)]
    pub scenes: Vec<String>,
    /// Split of every row. Default: 7-Scenes from `TrainSplit.txt`/`TestSplit.txt` (`test`
    /// for unlisted sequences), DTU `test`.
    #[serde(default)]
    pub split: Option<String>,
    /// `[fx, fy, cx, cy]` in pixels, 7-Scenes only. Default: the published 585, 585, 320, 240.
    #[serde(default)]
    pub intrinsics: Option<[f64; 4]>,
    /// Read every image's size from its header (and check depth maps match, and that the
    /// intrinsics fit). With `false` no image is opened and sizes are the datasets' native
    /// 640x480 (7-Scenes) and 1600x1200 (DTU). Default true.
    #[serde(default = "yes")]
    pub check_files: bool,
}

pub struct DatasetAdapter {
    p: DatasetParams,
}

impl TypedStage for DatasetAdapter {
    const KIND: &'static str = "dataset";
    // 2: poses are taken to the nearest rotation (7-Scenes' rotations are scaled by ~0.9999).
    const VERSION: u32 = 2;
    const DOC: &'static str = "Reads an evaluation dataset's folder (7-Scenes or DTU) into the manifest with intrinsics, poses and depth, plus its ground-truth clouds and masks; every malformed or missing file is reported as path:LINE.";
    const INPUTS: &'static [InputSlot] = &[];
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "manifest",
            doc: "one row per frame with intrinsics, camera-to-world pose and depth",
            columns: Columns::Fixed(manifest::TABLE),
        },
        OutputSlot {
            name: "gt_clouds",
            doc: "ground-truth point cloud per scene; empty for 7-Scenes",
            columns: Columns::Fixed(CLOUDS_TABLE),
        },
        OutputSlot {
            name: "masks",
            doc: "foreground mask per frame: DTU's `mask/` folder, else empty",
            columns: Columns::Fixed(MASKS_TABLE),
        },
    ];
    type Params = DatasetParams;
    fn new(p: DatasetParams) -> Result<Self, ParamError> {
        if p.root.trim().is_empty() {
            return Err(ParamError::at(
                "root",
                "`root` must name the dataset's folder",
            ));
        }
        if p.root.contains("://") {
            return Err(ParamError::at(
                "root",
                "`root` must be a local folder (its listing is read)",
            ));
        }
        if let Some(s) = p.scenes.iter().find(|s| s.trim().is_empty()) {
            return Err(ParamError::at("scenes", format!("empty scene name `{s}`")));
        }
        if p.split.as_deref().is_some_and(|s| s.trim().is_empty()) {
            return Err(ParamError::at("split", "`split` must not be empty"));
        }
        if let Some(k) = p.intrinsics {
            if p.format == Format::Dtu {
                return Err(ParamError::at(
                    "intrinsics",
                    "DTU's intrinsics come from its cam files; `intrinsics` is for 7scenes",
                ));
            }
            if !(k[0] > 0.0 && k[1] > 0.0 && k.iter().all(|v| v.is_finite())) {
                return Err(ParamError::at(
                    "intrinsics",
                    format!("`[fx, fy, cx, cy]` must be finite with fx, fy > 0, got {k:?}"),
                ));
            }
        }
        Ok(DatasetAdapter { p })
    }
}

/// Shown in the error; the rest is counted.
const MAX_SHOWN: usize = 50;

impl DatasetAdapter {
    fn adapt(&self, root: &Path) -> Adapted {
        // `scan24/` and `chess/seq-01/` (tab completion) name the same folders.
        let scenes: Vec<String> = self
            .p
            .scenes
            .iter()
            .map(|s| s.trim().trim_matches('/').to_string())
            .collect();
        match self.p.format {
            Format::SevenScenes => {
                let intrinsics = self
                    .p
                    .intrinsics
                    .map(|k| Intrinsics {
                        fx: k[0],
                        fy: k[1],
                        cx: k[2],
                        cy: k[3],
                    })
                    .unwrap_or(sevenscenes::INTRINSICS);
                let opts = sevenscenes::Options {
                    scenes,
                    split: self.p.split.clone(),
                    intrinsics,
                };
                sevenscenes::adapt(root, &opts)
            }
            Format::Dtu => dtu::adapt(
                root,
                &dtu::Options {
                    scenes,
                    split: self.p.split.clone(),
                },
            ),
        }
    }

    /// The fingerprint material of the root's listing (relative paths and sizes), so adding
    /// or removing a frame reruns the stage. `recipe_dir` resolves a relative `root` (the
    /// engine passes the recipe's folder); without it a relative root is not listed, which
    /// the value says.
    pub fn root_listing(&self, recipe_dir: Option<&Path>) -> serde_json::Value {
        let root = Path::new(&self.p.root);
        match (root.is_absolute(), recipe_dir) {
            (true, _) => {
                json!({ "root listing": common::listing_fingerprint(root, &self.listed()) })
            }
            (false, Some(d)) => {
                json!({ "root listing": common::listing_fingerprint(&d.join(root), &self.listed()) })
            }
            (false, None) => {
                json!({ "root listing": "not taken: relative root (write an absolute `root` to rerun when files change)" })
            }
        }
    }

    /// The folders whose listing decides the output: the asked-for scenes (their first path
    /// component; DTU's `Points` too, where the clouds are), or all of `root`.
    fn listed(&self) -> Vec<String> {
        if self.p.scenes.is_empty() {
            return Vec::new();
        }
        let mut v: Vec<String> = self
            .p
            .scenes
            .iter()
            .map(|s| {
                s.trim()
                    .trim_matches('/')
                    .split('/')
                    .next()
                    .unwrap_or_default()
                    .to_string()
            })
            .collect();
        if self.p.format == Format::Dtu {
            v.push("Points".into());
        }
        v.sort();
        v.dedup();
        v
    }
}

fn table(schema: SchemaRef, cols: Vec<ArrayRef>) -> StageResult<Table> {
    let b = RecordBatch::try_new(schema, cols).context("dataset table")?;
    Ok(Table::from_batch(b))
}

/// `<stage>.gt_clouds`: one ground-truth cloud per scene.
fn clouds_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("dataset", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("cloud", DataType::Utf8, false),
        Field::new("units", DataType::Utf8, false),
    ]))
}

const CLOUDS_TABLE: TableDoc = TableDoc {
    schema: clouds_schema,
    columns: &[&[
        (&["dataset", "scene"], "the scene"),
        (
            &["cloud"],
            "path of its ground-truth cloud (DTU's `Points/stl` PLY)",
        ),
        (&["units"], "the cloud's unit: `m` or `mm`"),
    ]],
    notes: None,
};

/// `<stage>.masks`: one foreground mask per frame.
fn masks_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("dataset", DataType::Utf8, false),
        Field::new("scene", DataType::Utf8, false),
        Field::new("frame", DataType::UInt32, false),
        Field::new("mask", DataType::Utf8, false),
    ]))
}

const MASKS_TABLE: TableDoc = TableDoc {
    schema: masks_schema,
    columns: &[&[
        (&["dataset", "scene"], "the scene"),
        (&["frame"], "the manifest `frame` the mask belongs to"),
        (
            &["mask"],
            "path of the frame's foreground mask image (DTU's `mask/` folder)",
        ),
    ]],
    notes: None,
};

fn clouds_table(c: &[GtCloud]) -> StageResult<Table> {
    let s = |f: fn(&GtCloud) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(c.iter().map(f)))
    };
    table(
        clouds_schema(),
        vec![
            s(|x| &x.dataset),
            s(|x| &x.scene),
            s(|x| &x.cloud),
            s(|x| x.units.as_str()),
        ],
    )
}

fn masks_table(m: &[Mask]) -> StageResult<Table> {
    let s = |f: fn(&Mask) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(m.iter().map(f)))
    };
    table(
        masks_schema(),
        vec![
            s(|x| &x.dataset),
            s(|x| &x.scene),
            Arc::new(UInt32Array::from_iter_values(m.iter().map(|x| x.frame))),
            s(|x| &x.mask),
        ],
    )
}

impl Stage for DatasetAdapter {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }

    /// The root's listing (names and sizes), so that adding or removing a frame reruns the
    /// stage. The engine gives this hook no recipe folder, so only an absolute `root` can be
    /// listed here (see [`DatasetAdapter::root_listing`]).
    fn extra_fingerprint(&self, recipe_dir: &Path) -> serde_json::Value {
        self.root_listing(Some(recipe_dir))
    }

    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }

    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let root = ctx.resolve(&self.p.root);
        if !root.is_dir() {
            return Err(StageError::new(format!(
                "`root`: `{}` is not a folder",
                root.display()
            )));
        }
        let mut a = self.adapt(&root);
        if self.p.check_files {
            common::check_files(&mut a.rows, &mut a.problems);
            a.problems.sort();
        }
        if !a.problems.is_empty() {
            let n = a.problems.len();
            let mut msg = format!(
                "{n} problem{} in `{}`:",
                if n == 1 { "" } else { "s" },
                root.display()
            );
            for p in a.problems.iter().take(MAX_SHOWN) {
                msg.push_str(&format!("\n  {p}"));
            }
            if a.problems.len() > MAX_SHOWN {
                msg.push_str(&format!(
                    "\n  ... and {} more",
                    a.problems.len() - MAX_SHOWN
                ));
            }
            return Err(StageError::new(msg));
        }
        if a.rows.is_empty() {
            let want = match self.p.format {
                Format::SevenScenes => "<scene>/seq-XX/frame-NNNNNN.color.png (or .color.jpg)",
                Format::Dtu => "scanNN/images/NNNNNNNN.png",
            };
            return Err(StageError::new(format!(
                "`{}` holds no frame (expected {want})",
                root.display()
            )));
        }
        for w in &a.warnings {
            tracing::warn!("dataset `{}`: {w}", ctx.stage);
        }
        let scenes = {
            let mut s: Vec<&str> = a.rows.iter().map(|r| r.scene.as_str()).collect();
            s.dedup(); // rows are sorted by scene
            s.len()
        };
        let summary = json!({
            "rows": a.rows.len(), "scenes": scenes, "gt_clouds": a.clouds.len(), "masks": a.masks.len(),
            "warnings": a.warnings,
        });
        let mut out = PartOutput {
            summary,
            ..Default::default()
        };
        out.tables
            .insert("manifest".into(), manifest::to_table(&a.rows)?);
        out.tables
            .insert("gt_clouds".into(), clouds_table(&a.clouds)?);
        out.tables.insert("masks".into(), masks_table(&a.masks)?);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(v: serde_json::Value) -> Result<DatasetParams, serde_json::Error> {
        serde_json::from_value(v)
    }

    #[test]
    fn params_are_checked() {
        let p = params(json!({"format": "7scenes", "root": "/data/7scenes"})).unwrap();
        assert!(p.check_files && p.scenes.is_empty() && p.split.is_none());
        assert!(
            params(json!({"format": "7scenes", "root": "x", "bogus": 1}))
                .unwrap_err()
                .to_string()
                .contains("bogus")
        );
        assert!(params(json!({"format": "eth3d", "root": "x"})).is_err());
        let p = params(json!({"format": "dtu", "root": "x", "intrinsics": [1, 1, 0, 0]})).unwrap();
        assert_eq!(
            DatasetAdapter::new(p).err().unwrap().path,
            vec!["intrinsics".to_string()]
        );
        let p =
            params(json!({"format": "7scenes", "root": "x", "intrinsics": [0, 1, 0, 0]})).unwrap();
        assert!(DatasetAdapter::new(p).is_err());
        let p =
            params(json!({"format": "dtu", "root": "/d", "scenes": ["scan1/", "scan2"]})).unwrap();
        assert_eq!(
            DatasetAdapter::new(p).ok().unwrap().listed(),
            vec!["Points", "scan1", "scan2"]
        );
    }
}
