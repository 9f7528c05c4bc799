//! `ott3r infer` on a folder of images and the `export` stage on ground truth: the PLY parses,
//! the COLMAP text model parses and its quaternions give back the poses, depth PNGs match the
//! prediction within 1 mm, and chained chunks of ground truth land back on the true poses.

use std::collections::HashMap;
use std::path::Path;

use crate::common;
use common::*;
use ott3r_stages::io::depth::read_depth;
use ott3r_stages::io::image::{encode_png, PngPixels};
use ott3r_stages::tables::views;
use pipeline::dataset::{read_commit, Dataset};
use pipeline::store::Store;

/// `n` 70x42 RGB frames named f1.png .. f{n}.png (natural order differs from byte order).
fn frames(dir: &Path, n: usize) {
    std::fs::create_dir_all(dir).unwrap();
    for k in 1..=n {
        let (w, h) = (70u32, 42u32);
        let px: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (u, v) = (i % w, i / w);
                [
                    (u * 3 + k as u32 * 9) as u8,
                    (v * 5) as u8,
                    ((u ^ v) * 2) as u8,
                ]
            })
            .collect();
        std::fs::write(
            dir.join(format!("f{k}.png")),
            encode_png(w, h, PngPixels::Rgb8(&px)).unwrap(),
        )
        .unwrap();
    }
}

fn quat_to_rot(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Data lines of a COLMAP text file (comments dropped; images.txt keeps its empty lines).
fn data_lines(p: &Path) -> Vec<String> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(str::to_string)
        .collect()
}

fn dataset(store: &Store, stage: &str, output: &str) -> Dataset {
    let c = read_commit(store, stage).unwrap().expect("committed");
    Dataset::new(store, stage, output, c.outputs[output].clone())
}

/// Chunks of 4 frames overlapping by 2, every pixel kept (the raw predictions).
const RAW_CHUNKS: [&str; 8] = [
    "--chunk",
    "4",
    "--overlap",
    "2",
    "--conf",
    "0",
    "--edge",
    "none",
];

/// `infer IMGS -o OUT` with the untrained tiny student at 70x42, then `extra`.
fn tiny_infer<'a>(imgs: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec![
        "infer",
        imgs.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--model",
        "student",
        "--preset",
        "tiny",
        "--resolution",
        "70x42",
    ];
    a.extend_from_slice(extra);
    a
}

