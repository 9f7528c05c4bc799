//! Training-cache size and speed: `cargo bench -p ott3r --bench cache`.
//!
//! Data sets, 518x224 (the OTT3R teacher resolution), 2 synthetic scenes (a room walk-through
//! and an object orbit) x 8 views:
//! - `ground_truth`: exact depth and a pinhole camera, confidence logit +30 / -30 (valid /
//!   no depth), mask = the `filter` default (sigmoid > 0.1, not a 3x3 depth edge at rtol 0.03).
//! - `teacher_noise`: the same points scaled by (1 + 0.005 g) with one standard normal g per
//!   14x14 patch (a ViT's per-patch error), confidence logits 2 + sin(u/40) cos(v/30) + 0.3 g'
//!   (g' per patch) on valid pixels and -4 + 0.3 g' elsewhere; mask recomputed.
//! - `pixel_noise` (a stress case beyond the model): `teacher_noise` plus independent
//!   per-pixel noise of 0.1% on depth and 0.001 on each ray coordinate.
//!
//! For each: bytes per image of our cache (coded maps, and the whole Parquet file with
//! metadata, one row group per sample) against the reference format on the same views
//! (float16 local points with NaN where invalid, float16 confidence, float32 4x4 poses,
//! run-length mask, deflate `.npz` per sample), and encode / decode images per second on one
//! core (best of 3 passes).
//!
//! `OTT3R_BENCH_CACHE=WORKDIR[:STAGE]` measures a committed cache on real data instead (see
//! [`real_cache`]): `OTT3R_BENCH_CACHE=work/7scenes-gt cargo bench -p ott3r --bench cache`.

use std::hint::black_box;
use std::time::Instant;

use ott3r_geom::edges::{valid_mask, EdgeRule};
use ott3r_geom::{CamToWorld, Intrinsics};
use ott3r_stages::io::npz::{write_npz, NpyArray};
use ott3r_stages::kinds::synthetic::render::render;
use ott3r_stages::kinds::synthetic::scene::{generate, SceneKind};
use ott3r_stages::rng::Rng;
use ott3r_stages::tables::cache::codec::{decode, encode, ViewMaps};
use ott3r_stages::tables::cache::table;
use pipeline::dataset::{encode_parquet, Table};

const W: usize = 518;
const H: usize = 224;
const VIEWS: usize = 8;
const PASSES: usize = 3;

struct View {
    pts: Vec<[f32; 3]>,
    conf: Vec<f32>,
    mask: Vec<bool>,
    pose: CamToWorld,
}

