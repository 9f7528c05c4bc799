//! `train.log`: one row per optimizer step ([`LogRow`]), written by `train` ([`table`]) and
//! read back by `report` ([`read`]) for its learning curves. Column meanings: [`TABLE`] for
//! the columns every log has, [`MORE`] for those that depend on the params and the loss
//! terms (rendered in `docs/reference/kinds/train.md`).

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, RecordBatch, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{Context as _, StageError, StageResult, TableDoc};
use serde::{Deserialize, Serialize};

/// One row of the training log: the step's own values, then its named values, each list in
/// the order of the log's columns. `train` keeps the rows so far with each checkpoint as JSON with every float as its
/// bit pattern (`f64::to_bits`), so a resumed run's log is bit-identical to an uninterrupted
/// one (decimal JSON floats do not always parse back to the same bits).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    pub step: u64,
    #[serde(with = "f64_bits")]
    pub lr: f64,
    #[serde(with = "f64_bits")]
    pub grad_norm: f64,
    #[serde(with = "f64_bits")]
    pub samples_per_s: f64,
    #[serde(with = "terms_bits")]
    pub terms: Vec<(String, f64)>,
    #[serde(with = "opt_terms_bits")]
    pub val: Option<Vec<(String, f64)>>,
    /// Gradient norm per parameter group (`grad_norm_<group>` columns).
    #[serde(default, with = "terms_bits")]
    pub groups: Vec<(String, f64)>,
    /// At validation steps: each loss term's own gradient norm per group, on this step's
    /// first micro-batch (`gterm_<term>_<group>` columns).
    #[serde(default, with = "opt_terms_bits")]
    pub probe: Option<Vec<(String, f64)>>,
    /// At validation steps with `select_split`: the selection samples' terms and scores
    /// (`sel_<name>` columns).
    #[serde(default, with = "opt_terms_bits")]
    pub sel: Option<Vec<(String, f64)>>,
}

mod f64_bits {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(v.to_bits())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        u64::deserialize(d).map(f64::from_bits)
    }
}

mod terms_bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(v: &[(String, f64)], s: S) -> Result<S::Ok, S::Error> {
        v.iter()
            .map(|(k, x)| (k.clone(), x.to_bits()))
            .collect::<Vec<_>>()
            .serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(String, f64)>, D::Error> {
        Ok(Vec::<(String, u64)>::deserialize(d)?
            .into_iter()
            .map(|(k, b)| (k, f64::from_bits(b)))
            .collect())
    }
}

mod opt_terms_bits {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    pub fn serialize<S: Serializer>(
        v: &Option<Vec<(String, f64)>>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        v.as_ref()
            .map(|v| {
                v.iter()
                    .map(|(k, x)| (k.clone(), x.to_bits()))
                    .collect::<Vec<_>>()
            })
            .serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<Vec<(String, f64)>>, D::Error> {
        Ok(Option::<Vec<(String, u64)>>::deserialize(d)?
            .map(|v| v.into_iter().map(|(k, b)| (k, f64::from_bits(b))).collect()))
    }
}

fn find(v: &[(String, f64)], name: &str) -> Option<f64> {
    v.iter().find(|(k, _)| k == name).map(|t| t.1)
}

impl LogRow {
    /// The step's `total` loss.
    pub fn total(&self) -> Option<f64> {
        self.term("total")
    }
    /// The training loss term `name` (column `name`).
    pub fn term(&self, name: &str) -> Option<f64> {
        find(&self.terms, name)
    }
    /// The validation value `name` (column `val_<name>`), at validation steps.
    pub fn val(&self, name: &str) -> Option<f64> {
        find(self.val.as_deref()?, name)
    }
    /// The selection samples' value `name` (column `sel_<name>`), at validation steps with
    /// `select_split`.
    pub fn sel(&self, name: &str) -> Option<f64> {
        find(self.sel.as_deref()?, name)
    }
}

/// The columns every training log has, in their order in it: the step's own four, then (after
/// the columns [`MORE`] describes) one gradient norm per parameter group.
pub fn schema() -> SchemaRef {
    let mut fields = vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("lr", DataType::Float64, false),
        Field::new("grad_norm", DataType::Float64, false),
        Field::new("samples_per_s", DataType::Float64, false),
    ];
    fields.extend(
        ott3r_nn::train::PARAM_GROUPS
            .iter()
            .map(|g| Field::new(format!("grad_norm_{g}"), DataType::Float64, true)),
    );
    Arc::new(Schema::new(fields))
}

pub const TABLE: TableDoc = TableDoc {
    schema,
    columns: &[&[
        (&["step"], "the optimizer step (0-based: steps done before it)"),
        (&["lr"], "its learning rate (linear warmup, then cosine to `min_lr`)"),
        (&["grad_norm"], "global L2 norm of the step's averaged gradient, before clipping"),
        (&["samples_per_s"], "training samples per second over the step"),
        (
            &[
                "grad_norm_encoder",
                "grad_norm_decoder",
                "grad_norm_point",
                "grad_norm_conf",
                "grad_norm_camera",
            ],
            "the same norm over one parameter group: the encoder (with its projection), the shared decoder, each head",
        ),
    ]],
    notes: None,
};

