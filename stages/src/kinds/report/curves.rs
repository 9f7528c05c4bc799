//! A training log as the report draws it: the panels of its learning-curve figure (training
//! terms, held-out depth and pose scores against the updates done) and the paragraph that
//! says what they show.

use super::plot;
use crate::tables::train_log::LogRow;

/// One value of each training-log row that has it, as `(updates done, value)` points.
fn series(log: &[LogRow], value: impl Fn(&LogRow) -> Option<f64>) -> Vec<(f64, f64)> {
    log.iter()
        .filter_map(|r| value(r).map(|v| (r.step as f64 + 1.0, v)))
        .collect()
}

/// Mean over consecutive windows of `k` points (training terms are noisy step to step).
fn windowed(v: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    v.chunks(k.max(1))
        .map(|c| {
            (
                c[c.len() - 1].0,
                c.iter().map(|p| p.1).sum::<f64>() / c.len() as f64,
            )
        })
        .collect()
}

/// The panels of a training log's learning-curve figure and a paragraph naming what they show:
/// training point / camera terms (windowed means), held-out depth AbsRel, held-out RRA@15 and
/// median rotation error beside the trivial baseline (every view at one pose). Steps count
/// updates done (the validation after update k is drawn at k).
pub(super) fn learning_panels(log: &[LogRow]) -> (Vec<plot::CurvePanel>, String) {
    let rows = log.len();
    let k = (rows / 60).max(1);
    let train = |c: &str| windowed(&series(log, |r| r.term(c)), k);
    let mut panels = vec![plot::CurvePanel {
        title: format!("Training terms (means of {k} steps)"),
        y_desc: "loss".into(),
        lines: vec![
            ("point".into(), train("local_pts_loss")),
            ("camera".into(), train("camera_loss")),
            ("rotation (rad)".into(), train("rot_loss")),
        ],
    }];
    let val = |c: &str| series(log, |r| r.val(c));
    let mut text = format!("{rows} optimizer steps. Left: the training loss terms");
    if !val("abs_rel").is_empty() {
        // With `select_split`, the selection samples' curves beside the validation ones (the
        // series are empty, and not drawn, without it).
        let sel = |c: &str| series(log, |r| r.sel(c));
        let mut depth = vec![("student".into(), val("abs_rel"))];
        let mut rotation = vec![
            ("student".into(), val("rot_err_median")),
            ("one pose (baseline)".into(), val("rot_err_median_identity")),
        ];
        let selecting = !sel("abs_rel").is_empty();
        if selecting {
            depth.push(("student, selection split".into(), sel("abs_rel")));
            rotation.push(("student, selection split".into(), sel("rot_err_median")));
            rotation.push((
                "one pose, selection split (baseline)".into(),
                sel("rot_err_median_identity"),
            ));
        }
        panels.push(plot::CurvePanel {
            title: "Held-out depth AbsRel".into(),
            y_desc: "AbsRel".into(),
            lines: depth,
        });
        panels.push(plot::CurvePanel {
            title: "Held-out median rotation error".into(),
            y_desc: "degrees".into(),
            lines: rotation,
        });
        panels.push(plot::CurvePanel {
            title: "Held-out pose accuracy".into(),
            y_desc: "% of view pairs".into(),
            lines: vec![
                ("RRA@5".into(), val("rra5")),
                ("RRA@15".into(), val("rra15")),
                ("RTA@15".into(), val("rta15")),
                ("RRA@5, one pose (baseline)".into(), val("rra5_identity")),
            ],
        });
        text += "; then the validation samples (`val_split`) scored every `val_every` steps: depth AbsRel after per-view median scaling, the median relative-rotation error, and RRA@5 / RRA@15 / RTA@15 over all view pairs, beside the trivial baseline that puts every view at one pose (thin lines)";
        if selecting {
            text += "; with `select_split`, the same depth and rotation scores on the selection samples (`sel_*` columns), whose best validation gave the output weights (`selected_step` in the train stage's summary)";
        }
    }
    text += ".";
    (panels, text)
}
