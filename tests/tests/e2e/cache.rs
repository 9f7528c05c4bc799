//! The teacher -> filter -> quantize chain on the demo's synthetic scenes: the cache decodes
//! within its error bounds, poses are exact, SQL works on its metadata, subsets are selected
//! without rewriting it, and a threshold change reruns only filter and cache.

use crate::common;

use std::collections::HashMap;

use common::*;
use ott3r_stages::tables::cache::CacheReader;
use ott3r_stages::tables::{masks, views};
use pipeline::dataset::{read_commit, Dataset};
use pipeline::store::Store;

fn small(work: &std::path::Path) -> Vec<String> {
    [
        "synthetic.frames=16",
        "synthetic.width=70",
        "synthetic.height=42",
        "sample.views=4",
        "train.steps=2",
        "train.warmup_steps=1",
        "train.views=3",
        "student.resolution=70x42",
        "untrained.resolution=70x42",
        "export_student.resolution=70x42",
        "bench.resolution=70x42",
        "bench.views=[2, 4]",
        "bench.repeats=1",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([format!("workdir={}", work.display())])
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

fn dataset(store: &Store, stage: &str, output: &str) -> Dataset {
    let c = read_commit(store, stage).unwrap().expect("committed");
    Dataset::new(store, stage, output, c.outputs[output].clone())
}

#[test]
fn cache_round_trips_the_teacher_within_bounds_and_is_queryable() {
    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let demo = repo_root().join("recipes/demo.yaml");
    let demo = demo.to_str().unwrap();
    let set = small(&work);
    let args = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        a.extend(set.iter().cloned());
        a
    };
    let run = |extra: &[&str]| {
        let a = args(extra);
        ok(ott3r(
            d.path(),
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
        ))
    };
    run(&["run", demo, "--json"]);

    let store = Store::open(work.to_str().unwrap()).unwrap();
    let cache = CacheReader::open(&store, "cache").unwrap();
    let teacher = dataset(&store, "teacher", "views").read_all().unwrap();
    let teacher = views::from_table(&teacher).unwrap();
    let masks = masks::from_table(&dataset(&store, "filter", "masks").read_all().unwrap()).unwrap();
    let mut by_key: HashMap<(String, u32), usize> = HashMap::new();
    for (i, v) in teacher.iter().enumerate() {
        by_key.insert((v.sample_id.clone(), v.view), i);
    }
    // 4 scenes x 16 frames (distill keeps all), 4 views: min(4, 16/4) = 4 samples per scene.
    assert_eq!(cache.len(), 16);
    let mut checked = 0usize;
    let mut worst = 0f64;
    for id in cache.sample_ids().map(str::to_string).collect::<Vec<_>>() {
        let s = cache.read_sample(&id).unwrap();
        assert_eq!(s.views.len(), 4);
        for v in &s.views {
            let i = by_key[&(id.clone(), v.meta.view)];
            let (t, m) = (&teacher[i], &masks[i]);
            assert_eq!((m.sample_id.as_str(), m.view), (id.as_str(), v.meta.view));
            assert_eq!(v.maps.mask, m.mask, "mask of {id} view {}", v.meta.view);
            assert_eq!(v.meta.pose, t.pose, "poses are stored exactly");
            assert_eq!(v.meta.image, t.image);
            for (k, &keep) in m.mask.iter().enumerate() {
                if keep {
                    let (a, b) = (t.local_points[k], v.maps.local_points[k]);
                    for c in 0..3 {
                        let e = (a[c] as f64 - b[c] as f64).abs() / a[2] as f64;
                        worst = worst.max(e);
                    }
                    let c_t = 1.0 / (1.0 + (-(t.conf[k] as f64)).exp());
                    assert!((c_t - v.maps.conf[k] as f64).abs() <= 1.0 / 512.0);
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 10_000, "{checked} valid pixels checked");
    assert!(
        worst <= 5e-4 && worst > 0.0,
        "worst point error {worst} x depth"
    );
    assert!(cache
        .read_sample("no/such/0000")
        .unwrap_err()
        .to_string()
        .contains("has no sample `no/such/0000`"));

    // SQL over the cache's metadata columns.
    let q = run(&["query", demo, "SELECT split, count(*) AS views, count(DISTINCT sample_id) AS samples, min(valid_fraction) > 0 AS some_valid FROM cache GROUP BY split ORDER BY split", "--format", "csv"]);
    assert_eq!(
        q,
        "split,views,samples,some_valid\ntest,16,4,true\ntrain,48,12,true\n"
    );
    // A subset by SQL, without rewriting the cache.
    let test = cache.select("split = 'test'").unwrap();
    assert_eq!(test.len(), 4);
    assert!(
        test.iter().all(|s| s.starts_with("synthetic/object003/")),
        "{test:?}"
    );
    assert!(cache
        .select("nosuch > 1")
        .unwrap_err()
        .to_string()
        .contains("nosuch"));

    // `cache export`: NumPy and PLY views of one sample.
    let id = cache.sample_ids().next().unwrap().to_string();
    let sample = cache.read_sample(&id).unwrap();
    let valid: usize = sample
        .views
        .iter()
        .map(|v| v.maps.mask.iter().filter(|&&m| m).count())
        .sum();
    let npz = d.path().join("s.npz");
    run(&["cache", "export", demo, &id, "--out", npz.to_str().unwrap()]);
    let arrays = ott3r_stages::io::npz::read_npz(&std::fs::read(&npz).unwrap()).unwrap();
    let names: Vec<&str> = arrays.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(
        names,
        ["local_points", "conf", "mask", "camera_poses", "intrinsics"]
    );
    assert_eq!(arrays[0].shape, vec![4, 42, 70, 3]);
    assert_eq!(arrays[2].data.iter().filter(|&&b| b == 1).count(), valid);
    let pose0: Vec<f64> = arrays[3]
        .data
        .chunks_exact(8)
        .take(12)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(pose0, sample.views[0].meta.pose.to_row().to_vec());
    let ply = d.path().join("s.ply");
    run(&["cache", "export", demo, &id, "--out", ply.to_str().unwrap()]);
    let (header, n, _) =
        ott3r_stages::io::ply::read_ply_header(&std::fs::read(&ply).unwrap()).unwrap();
    assert_eq!(n, valid, "one vertex per valid pixel");
    assert!(
        header.iter().any(|l| l == "property uchar red"),
        "colours from the synthetic PNGs: {header:?}"
    );
    let a = args(&["cache", "export", demo, "no/such/0000", "--out", "x.npz"]);
    let o = ott3r(d.path(), &a.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("has no sample `no/such/0000`"),
        "{}",
        stderr(&o)
    );

    // `eval` of the ground-truth cache against the ground truth: the upper bound, off only by
    // the cache's quantization (< 5e-4 relative). Normal consistency is the loosest: at 70x42
    // a sample has ~540 points, and 30-NN PCA normals of neighbourhoods that straddle two
    // surfaces flip under tiny perturbations (0.95-0.99997 seen here).
    let q = run(&["query", demo, "SELECT count(*) AS n, max(abs_rel_median) < 0.001 AS depth_ok, min(delta1_median) AS d1, min(rra5) AS rra5, min(rta5) AS rta5, max(acc) < 0.01 AS acc_ok, max(comp) < 0.01 AS comp_ok, min(nc) > 0.9 AS nc_ok FROM eval", "--format", "csv"]);
    assert_eq!(
        q, "n,depth_ok,d1,rra5,rta5,acc_ok,comp_ok,nc_ok\n4,true,1.0,100.0,100.0,true,true,true\n",
        "{q}"
    );

    // The demo ends with the export of the trained student's test scene and the report.
    let report = std::fs::read_to_string(work.join("report/report.md")).unwrap();
    for want in [
        "| ground_truth | 4 |",
        "| trained | 4 |",
        "| untrained | 4 |",
        "figures/metrics.png",
        "figures/abs_rel.png",
        "../export/synthetic/object003/preview.png",
        "figures/reconstruction_views.png",
        "| export | scene | frames | points | chained chunks | worst link residual |",
        "| reconstruction | synthetic/object003 | 16 |",
    ] {
        assert!(report.contains(want), "report.md lacks `{want}`:\n{report}");
    }
    let grid = ott3r_stages::io::image::decode_rgb(
        work.join("report/figures/reconstruction_views.png")
            .to_str()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(
        (grid.width, grid.height),
        (4 * 70 + 12, 4 * 42 + 12),
        "4 frames x [image | depth | confidence | error]"
    );
    for f in [
        "metrics.png",
        "abs_rel.png",
        "rotation_error.png",
        "acc_comp.png",
    ] {
        let png = ott3r_stages::io::image::decode_rgb(
            work.join("report/figures").join(f).to_str().unwrap(),
        )
        .unwrap();
        assert_eq!((png.width, png.height), (900, 480), "{f}");
        // Drawn on: not a blank canvas.
        assert!(
            png.data.iter().filter(|&&b| b < 200).count() > 5_000,
            "{f} looks empty"
        );
    }
    // (COLMAP's row exists only where it is installed: left out here.)
    let q = run(&[
        "query",
        demo,
        "SELECT model, samples, delta1_median FROM report WHERE model <> 'colmap' ORDER BY model",
        "--format",
        "csv",
    ]);
    assert!(
        q.starts_with("model,samples,delta1_median\nground_truth,4,1.0\ntrained,4,"),
        "{q}"
    );
    let exported = run(&["query", demo, "SELECT count(*) AS frames, count(DISTINCT frame) AS distinct_frames, min(chain_scale) > 0 AS scaled FROM export", "--format", "csv"]);
    assert_eq!(
        exported, "frames,distinct_frames,scaled\n16,16,true\n",
        "every test frame once"
    );
    assert!(work.join("export/synthetic/object003/points.ply").exists());

    // A stricter filter reruns filter and cache, not the teacher.
    let rep = run(&[
        "run",
        demo,
        "--json",
        "--set",
        "filter.conf_threshold=0.5",
        "--set",
        "filter.edge=depth_normal",
    ]);
    // ... and the student trained on the cache, with its evaluation, its export and the report
    // (the untrained baseline does not read the cache).
    assert_eq!(
        ran(&rep),
        vec![
            "filter",
            "cache",
            "eval",
            "train",
            "student",
            "student_filter",
            "student_cache",
            "student_eval",
            "export_student",
            "export_filter",
            "export",
            "bench",
            "report"
        ]
    );
}