fn gauss(r: &mut Rng) -> f64 {
    let (u1, u2) = (r.uniform(1e-12, 1.0), r.uniform(0.0, 1.0));
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn mask_of(pts: &[[f32; 3]], conf: &[f32]) -> Vec<bool> {
    let m = valid_mask(pts, conf, H, W, 0.1, EdgeRule::Depth { rtol: 0.03 }, 3);
    m.iter().zip(pts).map(|(&k, p)| k && p[2] > 0.0).collect()
}

fn ground_truth() -> Vec<View> {
    let mut out = Vec::new();
    for (seed, kind) in [(1, SceneKind::Room), (2, SceneKind::Object)] {
        let sc = generate(kind, seed, VIEWS, W as u32, H as u32);
        for cam in &sc.cameras {
            let f = render(&sc, cam);
            let k = &cam.intrinsics;
            let mut pts = Vec::with_capacity(W * H);
            let mut conf = Vec::with_capacity(W * H);
            for v in 0..H {
                for u in 0..W {
                    let z = f.depth[v * W + u];
                    if z > 0.0 {
                        let (rx, ry) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
                        pts.push([(rx * z as f64) as f32, (ry * z as f64) as f32, z]);
                        conf.push(30.0);
                    } else {
                        pts.push([0.0; 3]);
                        conf.push(-30.0);
                    }
                }
            }
            let pose = CamToWorld::from_homogeneous(&cam.cam_to_world.to_homogeneous());
            let mask = mask_of(&pts, &conf);
            out.push(View {
                pts,
                conf,
                mask,
                pose,
            });
        }
    }
    out
}

fn teacher_noise(gt: &[View], pixel: bool) -> Vec<View> {
    let mut r = Rng::new(11);
    let (pw, ph) = (W.div_ceil(14), H.div_ceil(14));
    gt.iter()
        .map(|v| {
            let scale: Vec<f64> = (0..pw * ph).map(|_| 1.0 + 0.005 * gauss(&mut r)).collect();
            let cnoise: Vec<f64> = (0..pw * ph).map(|_| 0.3 * gauss(&mut r)).collect();
            let mut pts = v.pts.clone();
            let mut conf = v.conf.clone();
            for i in 0..W * H {
                let (u, vv) = (i % W, i / W);
                let patch = (vv / 14) * pw + u / 14;
                let p = &mut pts[i];
                let valid = p[2] > 0.0;
                if valid {
                    let s = scale[patch];
                    let (mut rx, mut ry, mut z) = (
                        p[0] as f64 / p[2] as f64,
                        p[1] as f64 / p[2] as f64,
                        p[2] as f64 * s,
                    );
                    if pixel {
                        z *= 1.0 + 0.001 * gauss(&mut r);
                        rx += 0.001 * gauss(&mut r);
                        ry += 0.001 * gauss(&mut r);
                    }
                    *p = [(rx * z) as f32, (ry * z) as f32, z as f32];
                }
                let base = if valid {
                    2.0 + (u as f64 / 40.0).sin() * (vv as f64 / 30.0).cos()
                } else {
                    -4.0
                };
                conf[i] = (base + cnoise[patch]) as f32;
            }
            let mask = mask_of(&pts, &conf);
            View {
                pts,
                conf,
                mask,
                pose: v.pose,
            }
        })
        .collect()
}

/// Run lengths of a mask, starting with a (possibly empty) run of `false`.
fn rle(mask: &[bool]) -> Vec<u32> {
    let mut runs = Vec::new();
    let (mut cur, mut n) = (false, 0u32);
    for &m in mask {
        if m == cur {
            n += 1;
        } else {
            runs.push(n);
            cur = m;
            n = 1;
        }
    }
    runs.push(n);
    runs
}

/// The reference's per-sample `.npz`.
fn reference_npz(views: &[View]) -> Vec<u8> {
    reference_npz_sized(views, W, H)
}

fn reference_npz_sized(views: &[View], w: usize, h: usize) -> Vec<u8> {
    let n = views.len();
    let mut pts = Vec::with_capacity(n * w * h * 3);
    let mut conf = Vec::with_capacity(n * w * h);
    let mut poses = Vec::with_capacity(n * 16);
    let mut runs = Vec::new();
    let mut offsets = vec![0u32];
    for v in views {
        for (p, &m) in v.pts.iter().zip(&v.mask) {
            pts.extend_from_slice(&if m { *p } else { [f32::NAN; 3] });
        }
        conf.extend_from_slice(&v.conf);
        poses.extend(v.pose.to_row().iter().map(|&x| x as f32));
        poses.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
        runs.extend(rle(&v.mask));
        offsets.push(runs.len() as u32);
    }
    let arrays = [
        NpyArray::f16("local_points", &[n, h, w, 3], &pts),
        NpyArray::f16("conf", &[n, h, w], &conf),
        NpyArray::f32("camera_poses", &[n, 4, 4], &poses),
        NpyArray::u32("mask_runs", &[runs.len()], &runs),
        NpyArray::u32("mask_offsets", &[offsets.len()], &offsets),
    ];
    write_npz(&arrays, true).expect("npz")
}

fn best<F: FnMut()>(mut f: F) -> f64 {
    (0..PASSES)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn parquet_bytes(
    views: &[View],
    codes: &[ott3r_stages::tables::cache::codec::EncodedView],
) -> usize {
    let mut batches = Vec::new();
    for (s, chunk) in codes.chunks(VIEWS).enumerate() {
        let rows: Vec<table::CacheRow> = chunk
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let v = &views[s * VIEWS + k];
                table::CacheRow {
                    meta: table::ViewMeta {
                        sample_id: format!("synthetic/scene{s}/0000"),
                        view: k as u32,
                        dataset: "synthetic".into(),
                        scene: format!("scene{s}"),
                        split: "train".into(),
                        strategy: "strided".into(),
                        image: format!("/data/synthetic/scene{s}/rgb/{k:04}.png"),
                        frame: k as u32,
                        width: W as u32,
                        height: H as u32,
                        image_width: W as u32,
                        image_height: H as u32,
                        pose: v.pose,
                        valid_fraction: 0.5,
                        mean_conf: 0.9,
                        depth_min: Some(1.0),
                        depth_median: Some(2.0),
                        depth_max: Some(3.0),
                        intrinsics: Some(Intrinsics {
                            fx: 400.0,
                            fy: 400.0,
                            cx: 259.0,
                            cy: 112.0,
                        }),
                        model: "ground_truth".into(),
                    },
                    code: c.clone(),
                }
            })
            .collect();
        batches.push(table::to_batch(&rows).expect("batch"));
    }
    let mut t = Table::new(table::schema(), batches);
    t.props = Some(table::writer_props());
    t.row_group_per_batch = true;
    encode_parquet(&t, &[]).expect("parquet").len()
}

