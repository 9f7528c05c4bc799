//! The teacher's output table (`teacher.views`): one row per (sample, view) with the dense
//! maps at full precision. Written by every teacher model (pi3, ground truth), read by
//! `filter` and `quantize`. Column meanings: [`KEYS`] and [`MAPS`] (rendered in
//! `docs/reference/kinds/teacher.md`); how the labels are made: `schemas/teacher.md`.

use pipeline::stage::Context as _;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BinaryArray, FixedSizeListArray, RecordBatch, StringArray, UInt32Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{ColumnDocs, StageError, StageResult, TableDoc};

use crate::tables::columns::{bytes_f32, col, f32_bytes, pose_at, pose_column, pose_type};
use ott3r_geom::CamToWorld;

/// One view of one sample as the teacher saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherView {
    pub sample_id: String,
    /// Position of the view in the sample (0-based, the sample's order).
    pub view: u32,
    pub dataset: String,
    pub scene: String,
    pub split: String,
    /// `temporal` or `strided` (from `sample`).
    pub strategy: String,
    pub image: String,
    pub frame: u32,
    /// Size of the maps (the model's input resolution).
    pub width: u32,
    pub height: u32,
    /// Size of the source image; maps are `width / image_width` times its scale.
    pub image_width: u32,
    pub image_height: u32,
    /// Camera-frame points (OpenCV axes: x right, y down, z forward), row-major H x W.
    /// Units are the teacher's (metres for ground truth; pi3's are up to scale).
    pub local_points: Vec<[f32; 3]>,
    /// Confidence logits, H x W (sigmoid gives the confidence).
    pub conf: Vec<f32>,
    /// Camera-to-world `[R | t]` in the teacher's world frame.
    pub pose: CamToWorld,
    /// Which teacher produced it (`ground_truth`, `pi3`).
    pub model: String,
}

/// A teacher view holding a non-finite value, at the first one found; the message names the
/// sample, the view ([`TeacherView::label`]) and the pixel.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NonFiniteError {
    #[error("{label}: local_points[{row}, {col}] coordinate {coord} is {value} (the teacher produced a non-finite value)")]
    LocalPoint {
        label: String,
        row: usize,
        col: usize,
        coord: usize,
        value: f32,
    },
    #[error("{label}: conf[{row}, {col}] is NaN (the teacher produced a non-finite value)")]
    Conf {
        label: String,
        row: usize,
        col: usize,
    },
    #[error("{label}: the pose has a non-finite value")]
    Pose { label: String },
}

/// A stage's `?` on [`TeacherView::check_finite`]: the message is unchanged and the error stays
/// the source.
impl From<NonFiniteError> for pipeline::stage::StageError {
    fn from(e: NonFiniteError) -> Self {
        pipeline::stage::StageError::from_source(e)
    }
}

impl TeacherView {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// `sample `id` view k` for messages.
    pub fn label(&self) -> String {
        format!("sample `{}` view {}", self.sample_id, self.view)
    }
    /// The first non-finite value, as a message naming the sample, view and pixel.
    pub fn check_finite(&self) -> Result<(), NonFiniteError> {
        let w = self.width as usize;
        for (i, p) in self.local_points.iter().enumerate() {
            if let Some(c) = p.iter().position(|v| !v.is_finite()) {
                return Err(NonFiniteError::LocalPoint {
                    label: self.label(),
                    row: i / w,
                    col: i % w,
                    coord: c,
                    value: p[c],
                });
            }
        }
        if let Some(i) = self.conf.iter().position(|v| v.is_nan()) {
            return Err(NonFiniteError::Conf {
                label: self.label(),
                row: i / w,
                col: i % w,
            });
        }
        if self.pose.to_row().iter().any(|v| !v.is_finite()) {
            return Err(NonFiniteError::Pose {
                label: self.label(),
            });
        }
        Ok(())
    }
}

/// Meanings of the columns that say which view a row is, which the training cache
/// (`quantize`) carries over as they are.
pub const KEYS: ColumnDocs = &[
    (&["sample_id"], "from `sample.samples`"),
    (&["view"], "position of the view in the sample (0-based)"),
    (
        &["dataset", "scene", "split", "strategy"],
        "from the sample",
    ),
    (&["image"], "the image path / URL"),
    (&["frame"], "the manifest `frame` of the view"),
    (
        &["width", "height"],
        "size of the maps (the model's input resolution)",
    ),
    (
        &["image_width", "image_height"],
        "size of the source image (maps scale = width / image_width)",
    ),
    (
        &["model"],
        "the teacher: `ground_truth`, `pi3` or `student`",
    ),
];

/// Meanings of the teacher's own maps and pose.
pub const MAPS: ColumnDocs = &[
    (&["local_points"], "H x W x 3 float32 little-endian, row-major: camera-frame points, OpenCV axes (x right, y down, z forward); metres for `ground_truth`, pi3's units (up to scale) for `pi3`"),
    (&["conf"], "H x W float32 little-endian: confidence **logits** (sigmoid gives the confidence)"),
    (&["pose"], "camera-to-world `[R | t]` row-major, `world = R camera + t`; with `pose_refine: photometric` (networks only) view 0's is the camera head's and the others' are composed from view 0 by the photometric alignment of consecutive views, their translations in the points' unit"),
];

/// The `teacher.views` layout.
pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[KEYS, MAPS],
    notes: Some("schemas/teacher.md"),
};