#[test]
fn infer_writes_ply_colmap_depth_and_poses_that_agree() {
    let d = tempfile::tempdir().unwrap();
    let imgs = d.path().join("frames");
    frames(&imgs, 10);
    let out = d.path().join("out");
    let args = tiny_infer(
        &imgs,
        &out,
        &[&RAW_CHUNKS[..], &["--fuse-voxel", "0.01"]].concat(),
    );
    let printed = ok(ott3r(d.path(), &args));
    assert!(
        printed.contains("points.ply") && printed.contains("sparse/0"),
        "{printed}"
    );
    assert!(out.join("fused.ply").exists() && out.join("transforms.json").exists());

    // cameras.json: 10 frames in natural order, the first camera at the origin.
    let cams: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    let cams = cams["frames"].as_array().unwrap().clone();
    let names: Vec<&str> = cams.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert_eq!(names, (1..=10).map(|k| format!("f{k}")).collect::<Vec<_>>());
    let c2w = |c: &serde_json::Value| -> [[f64; 4]; 4] {
        serde_json::from_value(c["camera_to_world"].clone()).unwrap()
    };
    let first = c2w(&cams[0]);
    for i in 0..4 {
        for j in 0..4 {
            assert!(
                (first[i][j] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9,
                "gauge: first camera is the identity"
            );
        }
    }
    // 10 frames in chunks of 4 sharing 2: windows 0-3, 2-5, 4-7, 6-9, chained by Sim3.
    let scales: Vec<f64> = cams
        .iter()
        .map(|c| c["chain_scale"].as_f64().unwrap())
        .collect();
    assert!(
        scales.iter().all(|s| s.is_finite() && *s > 0.0),
        "{scales:?}"
    );

    // PLY: header, vertex count = kept pixels (all pixels with --conf 0 --edge none).
    let ply = std::fs::read(out.join("points.ply")).unwrap();
    let (header, n, body) = ott3r_stages::io::ply::read_ply_header(&ply).unwrap();
    assert!(
        header.iter().any(|l| l == "property float confidence")
            && header.iter().any(|l| l == "property uchar red"),
        "{header:?}"
    );
    assert_eq!(ply.len() - body, n * (12 + 3 + 4));
    assert_eq!(n, 10 * 70 * 42);

    // COLMAP: one PINHOLE camera per image at the image resolution; quaternions give back the
    // world-to-camera rotation of cameras.json's camera-to-world pose within 1e-9.
    let cameras = data_lines(&out.join("sparse/0/cameras.txt"));
    assert_eq!(cameras.len(), 10);
    for (i, l) in cameras.iter().enumerate() {
        let f: Vec<&str> = l.split_whitespace().collect();
        assert_eq!(
            (f[0], f[1], f[2], f[3]),
            ((i + 1).to_string().as_str(), "PINHOLE", "70", "42"),
            "{l}"
        );
        let k = &cams[i]["intrinsics"];
        // (serde_json's default float parser may be off by an ulp: compare to 1e-12.)
        let fx = k["fx"].as_f64().unwrap();
        assert!(
            (f[4].parse::<f64>().unwrap() - fx).abs() <= 1e-12 * fx.abs().max(1.0),
            "{l}"
        );
        assert!(
            (f[6].parse::<f64>().unwrap() - (k["cx"].as_f64().unwrap() + 0.5)).abs() < 1e-12,
            "COLMAP's pixel centres are at +0.5"
        );
    }
    let images = data_lines(&out.join("sparse/0/images.txt"));
    assert_eq!(images.len(), 20, "two lines per image");
    let mut points2d: Vec<Vec<(f64, f64, u64)>> = Vec::new();
    for (i, pair) in images.chunks(2).enumerate() {
        let f: Vec<&str> = pair[0].split_whitespace().collect();
        assert_eq!(f.len(), 10, "{}", pair[0]);
        assert_eq!(f[9], format!("f{}.png", i + 1));
        let q: [f64; 4] = std::array::from_fn(|k| f[1 + k].parse().unwrap());
        let t: [f64; 3] = std::array::from_fn(|k| f[5 + k].parse().unwrap());
        let r = quat_to_rot(q);
        let p = c2w(&cams[i]);
        for a in 0..3 {
            for b in 0..3 {
                assert!(
                    (r[a][b] - p[b][a]).abs() < 1e-9,
                    "image {i}: R_w2c = R_c2w^T"
                );
            }
            // t_w2c = -R_c2w^T t_c2w
            let tw = -(0..3).map(|b| p[b][a] * p[b][3]).sum::<f64>();
            assert!((t[a] - tw).abs() < 1e-9, "image {i}: translation");
        }
        let v: Vec<&str> = pair[1].split_whitespace().collect();
        assert_eq!(v.len() % 3, 0);
        points2d.push(
            v.chunks(3)
                .map(|c| {
                    (
                        c[0].parse().unwrap(),
                        c[1].parse().unwrap(),
                        c[2].parse().unwrap(),
                    )
                })
                .collect(),
        );
    }
    let pts3d = data_lines(&out.join("sparse/0/points3D.txt"));
    assert!(!pts3d.is_empty() && pts3d.len() <= 100_000);
    for l in &pts3d {
        let f: Vec<&str> = l.split_whitespace().collect();
        let id: u64 = f[0].parse().unwrap();
        let (im, k): (usize, usize) = (f[8].parse().unwrap(), f[9].parse().unwrap());
        assert_eq!(
            points2d[im - 1][k].2,
            id,
            "track and observation agree: {l}"
        );
    }

    // Where COLMAP is installed (CI installs it), COLMAP itself must load the model.
    if std::process::Command::new("colmap")
        .arg("help")
        .output()
        .is_ok_and(|o| o.status.success())
    {
        let o = std::process::Command::new("colmap")
            .args(["model_analyzer", "--path"])
            .arg(out.join("sparse/0"))
            .output()
            .unwrap();
        let text =
            String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.success()
                && text.contains("Registered images: 10")
                && text.contains(&format!("Points: {}", pts3d.len())),
            "colmap model_analyzer:\n{text}"
        );
    } else {
        eprintln!("colmap is not installed: COLMAP's own reading of the model is not checked here");
    }

    // Depth: the PNG (mm) within 1 mm of the .npy, and the .npy = the prediction x chain scale.
    let work = out.join(".ott3r/work");
    let store = Store::open(work.to_str().unwrap()).unwrap();
    let teacher =
        views::from_table(&dataset(&store, "teacher", "views").read_all().unwrap()).unwrap();
    let by_key: HashMap<(String, u32), &views::TeacherView> = teacher
        .iter()
        .map(|v| ((v.sample_id.clone(), v.view), v))
        .collect();
    let mut compared = 0usize;
    for c in &cams {
        let name = c["name"].as_str().unwrap();
        let png = read_depth(out.join(format!("depth/{name}.png")).to_str().unwrap()).unwrap();
        let npy = read_depth(out.join(format!("depth/{name}.npy")).to_str().unwrap()).unwrap();
        assert_eq!((png.width, png.height), (70, 42));
        let v = by_key[&(
            c["sample_id"].as_str().unwrap().to_string(),
            c["view"].as_u64().unwrap() as u32,
        )];
        let s = c["chain_scale"].as_f64().unwrap();
        for (i, (&a, &b)) in png.metres.iter().zip(&npy.metres).enumerate() {
            let z = v.local_points[i][2] as f64 * s;
            assert!(
                (b as f64 - z).abs() <= 1e-6 * z.abs().max(1.0),
                "{name}[{i}]: npy {b} vs prediction {z}"
            );
            if b > 0.001 && b < 65.0 {
                assert!(
                    (a - b).abs() <= 0.0005 + 1e-6,
                    "{name}[{i}]: png {a} vs npy {b}"
                );
                compared += 1;
            }
        }
        assert!(out.join(format!("confidence/{name}.png")).exists());
    }
    assert!(compared > 0);
    let preview = std::fs::read(out.join("preview.png")).unwrap();
    assert!(preview.starts_with(b"\x89PNG"));

    // A second infer with the same images and settings computes nothing.
    let again = ott3r(d.path(), &args);
    assert!(again.status.success());
    assert!(
        stderr(&again).contains("nothing to do"),
        "{}",
        stderr(&again)
    );

    // The same student in bf16 (weights and activations; f32 outputs): the teacher reruns and
    // its depths follow the f32 run's closely without being the same numbers.
    let bf16: Vec<&str> = args
        .iter()
        .copied()
        .chain(["--precision", "bf16"])
        .collect();
    ok(ott3r(d.path(), &bf16));
    let store = Store::open(work.to_str().unwrap()).unwrap();
    let low = views::from_table(&dataset(&store, "teacher", "views").read_all().unwrap()).unwrap();
    assert_eq!(low.len(), teacher.len());
    let mut rel: Vec<f64> = Vec::new();
    for (a, b) in teacher.iter().zip(&low) {
        assert_eq!(
            (a.sample_id.as_str(), a.view),
            (b.sample_id.as_str(), b.view)
        );
        rel.extend(
            a.local_points
                .iter()
                .zip(&b.local_points)
                .map(|(p, q)| ((p[2] - q[2]) / p[2]).abs() as f64),
        );
    }
    rel.sort_by(f64::total_cmp);
    let median = rel[rel.len() / 2];
    assert!(
        median > 0.0 && median < 0.02,
        "bf16 vs f32 depth, median relative difference {median}"
    );
}