/// `OTT3R_BENCH_CACHE=WORKDIR[:STAGE]`: a committed cache (default stage `cache`) against the
/// reference format on the same views: the bytes of its `views` Parquet files per view, and the
/// reference `.npz` (float16 points with NaN where invalid, float16 confidence, float32 poses,
/// run-length mask, deflate) per sample of the decoded views. The decoded points carry the
/// cache's quantisation (at most 5e-4 of depth, below float16's 4.9e-4 relative half-step
/// plus rounding), so the reference sees no more detail than the original labels had.
fn real_cache(spec: &str) {
    use ott3r_stages::tables::cache::reader::CacheReader;
    let (workdir, stage) = spec.split_once(':').unwrap_or((spec, "cache"));
    let store =
        pipeline::store::Store::open(workdir).unwrap_or_else(|e| panic!("`{workdir}`: {e}"));
    let reader = CacheReader::open(&store, stage).unwrap_or_else(|e| panic!("{e}"));
    let (mut views_n, mut reference, mut valid, mut px) = (0usize, 0usize, 0usize, 0usize);
    let mut size = (0, 0);
    let ids: Vec<String> = reader.sample_ids().map(str::to_string).collect();
    for id in &ids {
        let s = reader.read_sample(id).unwrap_or_else(|e| panic!("{e}"));
        let (w, h) = (s.views[0].maps.width, s.views[0].maps.height);
        size = (w, h);
        let views: Vec<View> = s
            .views
            .iter()
            .map(|v| View {
                pts: v.maps.local_points.clone(),
                conf: v.maps.conf.clone(),
                mask: v.maps.mask.clone(),
                pose: v.meta.pose,
            })
            .collect();
        valid += views
            .iter()
            .map(|v| v.mask.iter().filter(|&&b| b).count())
            .sum::<usize>();
        px += views.len() * w * h;
        views_n += views.len();
        reference += reference_npz_sized(&views, w, h).len();
    }
    let dir = store
        .local_path(&format!("{stage}/views"))
        .expect("a local workdir");
    let parquet: u64 = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("`{}`: {e}", dir.display()))
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".parquet"))
        .map(|e| e.metadata().map(|m| m.len()).unwrap_or(0))
        .sum();
    let n = views_n as f64;
    println!(
        "cache `{stage}` in `{workdir}`: {} samples, {views_n} views at {}x{}, {:.1}% valid",
        ids.len(),
        size.0,
        size.1,
        100.0 * valid as f64 / px.max(1) as f64
    );
    println!(
        "parquet B/img {:.0}   reference .npz B/img {:.0}   ref/ours {:.2}x",
        parquet as f64 / n,
        reference as f64 / n,
        reference as f64 / parquet as f64
    );
}