pub fn schema() -> SchemaRef {
    let s = |n: &str| Field::new(n, DataType::Utf8, false);
    let u = |n: &str| Field::new(n, DataType::UInt32, false);
    Arc::new(Schema::new(vec![
        s("sample_id"),
        u("view"),
        s("dataset"),
        s("scene"),
        s("split"),
        s("strategy"),
        s("image"),
        u("frame"),
        u("width"),
        u("height"),
        u("image_width"),
        u("image_height"),
        Field::new("local_points", DataType::Binary, false),
        Field::new("conf", DataType::Binary, false),
        Field::new("pose", pose_type(), false),
        s("model"),
    ]))
}

/// Views -> one table.
pub fn to_table(views: &[TeacherView]) -> StageResult<Table> {
    let s = |f: &dyn Fn(&TeacherView) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(views.iter().map(f)))
    };
    let u = |f: &dyn Fn(&TeacherView) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(views.iter().map(f)))
    };
    let pts: Vec<Vec<u8>> = views
        .iter()
        .map(|v| f32_bytes(v.local_points.as_flattened()))
        .collect();
    let conf: Vec<Vec<u8>> = views.iter().map(|v| f32_bytes(&v.conf)).collect();
    let cols: Vec<ArrayRef> = vec![
        s(&|v| &v.sample_id),
        u(&|v| v.view),
        s(&|v| &v.dataset),
        s(&|v| &v.scene),
        s(&|v| &v.split),
        s(&|v| &v.strategy),
        s(&|v| &v.image),
        u(&|v| v.frame),
        u(&|v| v.width),
        u(&|v| v.height),
        u(&|v| v.image_width),
        u(&|v| v.image_height),
        Arc::new(BinaryArray::from_iter_values(pts.iter())),
        Arc::new(BinaryArray::from_iter_values(conf.iter())),
        pose_column(views.iter().map(|v| v.pose)),
        s(&|v| &v.model),
    ];
    let b = RecordBatch::try_new(schema(), cols).context("teacher views table")?;
    Ok(Table::from_batch(b))
}

/// A table with [`schema`] -> views; sizes of the blobs are checked against width x height.
pub fn from_table(t: &Table) -> StageResult<Vec<TeacherView>> {
    const W: &str = "teacher views table";
    let mut out = Vec::with_capacity(t.num_rows());
    for b in &t.batches {
        let s = |n: &str| col::<StringArray>(b, n, W);
        let u = |n: &str| col::<UInt32Array>(b, n, W);
        let (sid, ds, sc, sp, st, im, model) = (
            s("sample_id")?,
            s("dataset")?,
            s("scene")?,
            s("split")?,
            s("strategy")?,
            s("image")?,
            s("model")?,
        );
        let (view, frame, w, h, iw, ih) = (
            u("view")?,
            u("frame")?,
            u("width")?,
            u("height")?,
            u("image_width")?,
            u("image_height")?,
        );
        let pts = col::<BinaryArray>(b, "local_points", W)?;
        let conf = col::<BinaryArray>(b, "conf", W)?;
        let pose = col::<FixedSizeListArray>(b, "pose", W)?;
        for i in 0..b.num_rows() {
            let n = w.value(i) as usize * h.value(i) as usize;
            let bad = |what: &str| {
                StageError::new(format!(
                    "{W}: sample `{}` view {}: `{what}` does not hold {n} values for {}x{}",
                    sid.value(i),
                    view.value(i),
                    w.value(i),
                    h.value(i)
                ))
            };
            let p = bytes_f32(pts.value(i))
                .filter(|p| p.len() == 3 * n)
                .ok_or_else(|| bad("local_points"))?;
            let c = bytes_f32(conf.value(i))
                .filter(|c| c.len() == n)
                .ok_or_else(|| bad("conf"))?;
            out.push(TeacherView {
                sample_id: sid.value(i).into(),
                view: view.value(i),
                dataset: ds.value(i).into(),
                scene: sc.value(i).into(),
                split: sp.value(i).into(),
                strategy: st.value(i).into(),
                image: im.value(i).into(),
                frame: frame.value(i),
                width: w.value(i),
                height: h.value(i),
                image_width: iw.value(i),
                image_height: ih.value(i),
                local_points: p.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                conf: c,
                pose: pose_at(pose, i, W)?.ok_or_else(|| bad("pose"))?,
                model: model.value(i).into(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
pub(crate) fn test_view(sample: &str, view: u32, w: u32, h: u32) -> TeacherView {
    let n = (w * h) as usize;
    TeacherView {
        sample_id: sample.into(),
        view,
        dataset: "d".into(),
        scene: "s".into(),
        split: "train".into(),
        strategy: "temporal".into(),
        image: format!("/img/{view}.png"),
        frame: view,
        width: w,
        height: h,
        image_width: w,
        image_height: h,
        local_points: (0..n)
            .map(|i| [i as f32 * 0.01, -0.5, 1.0 + i as f32 * 0.001])
            .collect(),
        conf: (0..n).map(|i| (i % 7) as f32 - 3.0).collect(),
        pose: CamToWorld::from_row(&[1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, -2.0]),
        model: "ground_truth".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_round_trip_and_finite_check() {
        let v = vec![
            test_view("a/s/0000", 0, 4, 3),
            test_view("a/s/0000", 1, 4, 3),
        ];
        let t = to_table(&v).unwrap();
        assert_eq!(from_table(&t).unwrap(), v);
        let mut bad = v[1].clone();
        bad.local_points[5][2] = f32::NAN;
        let e = bad.check_finite().unwrap_err().to_string();
        assert!(
            e.contains("sample `a/s/0000` view 1: local_points[1, 1] coordinate 2 is NaN"),
            "{e}"
        );
        let mut bad = v[0].clone();
        bad.local_points[0][0] = f32::INFINITY;
        assert!(bad
            .check_finite()
            .unwrap_err()
            .to_string()
            .contains("is inf"));
        assert!(v[0].check_finite().is_ok());
    }
}