/// The log's columns that depend on the params and the model's loss terms.
pub const MORE: &str = "all Float64 and nullable; after `samples_per_s`, one column per loss term of the step (`total`, `local_pts_loss`, `normal_loss`, `camera_loss`, `conf_loss`, ...), then at validation steps (every `val_every`) `val_<name>` for each loss term and held-out score on `val_split` (`val_abs_rel`, `val_delta1`, `val_rra5`, `val_rra15`, `val_rta15`, `val_auc30`, `val_rot_err_median`, `val_trans_err_median` and the one-pose baseline's `val_rra5_identity`, `val_rra15_identity`, `val_rot_err_median_identity`), and with `select_split` `sel_<name>` for the same on that split; after the `grad_norm_<group>` columns, at validation steps, `gterm_<term>_<group>`: each weighted loss term's own gradient norm per group; null where a row has no value";

/// The log table of `rows`: the fixed columns ([`schema`]), one per loss term of the first
/// row, then the `val_`, `sel_`, `grad_norm_<group>` and `gterm_` columns ([`MORE`]).
pub fn table(rows: &[LogRow]) -> StageResult<Table> {
    let names: Vec<String> = rows
        .first()
        .map(|r| r.terms.iter().map(|(k, _)| k.clone()).collect())
        .unwrap_or_default();
    let mut fields = vec![
        Field::new("step", DataType::UInt64, false),
        Field::new("lr", DataType::Float64, false),
        Field::new("grad_norm", DataType::Float64, false),
        Field::new("samples_per_s", DataType::Float64, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step))),
        Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lr))),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.grad_norm),
        )),
        Arc::new(Float64Array::from_iter_values(
            rows.iter().map(|r| r.samples_per_s),
        )),
    ];
    for (j, n) in names.iter().enumerate() {
        fields.push(Field::new(n, DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| r.terms.get(j).map(|t| t.1)),
        )));
    }
    // Validation: the loss terms, then the held-out scores (`heldout`), in first-seen order.
    let mut val_names = names.clone();
    let mut sel_names: Vec<String> = Vec::new();
    let mut probe_names: Vec<String> = Vec::new();
    for r in rows {
        for (k, _) in r.val.iter().flatten() {
            if !val_names.contains(k) {
                val_names.push(k.clone());
            }
        }
        for (k, _) in r.sel.iter().flatten() {
            if !sel_names.contains(k) {
                sel_names.push(k.clone());
            }
        }
        for (k, _) in r.probe.iter().flatten() {
            if !probe_names.contains(k) {
                probe_names.push(k.clone());
            }
        }
    }
    let find = |v: &Option<Vec<(String, f64)>>, n: &str| {
        v.as_ref()
            .and_then(|v| v.iter().find(|(k, _)| k == n).map(|t| t.1))
    };
    for n in &val_names {
        fields.push(Field::new(format!("val_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.val, n)),
        )));
    }
    for n in &sel_names {
        fields.push(Field::new(format!("sel_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.sel, n)),
        )));
    }
    for g in ott3r_nn::train::PARAM_GROUPS {
        fields.push(Field::new(
            format!("grad_norm_{g}"),
            DataType::Float64,
            true,
        ));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter()
                .map(|r| r.groups.iter().find(|(k, _)| k == g).map(|t| t.1)),
        )));
    }
    for n in &probe_names {
        fields.push(Field::new(format!("gterm_{n}"), DataType::Float64, true));
        cols.push(Arc::new(Float64Array::from_iter(
            rows.iter().map(|r| find(&r.probe, n)),
        )));
    }
    let b = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).context("train log")?;
    Ok(Table::from_batch(b))
}

/// The rows of a log [`table`] wrote, for whatever reads it back (`report`'s learning
/// curves). Columns are told apart by their names (no loss term starts with `val_`, `sel_`,
/// `grad_norm_` or `gterm_`); nulls are left out of each row's lists, and a row without any
/// validation (selection, probe) value has `None` there. `what` names the table in errors.
pub fn read(t: &Table, what: &str) -> StageResult<Vec<LogRow>> {
    let mut rows = Vec::new();
    for b in &t.batches {
        read_batch(b, what, &mut rows)?;
    }
    Ok(rows)
}

/// Where a column that is not one of the four fixed ones goes in a [`LogRow`].
#[derive(Clone, Copy)]
enum Named {
    Term,
    Val,
    Sel,
    Group,
    Probe,
}

const FIXED: [&str; 4] = ["step", "lr", "grad_norm", "samples_per_s"];

fn named_columns<'a>(
    b: &'a RecordBatch,
    what: &str,
) -> StageResult<Vec<(Named, String, &'a Float64Array)>> {
    let schema = b.schema();
    let mut out = Vec::new();
    for (f, c) in schema.fields().iter().zip(b.columns()) {
        let n = f.name().as_str();
        if FIXED.contains(&n) {
            continue;
        }
        let (to, name) = [
            ("val_", Named::Val),
            ("sel_", Named::Sel),
            ("grad_norm_", Named::Group),
            ("gterm_", Named::Probe),
        ]
        .iter()
        .find_map(|(p, to)| n.strip_prefix(p).map(|rest| (*to, rest)))
        .unwrap_or((Named::Term, n));
        let c = c
            .as_any()
            .downcast_ref::<Float64Array>()
            .ok_or_else(|| StageError::new(format!("{what}: column `{n}` is not Float64")))?;
        out.push((to, name.to_string(), c));
    }
    Ok(out)
}