#[test]
fn infer_rejects_bad_arguments_by_name() {
    let d = tempfile::tempdir().unwrap();
    let imgs = d.path().join("frames");
    frames(&imgs, 2);
    let o = ott3r(
        d.path(),
        &[
            "infer",
            imgs.to_str().unwrap(),
            "-o",
            "out",
            "--model",
            "pi3",
        ],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("--weights"),
        "{}",
        stderr(&o)
    );
    let o = ott3r(
        d.path(),
        &[
            "infer",
            "missing-dir",
            "-o",
            "out",
            "--model",
            "student",
            "--preset",
            "tiny",
        ],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("missing-dir"),
        "{}",
        stderr(&o)
    );
    let o = ott3r(
        d.path(),
        &[
            "infer",
            imgs.to_str().unwrap(),
            "-o",
            "out",
            "--model",
            "student",
            "--preset",
            "tiny",
            "--chunk",
            "4",
            "--overlap",
            "4",
        ],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("--overlap"),
        "{}",
        stderr(&o)
    );
    let o = ott3r(
        d.path(),
        &[
            "infer",
            imgs.to_str().unwrap(),
            "-o",
            "out",
            "--model",
            "student",
            "--preset",
            "tiny",
            "--fuse-voxel",
            "2",
        ],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("--fuse-voxel"),
        "{}",
        stderr(&o)
    );
    let o = ott3r(
        d.path(),
        &[
            "infer",
            imgs.to_str().unwrap(),
            "-o",
            "out",
            "--model",
            "student",
            "--preset",
            "tiny",
            "--device",
            "tpu",
        ],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("--device") && stderr(&o).contains("`tpu`"),
        "{}",
        stderr(&o)
    );
}

