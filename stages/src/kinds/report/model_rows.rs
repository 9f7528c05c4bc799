//! One model's per-sample metrics as the `report` stage reads them from an `eval` stage, and
//! the metric list it shows: the data both `report`'s tables and `plot`'s figures take (its own
//! module so that `plot` does not import `report`, which calls it).

/// The metrics the report shows, as `eval.samples` names them, with a heading.
pub const METRICS: &[(&str, &str)] = &[
    ("abs_rel_median", "AbsRel (median)"),
    ("delta1_median", "δ<1.25 (median)"),
    ("abs_rel_irls", "AbsRel (IRLS)"),
    ("delta1_irls", "δ<1.25 (IRLS)"),
    ("rra5", "RRA@5"),
    ("rra15", "RRA@15"),
    ("rra30", "RRA@30"),
    ("rta5", "RTA@5"),
    ("rta15", "RTA@15"),
    ("rta30", "RTA@30"),
    ("auc30", "AUC@30"),
    ("rot_err_median_deg", "rot. err. (°)"),
    ("trans_err_median_deg", "transl. err. (°)"),
    ("acc", "Acc"),
    ("comp", "Comp"),
    ("nc", "NC"),
];

/// One model's per-sample rows.
pub struct ModelRows {
    pub label: String,
    pub stage: String,
    pub scenes: Vec<String>,
    /// metric name -> values, one per sample, in `METRICS` order.
    pub values: Vec<Vec<f64>>,
}

impl ModelRows {
    pub fn metric(&self, name: &str) -> &[f64] {
        let i = METRICS
            .iter()
            .position(|(m, _)| *m == name)
            .expect("a known metric");
        &self.values[i]
    }
    pub(crate) fn mean(&self, i: usize, rows: &[usize]) -> f64 {
        let v: Vec<f64> = rows
            .iter()
            .map(|&r| self.values[i][r])
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    }
}
