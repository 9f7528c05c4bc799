//! One row's checks: a raw row parsed into a manifest row (ids, intrinsics or `K`, a rigid
//! pose), its image's size read or checked, and the `rejected` table of the rows that fail.

use std::sync::Arc;

use arrow::array::{ArrayRef, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use pipeline::dataset::Table;
use pipeline::stage::{StageError, StageResult};
use rayon::prelude::*;

use super::csv::{numbers, resolve, RawRow};
use super::{CheckFiles, CheckMode, Ingest};
use crate::tables::manifest::{Intrinsics, ManifestRow};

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
    pub(super) fn parse_row(&self, r: &RawRow) -> Result<ManifestRow, String> {
        if let Some(a) = &r.arity {
            return Err(format!("wrong number of fields ({a})"));
        }
        let get = |k: &str| r.get(k);
        let image = get("image").ok_or("empty `image`")?;
        let scene = get("scene").ok_or("empty `scene`")?;
        let dataset = match (get("dataset"), &self.p.dataset) {
            (Some(d), _) => d.to_string(),
            (None, Some(d)) => d.clone(),
            (None, None) => {
                return Err("empty `dataset` (add the column or set the `dataset` param)".into())
            }
        };
        let split = get("split")
            .map(str::to_string)
            .unwrap_or_else(|| self.p.split.clone());
        let int = |k: &str| -> Result<Option<u32>, String> {
            get(k)
                .map(|s| {
                    s.parse::<u32>()
                        .map_err(|_| format!("column `{k}`: `{s}` is not a non-negative integer"))
                })
                .transpose()
        };
        let frame = int("frame")?;
        let (width, height) = (int("width")?, int("height")?);
        let one = |k: &str| -> Result<Option<f64>, String> {
            get(k)
                .map(|s| {
                    s.parse::<f64>()
                        .map_err(|_| format!("column `{k}`: `{s}` is not a number"))
                })
                .transpose()
        };
        let mut intrinsics = match (one("fx")?, one("fy")?, one("cx")?, one("cy")?) {
            (Some(fx), Some(fy), Some(cx), Some(cy)) => Some(Intrinsics { fx, fy, cx, cy }),
            (None, None, None, None) => None,
            _ => return Err("intrinsics need all of `fx`, `fy`, `cx`, `cy`".into()),
        };
        if let Some(k) = get("k") {
            let v = numbers(k, "K")?;
            if v.len() != 9 {
                return Err(format!(
                    "column `K`: expected 9 numbers (3x3 row-major), got {}",
                    v.len()
                ));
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
                return Err(format!("intrinsics: `fx` and `fy` must be finite and positive and `cx`, `cy` finite (fx {}, fy {}, cx {}, cy {})", k.fx, k.fy, k.cx, k.cy));
            }
        }
        let pose = match get("pose") {
            None => None,
            Some(s) => {
                let v = numbers(s, "pose")?;
                if v.iter().any(|x| !x.is_finite()) {
                    return Err("column `pose`: not finite".into());
                }
                match v.len() {
                    12 => {}
                    16 => {
                        if let Some(m) = crate::tables::poses::bottom_row_problem(&v[12..16]) {
                            return Err(format!("column `pose`: {m}"));
                        }
                    }
                    n => {
                        return Err(format!(
                            "column `pose`: expected 12 (3x4) or 16 (4x4) numbers, got {n}"
                        ))
                    }
                }
                // A camera-to-world pose is rigid: a rotation within the dataset adapters'
                // tolerance, taken to the nearest rotation as they do.
                let r: crate::tables::poses::Mat3 =
                    std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]));
                if let Some(m) = crate::tables::poses::rotation_problem(
                    &r,
                    crate::tables::poses::ROTATION_TOLERANCE,
                ) {
                    return Err(format!("column `pose`: {m}"));
                }
                Some(crate::tables::poses::pose(&r, &[v[3], v[7], v[11]]))
            }
        };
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
                    Err(e) => Some(e.into()),
                }
            })
            .collect()
    }
}

pub(super) fn rejected_table(rej: &[Rejected]) -> StageResult<Table> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("source", DataType::Utf8, false),
        Field::new("line", DataType::UInt64, false),
        Field::new("image", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]));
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