/// Ground truth in chunks, chained by Sim3: the chain must find the identity, so every
/// exported pose is the manifest's and every fitted camera the manifest's intrinsics.
#[test]
fn export_of_chained_ground_truth_chunks_gives_back_the_true_cameras() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(
        d.path().join("r.yaml"),
        r#"name: gt-export
workdir: work
seed: 5
stages:
  synthetic:
    kind: synthetic
    with: {scenes: 1, frames: 14, width: 70, height: 42, kinds: [room], test_scenes: 0}
  ingest:
    kind: ingest
    inputs: {manifest: synthetic.frames}
  sample:
    kind: sample
    inputs: {manifest: ingest}
    with: {strategy: chunks, views: 6, overlap: 2}
  teacher:
    kind: teacher
    inputs: {samples: sample, manifest: ingest}
  export:
    kind: export
    inputs: {teacher: teacher}
    with: {align: chunks, gauge: none, preview_tiles: 2, fuse_voxel: 0.02}
"#,
    )
    .unwrap();
    let printed = ok(ott3r(d.path(), &["run", "r.yaml"]));
    assert!(
        printed.contains("export: ") && printed.contains("points.ply"),
        "the run ends with where the files are: {printed}"
    );
    let store = Store::open(d.path().join("work").to_str().unwrap()).unwrap();
    let manifest = ott3r_stages::tables::manifest::from_table(
        &dataset(&store, "ingest", "manifest").read_all().unwrap(),
    )
    .unwrap();
    let truth: HashMap<&str, _> = manifest.iter().map(|r| (r.image.as_str(), r)).collect();
    let folder = d.path().join("work/export/synthetic/room000");
    let cams: serde_json::Value =
        serde_json::from_slice(&std::fs::read(folder.join("cameras.json")).unwrap()).unwrap();
    let cams = cams["frames"].as_array().unwrap();
    assert_eq!(cams.len(), 14);
    for c in cams {
        let row = truth[c["image"].as_str().unwrap()];
        let p: [[f64; 4]; 4] = serde_json::from_value(c["camera_to_world"].clone()).unwrap();
        let t = row.pose.unwrap().to_row();
        for i in 0..3 {
            for j in 0..4 {
                assert!(
                    (p[i][j] - t[4 * i + j]).abs() < 1e-4,
                    "{}: pose[{i}][{j}] {} vs {}",
                    row.image,
                    p[i][j],
                    t[4 * i + j]
                );
            }
        }
        assert!((c["chain_scale"].as_f64().unwrap() - 1.0).abs() < 1e-5);
        let k = row.intrinsics.unwrap();
        let f = &c["intrinsics"];
        for (a, b) in [
            (f["fx"].as_f64().unwrap(), k.fx),
            (f["fy"].as_f64().unwrap(), k.fy),
            (f["cx"].as_f64().unwrap(), k.cx),
            (f["cy"].as_f64().unwrap(), k.cy),
        ] {
            assert!(
                (a - b).abs() < 1e-2,
                "{}: fitted {a} vs true {b}",
                row.image
            );
        }
    }
    for f in [
        "points.ply",
        "sparse/0/cameras.txt",
        "sparse/0/images.txt",
        "sparse/0/points3D.txt",
        "preview.png",
    ] {
        assert!(folder.join(f).exists(), "{f}");
    }
    // nerfstudio's transforms.json: the same cameras in OpenGL axes at the images' resolution.
    let ns: serde_json::Value =
        serde_json::from_slice(&std::fs::read(folder.join("transforms.json")).unwrap()).unwrap();
    let nf = ns["frames"].as_array().unwrap();
    assert_eq!(nf.len(), 14);
    assert_eq!(ns["ply_file_path"], "points.ply");
    for (n, c) in nf.iter().zip(cams) {
        assert_eq!(n["file_path"], c["image"]);
        let row = truth[c["image"].as_str().unwrap()];
        let (gl, cv): ([[f64; 4]; 4], [[f64; 4]; 4]) = (
            serde_json::from_value(n["transform_matrix"].clone()).unwrap(),
            serde_json::from_value(c["camera_to_world"].clone()).unwrap(),
        );
        for i in 0..3 {
            assert_eq!(
                [gl[i][0], -gl[i][1], -gl[i][2], gl[i][3]],
                cv[i],
                "{}: row {i}",
                row.image
            );
        }
        let k = row.intrinsics.unwrap();
        // At the images' resolution (here the maps'), pixel centres at +0.5.
        assert_eq!((n["w"].as_u64(), n["h"].as_u64()), (Some(70), Some(42)));
        assert!(
            (n["fl_x"].as_f64().unwrap() - k.fx).abs() < 1e-2
                && (n["cx"].as_f64().unwrap() - (k.cx + 0.5)).abs() < 1e-2,
            "{n}"
        );
        let depth = n["depth_file_path"].as_str().unwrap();
        assert!(folder.join(depth).exists(), "{depth}");
    }
    // The fused cloud: chunks share frames and neighbouring frames see the same walls, so it
    // has far fewer points than the full one, each the mean of points in one voxel.
    let read_ply = |name: &str| -> Vec<[f32; 3]> {
        let b = std::fs::read(folder.join(name)).unwrap();
        let (_, n, off) = ott3r_stages::io::ply::read_ply_header(&b).unwrap();
        (0..n)
            .map(|i| {
                let r = &b[off + 19 * i..];
                std::array::from_fn(|a| f32::from_le_bytes(r[4 * a..4 * a + 4].try_into().unwrap()))
            })
            .collect()
    };
    let (full, fused) = (read_ply("points.ply"), read_ply("fused.ply"));
    assert!(
        fused.len() * 3 < full.len() && !fused.is_empty(),
        "{} fused of {} points",
        fused.len(),
        full.len()
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work/export/scenes.json")).unwrap())
            .unwrap();
    assert_eq!(
        summary[0]["fused_points"].as_u64(),
        Some(fused.len() as u64)
    );
    // Every fused point lies within a voxel's diagonal of a point of the full cloud.
    let grid = |p: &[f32; 3]| p.map(|v| (v / 0.05).floor() as i64);
    let mut near: std::collections::HashSet<[i64; 3]> = std::collections::HashSet::new();
    for p in &full {
        near.insert(grid(p));
    }
    assert!(fused.iter().all(|p| near.contains(&grid(p))
        || (0..27).any(|k| {
            let g = grid(p);
            near.contains(&[g[0] + k % 3 - 1, g[1] + k / 3 % 3 - 1, g[2] + k / 9 - 1])
        })));
}

