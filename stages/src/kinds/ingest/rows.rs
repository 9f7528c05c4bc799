//! One row's checks: a raw row parsed into a manifest row (ids, intrinsics or `K`, a rigid
//! pose), its image's size read or checked, and the `rejected` table of the rows that fail.

use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{StageError, StageResult, TableDoc};
use rayon::prelude::*;

use super::csv::{resolve, RawRow};
use super::{CheckFiles, CheckMode, Ingest};
use crate::tables::manifest::{Intrinsics, ManifestRow};
use ott3r_geom::CamToWorld;

/// Why one row is rejected (its `reason` in the `rejected` table).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RowError {
    #[error("wrong number of fields ({0})")]
    Arity(String),
    /// A required column (`image`, `scene`) is empty.
    #[error("empty `{0}`")]
    Empty(&'static str),
    #[error("empty `dataset` (add the column or set the `dataset` param)")]
    NoDataset,
    #[error("column `{column}`: `{value}` is not a non-negative integer")]
    NotAnInteger { column: String, value: String },
    #[error("column `{column}`: `{value}` is not a number")]
    NotANumber { column: String, value: String },
    #[error("intrinsics need all of `fx`, `fy`, `cx`, `cy`")]
    PartialIntrinsics,
    #[error("column `K`: expected 9 numbers (3x3 row-major), got {0}")]
    KLength(usize),
    #[error("intrinsics: `fx` and `fy` must be finite and positive and `cx`, `cy` finite (fx {fx}, fy {fy}, cx {cx}, cy {cy})")]
    BadIntrinsics { fx: f64, fy: f64, cx: f64, cy: f64 },
    #[error("column `pose`: not finite")]
    PoseNotFinite,
    #[error("column `pose`: expected 12 (3x4) or 16 (4x4) numbers, got {0}")]
    PoseLength(usize),
    /// Not a rigid pose: the bottom row of a 4x4, or a rotation off by more than the tolerance
    /// (the words say which).
    #[error("column `pose`: {0}")]
    NotRigid(String),
}

/// One bad row.
#[derive(Debug, Clone)]
pub struct Rejected {
    pub source: String,
    pub line: u64,
    pub image: String,
    pub reason: String,
}

impl Ingest {
    /// Parses and checks one row (without touching files).
    pub(super) fn parse_row(&self, r: &RawRow) -> Result<ManifestRow, RowError> {
        if let Some(a) = &r.arity {
            return Err(RowError::Arity(a.to_string()));
        }
        let get = |k: &str| r.get(k);
        let image = get("image").ok_or(RowError::Empty("image"))?;
        let scene = get("scene").ok_or(RowError::Empty("scene"))?;
        let dataset = match (get("dataset"), &self.p.dataset) {
            (Some(d), _) => d.to_string(),
            (None, Some(d)) => d.clone(),
            (None, None) => return Err(RowError::NoDataset),
        };
        let split = get("split")
            .map(str::to_string)
            .unwrap_or_else(|| self.p.split.clone());
        let frame = int_field(r, "frame")?;
        let (width, height) = (int_field(r, "width")?, int_field(r, "height")?);
        let intrinsics = intrinsics_of(r)?;
        let pose = get("pose").map(pose_of).transpose()?;
        Ok(ManifestRow {
            image: resolve(image, &r.base),
            scene: scene.to_string(),
            dataset,
            split,
            frame: frame.unwrap_or(u32::MAX), // filled from row order below
            width: width.unwrap_or(0),
            height: height.unwrap_or(0),
            intrinsics,
            depth: get("depth").map(|d| resolve(d, &r.base)),
            pose,
            stride: 1,
            source: r.source.to_string(),
            line: r.line,
        })
    }

    /// Reads the header of every image that needs it, in parallel.
    pub(super) fn check_files(&self, rows: &mut [ManifestRow]) -> Vec<Option<String>> {
        rows.par_iter_mut()
            .map(|r| {
                if self.p.check_files == CheckFiles::Header(false) {
                    if r.width == 0 || r.height == 0 {
                        return Some(
                            "`width` and `height` are required when `check_files: false`".into(),
                        );
                    }
                    return None;
                }
                let size = if self.p.check_files == CheckFiles::Mode(CheckMode::Decode) {
                    crate::io::image::decode_rgb(&r.image).map(|i| (i.width, i.height))
                } else {
                    crate::io::image::image_size(&r.image)
                };
                match size {
                    Ok((w, h)) => {
                        if (r.width != 0 && r.width != w) || (r.height != 0 && r.height != h) {
                            return Some(format!(
                                "the CSV says {}x{} but `{}` is {w}x{h}",
                                r.width, r.height, r.image
                            ));
                        }
                        r.width = w;
                        r.height = h;
                        None
                    }
                    Err(e) => Some(e.to_string()),
                }
            })
            .collect()
    }
}

