//! One teacher view's mask: the confidence threshold and the edge rule applied per pixel, with
//! the counts of what each test dropped.

use super::{Edge, Filter};
use crate::tables::masks::{MaskStats, ViewMask};
use crate::tables::views::{NonFiniteError, TeacherView};
use ott3r_geom::edges::{valid_mask, EdgeRule};

impl Filter {
    fn rule(&self) -> EdgeRule {
        match self.p.edge {
            Edge::Depth => EdgeRule::Depth { rtol: self.p.rtol },
            Edge::DepthNormal => EdgeRule::DepthNormal {
                rtol: self.p.rtol,
                normal_tol_deg: self.p.normal_tol_deg,
            },
            Edge::None => EdgeRule::None,
        }
    }

    /// The mask and statistics of one view.
    pub fn view_mask(&self, v: &TeacherView) -> Result<ViewMask, NonFiniteError> {
        v.check_finite()?;
        let (w, h) = (v.width as usize, v.height as usize);
        let keep = valid_mask(
            &v.local_points,
            &v.conf,
            h,
            w,
            self.p.conf_threshold,
            self.rule(),
            self.p.kernel,
        );
        let mut stats = MaskStats::default();
        let mut mask = keep;
        let mut conf_sum = 0.0f64;
        for i in 0..mask.len() {
            let confident = 1.0 / (1.0 + (-v.conf[i]).exp()) > self.p.conf_threshold;
            if !confident {
                stats.conf_dropped += 1;
            } else if !mask[i] {
                stats.edge_dropped += 1;
            } else if !(v.local_points[i][2] > 0.0) {
                // Behind or at the camera: no depth to learn from.
                mask[i] = false;
                stats.depth_dropped += 1;
            }
            if mask[i] {
                stats.valid += 1;
                conf_sum += 1.0 / (1.0 + (-(v.conf[i] as f64)).exp());
            }
        }
        let n = mask.len().max(1) as f64;
        Ok(ViewMask {
            sample_id: v.sample_id.clone(),
            view: v.view,
            width: v.width,
            height: v.height,
            valid_fraction: stats.valid as f64 / n,
            mean_conf: if stats.valid > 0 {
                conf_sum / stats.valid as f64
            } else {
                0.0
            },
            mask,
            stats,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::FilterParams;
    use super::*;
    use crate::tables::masks::{from_table, to_table};
    use crate::tables::views::test_view;
    use pipeline::stage::TypedStage;

    fn filter(edge: Edge) -> Filter {
        Filter::new(FilterParams {
            conf_threshold: 0.1,
            edge,
            rtol: 0.03,
            normal_tol_deg: 5.0,
            kernel: 3,
        })
        .unwrap()
    }

    #[test]
    fn drops_low_confidence_edges_and_bad_depth_and_round_trips() {
        let (w, h) = (8usize, 6usize);
        let mut v = test_view("d/s/0000", 0, w as u32, h as u32);
        for (i, p) in v.local_points.iter_mut().enumerate() {
            // A depth step between columns 3 and 4.
            let z = if i % w < 4 { 1.0 } else { 2.0 };
            *p = [0.1, 0.1, z];
        }
        v.conf = vec![5.0; w * h];
        v.conf[0] = -5.0; // sigmoid 0.0067 < 0.1
        let m = filter(Edge::Depth).view_mask(&v).unwrap();
        for r in 0..h {
            for c in 0..w {
                let i = r * w + c;
                let edge = c == 3 || c == 4;
                let expect = i != 0 && !edge;
                assert_eq!(m.mask[i], expect, "pixel ({r}, {c})");
            }
        }
        assert_eq!(m.stats.conf_dropped, 1);
        assert_eq!(m.stats.edge_dropped, 2 * h as u64);
        assert_eq!(m.stats.depth_dropped, 0);
        assert_eq!(m.stats.valid, (w * h) as u64 - 1 - 2 * h as u64);
        assert!((m.mean_conf - 1.0 / (1.0 + (-5.0f64).exp())).abs() < 1e-9);
        // A point behind the camera is dropped even without an edge rule.
        v.local_points[w * h - 1] = [0.0, 0.0, -1.0];
        let none = filter(Edge::None).view_mask(&v).unwrap();
        assert_eq!(none.stats.edge_dropped, 0);
        assert_eq!(none.stats.depth_dropped, 1);
        assert!(!none.mask[w * h - 1] && none.mask[w * h - 2]);
        let t = to_table(&[m.clone(), none.clone()]).unwrap();
        assert_eq!(from_table(&t).unwrap(), vec![m, none]);
    }

    #[test]
    fn non_finite_teacher_output_is_rejected_by_name() {
        let mut v = test_view("d/s/0003", 2, 4, 4);
        v.conf[6] = f32::NAN;
        let e = filter(Edge::Depth).view_mask(&v).unwrap_err().to_string();
        assert!(
            e.contains("sample `d/s/0003` view 2: conf[1, 2] is NaN"),
            "{e}"
        );
    }
}