fn main() {
    // One core: the figures are per core.
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .ok();
    if let Ok(spec) = std::env::var("OTT3R_BENCH_CACHE") {
        real_cache(&spec);
        return;
    }
    // `OTT3R_BENCH_LEVEL=n` tries another zstd level (the stage's `level` param; default 3).
    let level: i32 = std::env::var("OTT3R_BENCH_LEVEL")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let gt = ground_truth();
    let sets = [
        (
            "ground_truth",
            gt.iter()
                .map(|v| View {
                    pts: v.pts.clone(),
                    conf: v.conf.clone(),
                    mask: v.mask.clone(),
                    pose: v.pose,
                })
                .collect::<Vec<_>>(),
        ),
        ("teacher_noise", teacher_noise(&gt, false)),
        ("pixel_noise", teacher_noise(&gt, true)),
    ];
    println!(
        "{W}x{H}, {} views per set, one core, zstd level {level}; B/img = bytes per image",
        gt.len()
    );
    println!(
        "{:<14} {:>6} {:>10} {:>12} {:>12} {:>8} {:>10} {:>10} {:>12}",
        "set",
        "valid",
        "ours B/img",
        "parquet B/img",
        "ref B/img",
        "ref/ours",
        "enc img/s",
        "dec img/s",
        "ref enc img/s"
    );
    for (name, views) in &sets {
        let maps: Vec<ViewMaps> = views
            .iter()
            .map(|v| ViewMaps {
                width: W,
                height: H,
                local_points: &v.pts,
                conf_logits: &v.conf,
                mask: &v.mask,
            })
            .collect();
        let mut codes = Vec::new();
        let t_enc = best(|| {
            codes = maps
                .iter()
                .map(|m| encode(m, level).expect("encode"))
                .collect()
        });
        let t_dec = best(|| {
            for c in &codes {
                black_box(decode(c).expect("decode"));
            }
        });
        // Check the bounds on this data too (the bench must not measure a broken codec).
        for (m, c) in maps.iter().zip(&codes) {
            let d = decode(c).unwrap();
            for i in 0..W * H {
                if m.mask[i] {
                    for k in 0..3 {
                        let e = (m.local_points[i][k] - d.local_points[i][k]).abs() as f64
                            / m.local_points[i][2] as f64;
                        assert!(e <= 5e-4, "{name}: error {e}");
                    }
                }
            }
        }
        let ours: usize = codes.iter().map(|c| c.bytes()).sum();
        let pq = parquet_bytes(views, &codes);
        let mut reference = 0usize;
        let t_ref = best(|| {
            reference = views
                .chunks(VIEWS)
                .map(reference_npz)
                .map(|b| b.len())
                .sum()
        });
        let n = views.len() as f64;
        let valid = views
            .iter()
            .map(|v| v.mask.iter().filter(|&&b| b).count())
            .sum::<usize>() as f64
            / (n * (W * H) as f64);
        println!(
            "{name:<14} {:>5.1}% {:>10.0} {:>12.0} {:>12.0} {:>7.1}x {:>10.0} {:>10.0} {:>12.1}",
            100.0 * valid,
            ours as f64 / n,
            pq as f64 / n,
            reference as f64 / n,
            reference as f64 / pq as f64,
            n / t_enc,
            n / t_dec,
            n / t_ref
        );
    }
    println!(
        "ref/ours compares the whole Parquet file (metadata included) with the reference .npz."
    );
}