/// `ingest.rejected`: the rows `on_error: skip` left out.
fn rejected_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("source", DataType::Utf8, false),
        Field::new("line", DataType::UInt64, false),
        Field::new("image", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]))
}

/// The `ingest.rejected` layout.
pub(super) const REJECTED_TABLE: TableDoc = TableDoc {
    schema: rejected_schema,
    columns: &[&[
        (&["source"], "the CSV"),
        (&["line"], "its line (1-based, header = line 1)"),
        (&["image"], "the image as written"),
        (&["reason"], "what is wrong"),
    ]],
    notes: Some("schemas/manifest.md"),
};

pub(super) fn rejected_table(rej: &[Rejected]) -> StageResult<Table> {
    let schema = rejected_schema();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.source.as_str()),
        )),
        Arc::new(UInt64Array::from_iter_values(rej.iter().map(|r| r.line))),
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.image.as_str()),
        )),
        Arc::new(StringArray::from_iter_values(
            rej.iter().map(|r| r.reason.as_str()),
        )),
    ];
    Ok(Table::from_batch(
        RecordBatch::try_new(schema, cols).map_err(|e| StageError::new(e.to_string()))?,
    ))
}

/// The numbers of a `K` or `pose` cell (separated by spaces, `;` or `,`).
fn int_field(r: &RawRow, k: &str) -> Result<Option<u32>, RowError> {
    r.get(k)
        .map(|s| {
            s.parse::<u32>().map_err(|_| RowError::NotAnInteger {
                column: k.to_string(),
                value: s.to_string(),
            })
        })
        .transpose()
}

fn number_field(r: &RawRow, k: &str) -> Result<Option<f64>, RowError> {
    r.get(k)
        .map(|s| {
            s.parse::<f64>().map_err(|_| RowError::NotANumber {
                column: k.to_string(),
                value: s.to_string(),
            })
        })
        .transpose()
}

/// `fx`, `fy`, `cx`, `cy` (all or none), replaced by `K` where the row has one, then checked.
fn intrinsics_of(r: &RawRow) -> Result<Option<Intrinsics>, RowError> {
    let one = |k: &str| number_field(r, k);
    let mut intrinsics = match (one("fx")?, one("fy")?, one("cx")?, one("cy")?) {
        (Some(fx), Some(fy), Some(cx), Some(cy)) => Some(Intrinsics { fx, fy, cx, cy }),
        (None, None, None, None) => None,
        _ => return Err(RowError::PartialIntrinsics),
    };
    if let Some(k) = r.get("k") {
        let v = numbers(k, "K")?;
        if v.len() != 9 {
            return Err(RowError::KLength(v.len()));
        }
        intrinsics = Some(Intrinsics {
            fx: v[0],
            fy: v[4],
            cx: v[2],
            cy: v[5],
        });
    }
    if let Some(k) = &intrinsics {
        // `inf > 0` holds: finiteness first.
        if !(k.fx.is_finite()
            && k.fy.is_finite()
            && k.fx > 0.0
            && k.fy > 0.0
            && k.cx.is_finite()
            && k.cy.is_finite())
        {
            return Err(RowError::BadIntrinsics {
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            });
        }
    }
    Ok(intrinsics)
}

/// The `pose` column: 12 or 16 finite numbers of a rigid camera-to-world pose.
fn pose_of(s: &str) -> Result<CamToWorld, RowError> {
    let v = numbers(s, "pose")?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(RowError::PoseNotFinite);
    }
    match v.len() {
        12 => {}
        16 => {
            if let Some(m) = crate::tables::poses::bottom_row_problem(&v[12..16]) {
                return Err(RowError::NotRigid(m));
            }
        }
        n => return Err(RowError::PoseLength(n)),
    }
    // A camera-to-world pose is rigid: a rotation within the dataset adapters'
    // tolerance, taken to the nearest rotation as they do.
    let r: crate::tables::poses::Mat3 =
        std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]));
    if let Some(m) =
        crate::tables::poses::rotation_problem(&r, crate::tables::poses::ROTATION_TOLERANCE)
    {
        return Err(RowError::NotRigid(m));
    }
    Ok(crate::tables::poses::pose(&r, &[v[3], v[7], v[11]]))
}

fn numbers(s: &str, col: &str) -> Result<Vec<f64>, RowError> {
    s.split(|c: char| c.is_whitespace() || c == ';' || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<f64>().map_err(|_| RowError::NotANumber {
                column: col.to_string(),
                value: t.to_string(),
            })
        })
        .collect()
}