/// `export` has one part per scene: scenes shard across processes (and a killed export
/// resumes at its scene), and the stage commits from the parts alone.
#[test]
fn export_has_a_part_per_scene_that_shards_and_commits() {
    let (d, _) = recipe_dir(
        r#"name: scenes-export
workdir: work
seed: 9
stages:
  synthetic:
    kind: synthetic
    with: {scenes: 3, frames: 10, width: 64, height: 48, kinds: [room, object], test_scenes: 0}
  ingest: {kind: ingest, inputs: {manifest: synthetic.frames}}
  sample: {kind: sample, inputs: {manifest: ingest}, with: {strategy: chunks, views: 6, overlap: 2}}
  teacher: {kind: teacher, inputs: {samples: sample, manifest: ingest}, with: {samples_per_part: 2}}
  filter: {kind: filter, inputs: {teacher: teacher}, with: {conf_threshold: 0.1, edge: depth}}
  export: {kind: export, inputs: {teacher: teacher, masks: filter}, with: {align: chunks, preview_tiles: 1}}
"#,
    );
    let rep = ok(ott3r(d.path(), &["run", "r.yaml", "--json"]));
    assert_eq!(parts_run(&rep, "export"), Some(3), "{rep}");
    let q = |sql: &str| {
        ok(ott3r(
            d.path(),
            &["query", "r.yaml", sql, "--format", "csv"],
        ))
    };
    assert_eq!(
        q("SELECT count(DISTINCT scene) AS scenes, count(*) AS frames FROM export"),
        "scenes,frames\n3,30\n"
    );
    let ply_vertices = |scene: &str| -> usize {
        let b = std::fs::read(
            d.path()
                .join(format!("work/export/synthetic/{scene}/points.ply")),
        )
        .unwrap();
        ott3r_stages::io::ply::read_ply_header(&b).unwrap().1
    };
    let scenes = ["room000", "object001", "room002"];
    let before: Vec<usize> = scenes.iter().map(|s| ply_vertices(s)).collect();

    // A new param: two shard processes take the scenes (0 and 2, then 1), and the unsharded
    // run commits without exporting anything again.
    let set = ["--set", "export.ply_stride=2"];
    for (shard, parts) in [("0/2", 2), ("1/2", 1)] {
        let rep = ok(ott3r(
            d.path(),
            &[
                &[
                    "run", "r.yaml", "--only", "export", "--shard", shard, "--json",
                ][..],
                &set[..],
            ]
            .concat(),
        ));
        let v: serde_json::Value = serde_json::from_str(&rep).unwrap();
        let st = stage_report(&v, "export");
        assert_eq!(
            (st["action"].as_str(), st["parts_run"].as_u64()),
            (Some("shard_done"), Some(parts)),
            "{st}"
        );
    }
    let rep = ok(ott3r(
        d.path(),
        &[&["run", "r.yaml", "--json"][..], &set[..]].concat(),
    ));
    assert_eq!(parts_run(&rep, "export"), Some(0), "{rep}");
    let after: Vec<usize> = scenes.iter().map(|s| ply_vertices(s)).collect();
    for (b, a) in before.iter().zip(&after) {
        // ceil(kept / 2) per frame, 10 frames a scene.
        assert!(
            *a * 2 >= *b && *a * 2 <= *b + 10,
            "every second kept pixel per frame: {before:?} -> {after:?}"
        );
    }
    let scenes_json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.path().join("work/export/scenes.json")).unwrap())
            .unwrap();
    assert_eq!(scenes_json.as_array().unwrap().len(), 3, "{scenes_json}");
    let v = ok(ott3r(
        d.path(),
        &[&["status", "r.yaml", "--verify"][..], &set[..]].concat(),
    ));
    assert!(v.lines().skip(1).all(|l| l.contains("fresh")), "{v}");
}

