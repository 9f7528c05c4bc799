//! Which weights `train` outputs. By default those of its last step (the paper's schedule).
//! With `select_split`, the student is also scored on that split's samples at every validation
//! and the stage outputs the weights of the validation that scored best: early stopping by a
//! held-out score, on samples that are neither trained on nor the test set (`sample`'s
//! `holdout_tail` cuts them from the training scenes).
//!
//! The score of a validation is the sum over `select_by` of each metric divided by its value
//! at the first selection validation, so metrics of different units (AbsRel, degrees) weigh
//! the same relative change the same; lower is better. The best weights are kept beside the
//! checkpoints (`best/student.safetensors`, then `best/step` naming their step), so a resumed
//! run keeps them; which validation was best is recomputed from the log.

use std::path::{Path, PathBuf};

use pipeline::stage::{StageError, StageResult};

use crate::tables::train_log::LogRow;

/// Why a selection score or the best weights are not there.
#[derive(Debug, thiserror::Error)]
pub enum SelectError {
    /// A `select_by` metric the validation did not score; `have` lists the ones it did.
    #[error("`select_by`: the validation has no `{metric}` (it has {})", have.join(", "))]
    NoMetric { metric: String, have: Vec<String> },
    /// Writing the best weights or their step file (`what` is `creating` or `writing`).
    #[error("{what} `{}`: {source}", path.display())]
    Write {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the best weights' step file in `{}`: {source}", dir.display())]
    StepFile {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// `best/step` names another step than the log's best selection.
    #[error("`{}` holds the weights of step {kept}, but the log's best selection is step {step}: rerun with --force", dir.display())]
    OtherStep {
        dir: PathBuf,
        kept: String,
        step: usize,
    },
    #[error("reading `{}`: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Held-out scores where higher is better: refused in `select_by` (the score is minimised).
pub const HIGHER_IS_BETTER: &[&str] = &[
    "delta1",
    "rra5",
    "rra15",
    "rta15",
    "auc30",
    "rra5_identity",
    "rra15_identity",
];

/// The selection score of `scores` relative to `first` (the first selection validation's);
/// an error names a metric missing from the validation and the ones it has.
pub fn score(
    scores: &[(String, f64)],
    first: &[(String, f64)],
    by: &[String],
) -> Result<f64, SelectError> {
    let get = |v: &[(String, f64)], n: &str| v.iter().find(|(k, _)| k == n).map(|t| t.1);
    let mut total = 0.0;
    for n in by {
        let (Some(x), Some(x0)) = (get(scores, n), get(first, n)) else {
            return Err(SelectError::NoMetric {
                metric: n.clone(),
                have: scores.iter().map(|(k, _)| k.clone()).collect(),
            });
        };
        // A metric at 0 at the first validation cannot be a unit: count it absolutely.
        total += if x0.abs() > 1e-12 { x / x0 } else { x };
    }
    Ok(total)
}

/// The index of the best (lowest, first on ties) score; non-finite scores never win.
pub fn best_index(scores: &[f64]) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (i, &s) in scores.iter().enumerate() {
        if s.is_finite() && best.is_none_or(|(_, b)| s < b) {
            best = Some((i, s));
        }
    }
    best.map(|(i, _)| i)
}

/// Each selection validation's score in `rows` (a training log, in step order): step and
/// score. The metrics are `select_by`, or `total` when it is empty.
pub(super) fn scores(rows: &[&LogRow], select_by: &[String]) -> StageResult<Vec<(u64, f64)>> {
    let by = if select_by.is_empty() {
        vec!["total".to_string()]
    } else {
        select_by.to_vec()
    };
    let mut sel = rows
        .iter()
        .filter_map(|r| r.sel.as_ref().map(|s| (r.step, s)));
    let Some((_, first)) = sel.clone().next() else {
        return Ok(Vec::new());
    };
    sel.try_fold(Vec::new(), |mut out, (step, s)| {
        out.push((step, score(s, first, &by).map_err(StageError::from_source)?));
        Ok(out)
    })
}

/// Where the best weights live: `<checkpoints>/best/`.
pub fn best_dir(local_root: &Path) -> PathBuf {
    local_root.join("best")
}

/// Records `weights` (a safetensors file, moved) as the best, at `step`: the weights are
/// renamed into place first, then `step` names them, so a kill between leaves a `step` file
/// that disagrees with the log and is refused rather than a wrong pairing.
pub fn keep_best(local_root: &Path, weights: &Path, step: usize) -> Result<(), SelectError> {
    let dir = best_dir(local_root);
    let io = |what: &'static str, p: &Path, source: std::io::Error| SelectError::Write {
        what,
        path: p.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(&dir).map_err(|e| io("creating", &dir, e))?;
    let _ = std::fs::remove_file(dir.join("step"));
    let w = dir.join("student.safetensors");
    std::fs::rename(weights, &w)
        .or_else(|_| std::fs::copy(weights, &w).map(|_| ()))
        .map_err(|e| io("writing", &w, e))?;
    let tmp = dir.join("step.tmp");
    std::fs::write(&tmp, step.to_string())
        .and_then(|_| std::fs::rename(&tmp, dir.join("step")))
        .map_err(|e| io("writing", &tmp, e))
}

/// The best weights' bytes, when `best/step` says `step` (the log's best); an error otherwise.
pub fn best_weights(local_root: &Path, step: usize) -> Result<Vec<u8>, SelectError> {
    let dir = best_dir(local_root);
    let kept = match std::fs::read_to_string(dir.join("step")) {
        Ok(k) => k,
        Err(source) => return Err(SelectError::StepFile { dir, source }),
    };
    if kept.trim() != step.to_string() {
        return Err(SelectError::OtherStep {
            dir,
            kept: kept.trim().to_string(),
            step,
        });
    }
    let w = dir.join("student.safetensors");
    std::fs::read(&w).map_err(|source| SelectError::Read { path: w, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(pairs: &[(&str, f64)]) -> Vec<(String, f64)> {
        pairs.iter().map(|(k, x)| (k.to_string(), *x)).collect()
    }

    #[test]
    fn the_score_weighs_relative_change_and_names_a_missing_metric() {
        let first = v(&[("abs_rel", 0.8), ("rot_err_median", 2.0)]);
        let by = vec!["abs_rel".to_string(), "rot_err_median".to_string()];
        // Depth 4x better, rotation 1.5x worse: 0.25 + 1.5.
        let s = score(
            &v(&[("abs_rel", 0.2), ("rot_err_median", 3.0)]),
            &first,
            &by,
        )
        .unwrap();
        assert!((s - 1.75).abs() < 1e-12, "{s}");
        assert!((score(&first, &first, &by).unwrap() - 2.0).abs() < 1e-12);
        let e = score(&first, &first, &["rra_9".to_string()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("no `rra_9`") && e.contains("abs_rel, rot_err_median"),
            "{e}"
        );
    }

    #[test]
    fn the_best_is_the_lowest_finite_score_first_on_ties() {
        assert_eq!(best_index(&[2.0, 1.0, f64::NAN, 1.0, 3.0]), Some(1));
        assert_eq!(best_index(&[f64::NAN]), None);
        assert_eq!(best_index(&[]), None);
    }

    #[test]
    fn kept_weights_are_returned_only_for_their_own_step() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("w.safetensors");
        std::fs::write(&w, b"weights of step 40").unwrap();
        keep_best(dir.path(), &w, 40).unwrap();
        assert_eq!(best_weights(dir.path(), 40).unwrap(), b"weights of step 40");
        let e = best_weights(dir.path(), 60).unwrap_err().to_string();
        assert!(
            e.contains("weights of step 40") && e.contains("step 60"),
            "{e}"
        );
        std::fs::write(&w, b"weights of step 60").unwrap();
        keep_best(dir.path(), &w, 60).unwrap();
        assert_eq!(best_weights(dir.path(), 60).unwrap(), b"weights of step 60");
    }
}