fn read_batch(b: &RecordBatch, what: &str, rows: &mut Vec<LogRow>) -> StageResult<()> {
    use crate::tables::columns::col;
    let step = col::<UInt64Array>(b, "step", what)?;
    let (lr, grad_norm, samples_per_s) = (
        col::<Float64Array>(b, "lr", what)?,
        col::<Float64Array>(b, "grad_norm", what)?,
        col::<Float64Array>(b, "samples_per_s", what)?,
    );
    let named = named_columns(b, what)?;
    for i in 0..b.num_rows() {
        let mut r = LogRow {
            step: step.value(i),
            lr: lr.value(i),
            grad_norm: grad_norm.value(i),
            samples_per_s: samples_per_s.value(i),
            terms: Vec::new(),
            val: None,
            groups: Vec::new(),
            probe: None,
            sel: None,
        };
        for (to, name, c) in &named {
            if c.is_null(i) {
                continue;
            }
            let v = (name.clone(), c.value(i));
            match to {
                Named::Term => r.terms.push(v),
                Named::Group => r.groups.push(v),
                Named::Val => r.val.get_or_insert_with(Vec::new).push(v),
                Named::Sel => r.sel.get_or_insert_with(Vec::new).push(v),
                Named::Probe => r.probe.get_or_insert_with(Vec::new).push(v),
            }
        }
        rows.push(r);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The columns the log documents as fixed are in every log, with the documented type, and
    /// every other column is one of the kinds [`MORE`] names.
    #[test]
    fn the_log_has_its_documented_columns() {
        let terms = |names: &[&str]| Some(names.iter().map(|n| (n.to_string(), 0.5)).collect());
        let row = LogRow {
            step: 3,
            lr: 1e-4,
            grad_norm: 2.0,
            samples_per_s: 8.0,
            terms: terms(&["total", "camera_loss"]).unwrap(),
            val: terms(&["total", "abs_rel"]),
            groups: ott3r_nn::train::PARAM_GROUPS
                .iter()
                .map(|g| (g.to_string(), 1.0))
                .collect(),
            probe: terms(&["point_encoder"]),
            sel: terms(&["total"]),
        };
        for rows in [vec![], vec![row]] {
            let t = table(&rows).unwrap();
            for f in schema().fields() {
                let got = t.schema.field_with_name(f.name()).unwrap();
                assert_eq!(got, f.as_ref());
            }
            for f in t.schema.fields() {
                let n = f.name();
                let more = ["total", "camera_loss"].contains(&n.as_str())
                    || ["val_", "sel_", "gterm_"].iter().any(|p| n.starts_with(p));
                assert!(
                    schema().field_with_name(n).is_ok() || more,
                    "undocumented log column `{n}`"
                );
            }
        }
    }

    /// What `report` reads back is what `train` wrote: every value in its place, nulls left
    /// out, across batches.
    #[test]
    fn the_reader_gives_back_the_written_rows() {
        let pairs = |v: &[(&str, f64)]| v.iter().map(|(k, x)| (k.to_string(), *x)).collect();
        let groups: Vec<(String, f64)> = ott3r_nn::train::PARAM_GROUPS
            .iter()
            .enumerate()
            .map(|(i, g)| (g.to_string(), i as f64 + 0.25))
            .collect();
        let row = |step: u64, val: bool| LogRow {
            step,
            lr: 1e-4 * step as f64,
            grad_norm: 2.0 + step as f64,
            samples_per_s: 8.5,
            terms: pairs(&[("total", 0.5 / (step + 1) as f64), ("camera_loss", 0.125)]),
            val: val.then(|| pairs(&[("total", 0.75), ("abs_rel", 0.3)])),
            groups: groups.clone(),
            probe: val.then(|| pairs(&[("point_encoder", 0.01)])),
            sel: val.then(|| pairs(&[("abs_rel", 0.4)])),
        };
        let rows = vec![row(0, false), row(1, true), row(2, false), row(3, true)];
        assert_eq!(read(&table(&rows).unwrap(), "log").unwrap(), rows);
        let t = table(&rows).unwrap();
        let split = Table::new(
            t.schema.clone(),
            vec![t.batches[0].slice(0, 1), t.batches[0].slice(1, 3)],
        );
        let back = read(&split, "log").unwrap();
        assert_eq!(back, rows);
        assert_eq!(back[1].val("abs_rel"), Some(0.3));
        assert_eq!(back[1].sel("abs_rel"), Some(0.4));
        assert_eq!(back[2].val("abs_rel"), None);
        assert_eq!(back[3].term("camera_loss"), Some(0.125));
        assert!(read(&table(&[]).unwrap(), "log").unwrap().is_empty());
    }
}