#[test]
fn infer_replaces_its_own_results_names_stretched_images_and_refuses_tiny_ones() {
    let d = tempfile::tempdir().unwrap();
    let imgs = d.path().join("frames");
    frames(&imgs, 6);
    let out = d.path().join("out");
    let infer = |extra: &[&str]| {
        let mut a = tiny_infer(&imgs, &out, &RAW_CHUNKS);
        a.extend_from_slice(extra);
        ott3r(d.path(), &a)
    };
    let files = |dir: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    ok(infer(&[]));
    let six = files(&out.join("depth"));
    // The same folder again with every second frame: no depth map of the old frames stays.
    ok(infer(&["--every", "2"]));
    let three = files(&out.join("depth"));
    assert!(
        three.len() * 2 == six.len() && three.iter().all(|f| six.contains(f)),
        "{six:?} -> {three:?}"
    );
    {
        let sub = "confidence";
        assert_eq!(
            files(&out.join(sub)).len(),
            3,
            "{sub}: {:?}",
            files(&out.join(sub))
        );
    }
    // A folder infer did not write is refused, and left alone.
    let other = d.path().join("mine");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "keep").unwrap();
    let o = ott3r(d.path(), &tiny_infer(&imgs, &other, &[]));
    assert!(
        !o.status.success()
            && stderr(&o).contains("is not empty and holds no earlier infer results (`notes.txt`)"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(other.join("notes.txt")).unwrap(),
        "keep"
    );
    // A portrait frame among landscape ones: one warning naming it.
    let px = vec![128u8; 42 * 70 * 3];
    std::fs::write(
        imgs.join("f7.png"),
        encode_png(42, 70, PngPixels::Rgb8(&px)).unwrap(),
    )
    .unwrap();
    let o = infer(&[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("1 of 7 images have another aspect ratio")
            && stderr(&o).contains("f7.png` (42x70)"),
        "{}",
        stderr(&o)
    );
    // A 1x1 image is refused by name.
    std::fs::write(
        imgs.join("f8.png"),
        encode_png(1, 1, PngPixels::Rgb8(&[0, 0, 0])).unwrap(),
    )
    .unwrap();
    let o = infer(&[]);
    assert!(
        !o.status.success()
            && stderr(&o).contains("below 32 pixels on a side")
            && stderr(&o).contains("f8.png` (1x1)"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn infer_with_pose_refine_writes_finite_cameras_for_every_frame() {
    let d = tempfile::tempdir().unwrap();
    let imgs = d.path().join("frames");
    frames(&imgs, 6);
    let out = d.path().join("out");
    let printed = ok(ott3r(
        d.path(),
        &tiny_infer(
            &imgs,
            &out,
            &[
                "--chunk",
                "3",
                "--overlap",
                "1",
                "--pose-refine",
                "photometric",
            ],
        ),
    ));
    assert!(printed.contains("cameras.json"), "{printed}");
    let recipe = std::fs::read_to_string(out.join(".ott3r/infer.yaml")).unwrap();
    assert!(recipe.contains("pose_refine: photometric"), "{recipe}");
    let cams: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    let cams = cams["frames"].as_array().unwrap();
    assert_eq!(cams.len(), 6);
    for c in cams {
        let m: [[f64; 4]; 4] = serde_json::from_value(c["camera_to_world"].clone()).unwrap();
        assert!(m.iter().flatten().all(|v| v.is_finite()), "{m:?}");
    }
}
