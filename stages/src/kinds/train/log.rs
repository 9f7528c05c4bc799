//! The training log: one row per optimizer step ([`LogRow`]), the table it becomes and what
//! its columns mean.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use pipeline::dataset::Table;
use pipeline::stage::{Context as _, StageResult, TableDoc};
use serde::{Deserialize, Serialize};

/// One row of the training log. Kept with each checkpoint as JSON with every float as its
/// bit pattern (`f64::to_bits`), so a resumed run's log is bit-identical to an uninterrupted
/// one (decimal JSON floats do not always parse back to the same bits).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct LogRow {
    pub(super) step: u64,
    #[serde(with = "f64_bits")]
    pub(super) lr: f64,
    #[serde(with = "f64_bits")]
    pub(super) grad_norm: f64,
    #[serde(with = "f64_bits")]
    pub(super) samples_per_s: f64,
    #[serde(with = "terms_bits")]
    pub(super) terms: Vec<(String, f64)>,
    #[serde(with = "opt_terms_bits")]
    pub(super) val: Option<Vec<(String, f64)>>,
    /// Gradient norm per parameter group (`grad_norm_<group>` columns).
    #[serde(default, with = "terms_bits")]
    pub(super) groups: Vec<(String, f64)>,
    /// At validation steps: each loss term's own gradient norm per group, on this step's
    /// first micro-batch (`gterm_<term>_<group>` columns).
    #[serde(default, with = "opt_terms_bits")]
    pub(super) probe: Option<Vec<(String, f64)>>,
    /// At validation steps with `select_split`: the selection samples' terms and scores
    /// (`sel_<name>` columns).
    #[serde(default, with = "opt_terms_bits")]
    pub(super) sel: Option<Vec<(String, f64)>>,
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

impl LogRow {
    pub(super) fn total(&self) -> Option<f64> {
        self.terms.iter().find(|(k, _)| k == "total").map(|t| t.1)
    }
}

/// The columns every training log has, in their order in it: the step's own four, then (after
/// the columns [`LOG_MORE`] describes) one gradient norm per parameter group.
pub(super) fn log_schema() -> SchemaRef {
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

pub(super) const LOG_TABLE: TableDoc = TableDoc {
    schema: log_schema,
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
pub(super) const LOG_MORE: &str = "all Float64 and nullable; after `samples_per_s`, one column per loss term of the step (`total`, `local_pts_loss`, `normal_loss`, `camera_loss`, `conf_loss`, ...), then at validation steps (every `val_every`) `val_<name>` for each loss term and held-out score on `val_split` (`val_abs_rel`, `val_delta1`, `val_rra5`, `val_rra15`, `val_rta15`, `val_auc30`, `val_rot_err_median`, `val_trans_err_median` and the one-pose baseline's `val_rra5_identity`, `val_rra15_identity`, `val_rot_err_median_identity`), and with `select_split` `sel_<name>` for the same on that split; after the `grad_norm_<group>` columns, at validation steps, `gterm_<term>_<group>`: each weighted loss term's own gradient norm per group; null where a row has no value";

pub(super) fn log_table(rows: &[LogRow]) -> StageResult<Table> {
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The columns the log documents as fixed are in every log, with the documented type, and
    /// every other column is one of the kinds [`LOG_MORE`] names.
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
            let t = log_table(&rows).unwrap();
            for f in log_schema().fields() {
                let got = t.schema.field_with_name(f.name()).unwrap();
                assert_eq!(got, f.as_ref());
            }
            for f in t.schema.fields() {
                let n = f.name();
                let more = ["total", "camera_loss"].contains(&n.as_str())
                    || ["val_", "sel_", "gterm_"].iter().any(|p| n.starts_with(p));
                assert!(
                    log_schema().field_with_name(n).is_ok() || more,
                    "undocumented log column `{n}`"
                );
            }
        }
    }
}
