//! DTU (the MVS evaluation layout used by MVSNet and, after it, by pi3's and DUSt3R's
//! evaluations) -> manifest rows, foreground masks and ground-truth clouds.
//!
//! ```text
//! root/scanNN/images/NNNNNNNN.png (or .jpg)   the rectified images, 1600x1200
//! root/scanNN/mask/NNN.png                    optional foreground masks
//! root/scanNN/cams/NNNNNNNN_cam.txt           MVSNet camera file (below)
//! root/Points/stl/stlNNN_total.ply            optional ground-truth cloud of scan NNN
//! ```
//!
//! An MVSNet camera file:
//!
//! ```text
//! extrinsic
//! r11 r12 r13 t1      4x4 world-to-camera, OpenCV axes, millimetres
//! r21 r22 r23 t2
//! r31 r32 r33 t3
//! 0 0 0 1
//!
//! intrinsic
//! fx 0 cx             pixels, for the image next to it
//! 0 fy cy
//! 0 0 1
//!
//! depth_min depth_interval [depth_num depth_max]
//! ```
//!
//! Decisions:
//! - Units stay DTU's millimetres: pose translations (and the ground-truth clouds, marked
//!   `mm` in `gt_clouds`) are in mm, not converted to metres, because the DTU protocol
//!   (its 100 mm ICP threshold, its accuracy/completeness distances) is stated in mm and the
//!   clouds are read as they are. Consumers must not assume metres for dataset `dtu`.
//! - Poses: the file's world-to-camera `[R | t]` is inverted rigidly to camera-to-world
//!   `[Rᵀ | -Rᵀ t]` (the camera centre is `-Rᵀ t`); R must be a rotation within 1e-4
//!   (orthonormal, det +1), else the file and line are reported.
//! - Intrinsics: the file's K, taken as given (pixel centres at integers, as the manifest
//!   wants; skew must be 0). With `check_files`, a principal point that does not fit the
//!   image is an error: MVSNet's *training* cams are for a 4x smaller image.
//! - Frames are numbered by the image's file name (`00000012.png` -> 12); the camera and
//!   mask of frame n are the files whose names give n (`00000012_cam.txt`, `012.png`).
//! - No depth maps (the evaluation layout has none); split `test` unless the `split`
//!   param says otherwise; dataset `dtu`, scene = the scan folder (`scan24`).
//! - The ground-truth cloud is looked up as `Points/stl/stl{NNN:03}_total.ply` for
//!   `scanNNN`; a missing one is not an error (the folder is optional).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::common::{
    self, content_lines, entries, last_line, numbers, read_text, Adapted, Entry, GtCloud, Mask,
    Mat3, Problem, Units,
};
use crate::tables::manifest::{Intrinsics, ManifestRow};

pub const DATASET: &str = "dtu";

/// DTU's rectified image size; used as the size when files are not checked.
pub const SIZE: (u32, u32) = (1600, 1200);

/// Orthonormality tolerance of the extrinsic rotations (MVSNet prints 6-7 digits).
pub const ROTATION_TOLERANCE: f64 = 1e-4;

/// The split of every row unless the `split` param is set.
pub const DEFAULT_SPLIT: &str = "test";

#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Keep only these scan folders (`scan24`). Empty: every `scanNN` folder.
    pub scenes: Vec<String>,
    pub split: Option<String>,
}

/// A parsed MVSNet camera file.
#[derive(Debug, Clone, PartialEq)]
pub struct Cam {
    /// World-to-camera rotation and translation (mm).
    pub r: Mat3,
    pub t: [f64; 3],
    pub k: Intrinsics,
    /// `depth_min depth_interval ...` as written (empty when the line is absent).
    pub depth_range: Vec<f64>,
    /// Line of `extrinsic` (the manifest's `line` for the frame).
    pub line: u64,
}

fn digits(s: &str) -> Option<u32> {
    (!s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))
        .then(|| s.parse().ok())
        .flatten()
}

/// `scan24` -> 24.
fn scan_number(name: &str) -> Option<u32> {
    digits(name.strip_prefix("scan")?)
}

/// `00000012.png` -> 12 (for the given lower-case extensions).
fn numbered(name: &str, exts: &[&str]) -> Option<u32> {
    let (stem, ext) = name.rsplit_once('.')?;
    exts.contains(&ext.to_ascii_lowercase().as_str())
        .then(|| digits(stem))
        .flatten()
}

/// Reads a DTU tree. Image sizes are [`SIZE`] until `common::check_files` reads them.
pub fn adapt(root: &Path, opts: &Options) -> Adapted {
    let mut out = Adapted::default();
    let split = opts
        .split
        .clone()
        .unwrap_or_else(|| DEFAULT_SPLIT.to_string());
    let top = entries(root, &mut out.problems);
    let mut asked = vec![false; opts.scenes.len()];
    for scan in top.iter().filter(|e| e.is_dir) {
        let Some(n) = scan_number(&scan.name) else {
            continue;
        };
        if !opts.scenes.is_empty() {
            let hit: Vec<usize> = (0..opts.scenes.len())
                .filter(|&i| opts.scenes[i] == scan.name)
                .collect();
            if hit.is_empty() {
                continue;
            }
            for i in hit {
                asked[i] = true;
            }
        }
        adapt_scan(scan, &split, &mut out);
        let cloud = root
            .join("Points")
            .join("stl")
            .join(format!("stl{n:03}_total.ply"));
        if cloud.is_file() {
            out.clouds.push(GtCloud {
                dataset: DATASET.into(),
                scene: scan.name.clone(),
                cloud: cloud.display().to_string(),
                units: Units::Millimetres,
            });
        }
    }
    for (s, hit) in opts.scenes.iter().zip(asked) {
        if !hit {
            out.problems.push(Problem::file(
                root,
                format!("scene `{s}` (param `scenes`) is not there"),
            ));
        }
    }
    out.sort();
    out
}

/// Frame number -> file, for the files of `dir` named by a number; other files are counted
/// in `ignored`, and two files giving one number (`1.png`, `001.jpg`) are a problem.
fn by_number(
    files: &[Entry],
    number: impl Fn(&str) -> Option<u32>,
    ignored: &mut usize,
    problems: &mut Vec<Problem>,
) -> BTreeMap<u32, PathBuf> {
    let mut map: BTreeMap<u32, PathBuf> = BTreeMap::new();
    for f in files.iter().filter(|e| !e.is_dir) {
        let Some(n) = number(&f.name) else {
            *ignored += 1;
            continue;
        };
        if let Some(prev) = map.get(&n) {
            problems.push(Problem::file(
                &f.path,
                format!("frame {n} is also `{}`", prev.display()),
            ));
            continue;
        }
        map.insert(n, f.path.clone());
    }
    map
}

fn adapt_scan(scan: &Entry, split: &str, out: &mut Adapted) {
    let images_dir = scan.path.join("images");
    let cams_dir = scan.path.join("cams");
    if !images_dir.is_dir() {
        out.problems.push(Problem::file(
            &images_dir,
            "missing (expected images/NNNNNNNN.png or .jpg)",
        ));
        return;
    }
    let mut ignored = 0;
    let files = entries(&images_dir, &mut out.problems);
    let images = by_number(
        &files,
        |n| numbered(n, &["png", "jpg", "jpeg"]),
        &mut ignored,
        &mut out.problems,
    );
    if ignored > 0 {
        out.warnings.push(format!(
            "`{}`: ignored {ignored} files not named NNNNNNNN.png/.jpg",
            images_dir.display()
        ));
    }
    if images.is_empty() {
        out.problems.push(Problem::file(
            &images_dir,
            "holds no NNNNNNNN.png or .jpg image",
        ));
        return;
    }
    if !cams_dir.is_dir() {
        // One problem for the scan rather than one per image.
        out.problems.push(Problem::file(
            &cams_dir,
            "missing (expected cams/NNNNNNNN_cam.txt)",
        ));
        return;
    }
    let mut unused = 0; // `pair.txt` and the like live next to the cams in some copies
    let files = entries(&cams_dir, &mut out.problems);
    let cams = by_number(
        &files,
        |n| n.strip_suffix("_cam.txt").and_then(digits),
        &mut unused,
        &mut out.problems,
    );
    let mask_dir = scan.path.join("mask");
    let masks = if mask_dir.is_dir() {
        let files = entries(&mask_dir, &mut out.problems);
        by_number(
            &files,
            |n| numbered(n, &["png"]),
            &mut unused,
            &mut out.problems,
        )
    } else {
        BTreeMap::new()
    };
    for (n, img) in images {
        let Some(cam_path) = cams.get(&n) else {
            out.problems.push(Problem::file(
                &cams_dir.join(format!("{n:08}_cam.txt")),
                format!("missing camera file for image `{}`", img.display()),
            ));
            continue;
        };
        let cam = match parse_cam(cam_path) {
            Ok(c) => c,
            Err(e) => {
                out.problems.extend(e);
                continue;
            }
        };
        out.rows.push(ManifestRow {
            image: img.display().to_string(),
            scene: scan.name.clone(),
            dataset: DATASET.into(),
            split: split.to_string(),
            frame: n,
            width: SIZE.0,
            height: SIZE.1,
            intrinsics: Some(cam.k),
            depth: None,
            pose: Some(common::invert_rigid(&cam.r, &cam.t)),
            stride: 1,
            source: cam_path.display().to_string(),
            line: cam.line,
        });
        if let Some(m) = masks.get(&n) {
            out.masks.push(Mask {
                dataset: DATASET.into(),
                scene: scan.name.clone(),
                frame: n,
                mask: m.display().to_string(),
            });
        }
    }
}

pub fn parse_cam(path: &Path) -> Result<Cam, Vec<Problem>> {
    let text = read_text(path).map_err(|p| vec![p])?;
    parse_cam_text(path, &text)
}

/// Reads the `extrinsic` / `intrinsic` blocks and the depth line; every problem names its
/// line. A token that is not a number does not stop the parse, a missing block does.
pub fn parse_cam_text(path: &Path, text: &str) -> Result<Cam, Vec<Problem>> {
    let mut c = CamText {
        path,
        lines: content_lines(text),
        eof: last_line(text),
        i: 0,
        problems: Vec::new(),
    };
    let ext_line = c.keyword("extrinsic").map_err(|p| vec![p])?;
    let e = c.matrix(4, "extrinsic");
    if let Err(p) = c.keyword("intrinsic") {
        c.problems.push(p);
        return Err(c.problems);
    }
    let k = c.matrix(3, "intrinsic");
    let depth_range = c.depth_line();
    let (Some(e), Some(k)) = (e, k) else {
        return Err(c.problems);
    };
    let r = c.check_extrinsic(&e);
    c.check_intrinsic(&k);
    if !c.problems.is_empty() {
        return Err(c.problems);
    }
    Ok(Cam {
        r,
        t: [e[0].1[3], e[1].1[3], e[2].1[3]],
        k: Intrinsics {
            fx: k[0].1[0],
            fy: k[1].1[1],
            cx: k[0].1[2],
            cy: k[1].1[2],
        },
        depth_range,
        line: ext_line,
    })
}

/// A camera file's content lines as [`parse_cam_text`] reads them: `i` is the next line, and
/// the problems found so far.
struct CamText<'a> {
    path: &'a Path,
    lines: Vec<(u64, &'a str)>,
    eof: u64,
    i: usize,
    problems: Vec<Problem>,
}

/// A matrix's rows with their line numbers.
type Rows = Vec<(u64, Vec<f64>)>;

impl CamText<'_> {
    fn keyword(&mut self, kw: &str) -> Result<u64, Problem> {
        match self.lines.get(self.i) {
            Some(&(ln, l)) if l.eq_ignore_ascii_case(kw) => {
                self.i += 1;
                Ok(ln)
            }
            Some(&(ln, l)) => Err(Problem::at(
                self.path,
                ln,
                format!("expected `{kw}`, found `{l}`"),
            )),
            None => Err(Problem::at(
                self.path,
                self.eof,
                format!("the file ends before `{kw}`"),
            )),
        }
    }

    fn matrix(&mut self, rows: usize, what: &str) -> Option<Rows> {
        let path = self.path;
        let mut m = Vec::with_capacity(rows);
        let mut bad = false;
        for r in 0..rows {
            let Some(&(ln, l)) = self.lines.get(self.i) else {
                self.problems.push(Problem::at(
                    path,
                    self.eof,
                    format!("the file ends inside the {what} matrix (after {r} of {rows} rows)"),
                ));
                return None;
            };
            if l.eq_ignore_ascii_case("intrinsic") || l.eq_ignore_ascii_case("extrinsic") {
                self.problems.push(Problem::at(
                    path,
                    ln,
                    format!("the {what} matrix has {r} rows, {rows} expected"),
                ));
                return None;
            }
            self.i += 1;
            match numbers(l) {
                Ok(v) if v.len() == rows => m.push((ln, v)),
                Ok(v) => {
                    self.problems.push(Problem::at(
                        path,
                        ln,
                        format!(
                            "expected {rows} numbers in row {} of the {what} matrix, found {}",
                            r + 1,
                            v.len()
                        ),
                    ));
                    bad = true;
                }
                Err(e) => {
                    self.problems.push(Problem::at(
                        path,
                        ln,
                        format!("row {} of the {what} matrix: {e}", r + 1),
                    ));
                    bad = true;
                }
            }
        }
        (!bad).then_some(m)
    }

    /// `depth_min depth_interval [...]` when the file has a line after the matrices.
    fn depth_line(&mut self) -> Vec<f64> {
        let mut depth_range = Vec::new();
        if let Some(&(ln, l)) = self.lines.get(self.i) {
            match numbers(l) {
                Ok(v) if v.len() >= 2 => depth_range = v,
                Ok(v) => self.problems.push(Problem::at(
                    self.path,
                    ln,
                    format!(
                        "expected `depth_min depth_interval [...]`, found {} number",
                        v.len()
                    ),
                )),
                Err(err) => {
                    self.problems
                        .push(Problem::at(self.path, ln, format!("depth line: {err}")))
                }
            }
        }
        depth_range
    }

    /// The extrinsic's rotation, once its bottom row and rotation are checked.
    fn check_extrinsic(&mut self, e: &Rows) -> Mat3 {
        let path = self.path;
        if let Some(m) = common::bottom_row_problem(&e[3].1) {
            self.problems
                .push(Problem::at(path, e[3].0, format!("extrinsic: {m}")));
        }
        let r: Mat3 = [
            [e[0].1[0], e[0].1[1], e[0].1[2]],
            [e[1].1[0], e[1].1[1], e[1].1[2]],
            [e[2].1[0], e[2].1[1], e[2].1[2]],
        ];
        if let Some(m) = common::rotation_problem(&r, ROTATION_TOLERANCE) {
            self.problems
                .push(Problem::at(path, e[0].0, format!("extrinsic: {m}")));
        }
        r
    }

    /// A pinhole `[fx 0 cx; 0 fy cy; 0 0 1]` with positive focal lengths.
    fn check_intrinsic(&mut self, k: &Rows) {
        let path = self.path;
        let (fx, fy) = (k[0].1[0], k[1].1[1]);
        if !(fx > 0.0 && fy > 0.0) {
            self.problems.push(Problem::at(
                path,
                k[0].0,
                format!("intrinsic: fx = {fx} and fy = {fy} must be positive"),
            ));
        } else if k[0].1[1].abs() > 1e-6 * fx {
            self.problems.push(Problem::at(
                path,
                k[0].0,
                format!(
                    "intrinsic: skew {} is not supported (the manifest holds fx, fy, cx, cy)",
                    k[0].1[1]
                ),
            ));
        }
        if k[1].1[0].abs() > 1e-6 {
            self.problems.push(Problem::at(
                path,
                k[1].0,
                "intrinsic: row 2 must be `0 fy cy`",
            ));
        }
        if k[2].1[0].abs() > 1e-6 || k[2].1[1].abs() > 1e-6 || (k[2].1[2] - 1.0).abs() > 1e-6 {
            self.problems.push(Problem::at(
                path,
                k[2].0,
                "intrinsic: row 3 must be `0 0 1`",
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::common::testutil::{rgb_png, write};
    use super::*;

    /// A world-to-camera rotation: 30 degrees about x, then 45 about z (R = Rz Rx).
    fn rot() -> Mat3 {
        let (sa, ca) = 30f64.to_radians().sin_cos();
        let (sb, cb) = 45f64.to_radians().sin_cos();
        let rx = [[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]];
        let rz = [[cb, -sb, 0.0], [sb, cb, 0.0], [0.0, 0.0, 1.0]];
        let mut r = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = (0..3).map(|k| rz[i][k] * rx[k][j]).sum();
            }
        }
        r
    }

    fn cam_text(r: &Mat3, t: [f64; 3], k: [f64; 4]) -> String {
        let mut s = String::from("extrinsic\n");
        for i in 0..3 {
            s += &format!("{:.12} {:.12} {:.12} {}\n", r[i][0], r[i][1], r[i][2], t[i]);
        }
        s += "0.0 0.0 0.0 1.0\n\nintrinsic\n";
        s += &format!(
            "{} 0.0 {}\n0.0 {} {}\n0.0 0.0 1.0\n\n425.0 2.5 192 933.8\n",
            k[0], k[2], k[1], k[3]
        );
        s
    }

    const K: [f64; 4] = [2892.33, 2883.18, 823.205, 619.071];

    /// scan1 (frames 0, 1, 10; masks for 0 and 10; GT cloud), scan10 (frame 3, jpg), other folders.
    fn tree() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let r = dir.path();
        for (scan, n, ext) in [
            ("scan1", 10, "png"),
            ("scan1", 0, "png"),
            ("scan1", 1, "png"),
            ("scan10", 3, "jpg"),
        ] {
            write(&r.join(format!("{scan}/images/{n:08}.{ext}")), b"img");
            write(
                &r.join(format!("{scan}/cams/{n:08}_cam.txt")),
                cam_text(&rot(), [10.0 * n as f64, -20.0, 500.0], K).as_bytes(),
            );
        }
        write(&r.join("scan1/cams/pair.txt"), b"49\n");
        write(&r.join("scan1/mask/000.png"), b"m");
        write(&r.join("scan1/mask/010.png"), b"m");
        write(&r.join("Points/stl/stl001_total.ply"), b"ply\n");
        write(&r.join("Cameras/readme.txt"), b"x");
        dir
    }

    #[test]
    fn rows_masks_clouds_and_pose_inversion() {
        let dir = tree();
        let a = adapt(dir.path(), &Options::default());
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        let got: Vec<(&str, u32, &str)> = a
            .rows
            .iter()
            .map(|r| (r.scene.as_str(), r.frame, r.split.as_str()))
            .collect();
        // Plain string order of scenes, as the manifest sorts: scan1 < scan10.
        assert_eq!(
            got,
            vec![
                ("scan1", 0, "test"),
                ("scan1", 1, "test"),
                ("scan1", 10, "test"),
                ("scan10", 3, "test")
            ]
        );
        let row = &a.rows[2];
        assert_eq!(row.dataset, "dtu");
        assert_eq!((row.width, row.height), SIZE);
        assert_eq!(row.depth, None);
        assert!(row.image.ends_with("scan1/images/00000010.png"));
        assert!(row.source.ends_with("scan1/cams/00000010_cam.txt"));
        assert_eq!(row.line, 1);
        assert_eq!(
            row.intrinsics,
            Some(Intrinsics {
                fx: K[0],
                fy: K[1],
                cx: K[2],
                cy: K[3]
            })
        );
        assert!(a.rows[3].image.ends_with("scan10/images/00000003.jpg"));

        // camera-to-world is the inverse of world-to-camera: C2W * W2C = I (4x4).
        let r = rot();
        let t = [100.0, -20.0, 500.0];
        let p = row.pose.unwrap().to_row();
        let c2w = |i: usize, j: usize| {
            if i == 3 {
                [0.0, 0.0, 0.0, 1.0][j]
            } else {
                p[4 * i + j]
            }
        };
        let w2c = |i: usize, j: usize| match (i, j) {
            (3, _) => [0.0, 0.0, 0.0, 1.0][j],
            (_, 3) => t[i],
            _ => r[i][j],
        };
        for i in 0..4 {
            for j in 0..4 {
                let v: f64 = (0..4).map(|k| c2w(i, k) * w2c(k, j)).sum();
                assert!(
                    (v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-9,
                    "({i},{j}) = {v}"
                );
            }
        }
        // The camera centre (the translation of camera-to-world) is -Rᵀ t, in mm; and it
        // maps to the camera's origin under world-to-camera.
        for i in 0..3 {
            let c: f64 = -(0..3).map(|k| r[k][i] * t[k]).sum::<f64>();
            assert!((p[4 * i + 3] - c).abs() < 1e-9);
        }
        let centre = [p[3], p[7], p[11]];
        for i in 0..3 {
            let x: f64 = (0..3).map(|k| r[i][k] * centre[k]).sum::<f64>() + t[i];
            assert!(x.abs() < 1e-9);
        }

        assert_eq!(
            a.masks
                .iter()
                .map(|m| (m.scene.as_str(), m.frame))
                .collect::<Vec<_>>(),
            vec![("scan1", 0), ("scan1", 10)]
        );
        assert!(a.masks[1].mask.ends_with("scan1/mask/010.png"));
        assert_eq!(a.clouds.len(), 1);
        assert_eq!(
            (a.clouds[0].scene.as_str(), a.clouds[0].units.as_str()),
            ("scan1", "mm")
        );
        assert!(a.clouds[0].cloud.ends_with("Points/stl/stl001_total.ply"));
    }

    #[test]
    fn scenes_and_split_options() {
        let dir = tree();
        let a = adapt(
            dir.path(),
            &Options {
                scenes: vec!["scan10".into(), "scan99".into()],
                split: Some("val".into()),
            },
        );
        assert_eq!(a.rows.len(), 1);
        assert_eq!(
            (a.rows[0].scene.as_str(), a.rows[0].split.as_str()),
            ("scan10", "val")
        );
        assert!(a.clouds.is_empty(), "no stl010");
        assert_eq!(a.problems.len(), 1);
        assert!(a.problems[0].reason.contains("scene `scan99`"));
    }

    #[test]
    fn bad_cams_and_missing_files_are_all_reported_with_lines() {
        let dir = tree();
        let r = dir.path();
        let cams = r.join("scan1/cams");
        // Not orthonormal: the rotation scaled by 1.01.
        let mut scaled = rot();
        for row in &mut scaled {
            for v in row.iter_mut() {
                *v *= 1.01;
            }
        }
        write(
            &cams.join("00000000_cam.txt"),
            cam_text(&scaled, [0.0; 3], K).as_bytes(),
        );
        // A word in the matrix and a short row.
        let bad = cam_text(&rot(), [0.0; 3], K)
            .replace("0.0 0.0 0.0 1.0", "0.0 0.0 zero 1.0")
            .replace("0.0 0.0 1.0\n", "0.0 1.0\n");
        write(&cams.join("00000001_cam.txt"), bad.as_bytes());
        std::fs::remove_file(cams.join("00000010_cam.txt")).unwrap();
        std::fs::remove_dir_all(r.join("scan10/cams")).unwrap();
        write(&r.join("scan2/images/readme.md"), b"x");
        let a = adapt(r, &Options::default());
        let msgs: Vec<String> = a.problems.iter().map(|p| p.to_string()).collect();
        let has = |s: &str| msgs.iter().any(|m| m.contains(s));
        let c = |f: &str| cams.join(f).display().to_string();
        assert!(
            has(&format!(
                "{}:2: extrinsic: the rotation is not orthonormal",
                c("00000000_cam.txt")
            )),
            "{msgs:#?}"
        );
        assert!(
            has(&format!(
                "{}:5: row 4 of the extrinsic matrix: `zero` is not a number",
                c("00000001_cam.txt")
            )),
            "{msgs:#?}"
        );
        assert!(
            has(&format!(
                "{}:10: expected 3 numbers in row 3 of the intrinsic matrix, found 2",
                c("00000001_cam.txt")
            )),
            "{msgs:#?}"
        );
        assert!(
            has(&format!(
                "{}: missing camera file for image",
                c("00000010_cam.txt")
            )),
            "{msgs:#?}"
        );
        assert!(has("scan10/cams: missing"), "{msgs:#?}");
        assert!(
            has("scan2/images: holds no NNNNNNNN.png or .jpg image"),
            "{msgs:#?}"
        );
        assert_eq!(msgs.len(), 6, "{msgs:#?}");
        assert!(a.rows.is_empty());
        assert_eq!(a.warnings.len(), 1, "{:?}", a.warnings);
    }

    #[test]
    fn header_check_reads_sizes_and_catches_k_for_another_resolution() {
        let dir = tree();
        let r = dir.path();
        rgb_png(&r.join("scan1/images/00000000.png"), 64, 48);
        rgb_png(&r.join("scan1/images/00000001.png"), 64, 48);
        let fits = cam_text(&rot(), [0.0; 3], [50.0, 50.0, 31.5, 23.5]);
        write(&r.join("scan1/cams/00000000_cam.txt"), fits.as_bytes());
        // K for a 4x smaller image (as MVSNet's training cams are).
        let quarter = cam_text(&rot(), [0.0; 3], [12.5, 12.5, 7.875, 5.875]);
        write(&r.join("scan1/cams/00000001_cam.txt"), quarter.as_bytes());
        let mut a = adapt(
            r,
            &Options {
                scenes: vec!["scan1".into()],
                split: None,
            },
        );
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        common::check_files(&mut a.rows, &mut a.problems);
        a.problems.sort();
        let msgs: Vec<String> = a.problems.iter().map(|p| p.to_string()).collect();
        assert_eq!(msgs.len(), 2, "{msgs:#?}");
        assert!(
            msgs[0].contains(
                "00000001.png: principal point (7.875, 5.875) does not fit the 64x48 image"
            ),
            "{msgs:#?}"
        );
        assert!(
            msgs[1].contains("00000010.png` is not a readable image"),
            "{msgs:#?}"
        );
        assert_eq!((a.rows[0].width, a.rows[0].height), (64, 48));
    }

    #[test]
    fn cam_structure_errors() {
        let p = Path::new("c.txt");
        let e = parse_cam_text(p, "intrinsic\n1 0 0\n").unwrap_err();
        assert_eq!(
            e[0].to_string(),
            "c.txt:1: expected `extrinsic`, found `intrinsic`"
        );
        let e = parse_cam_text(p, "extrinsic\n1 0 0 0\n0 1 0 0\n").unwrap_err();
        assert!(
            e[0].to_string().starts_with(
                "c.txt:3: the file ends inside the extrinsic matrix (after 2 of 4 rows)"
            ),
            "{}",
            e[0]
        );
        let e = parse_cam_text(p, "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\nintrinsic\n").unwrap_err();
        assert!(
            e[0].to_string()
                .starts_with("c.txt:5: the extrinsic matrix has 3 rows, 4 expected"),
            "{e:?}"
        );
        let skew = cam_text(&rot(), [0.0; 3], K).replace("2892.33 0.0", "2892.33 3.0");
        let e = parse_cam_text(p, &skew).unwrap_err();
        assert!(
            e[0].to_string().starts_with("c.txt:8: intrinsic: skew 3"),
            "{e:?}"
        );
        let mirror = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let e = parse_cam_text(p, &cam_text(&mirror, [0.0; 3], K)).unwrap_err();
        assert!(e[0].reason.contains("reflection"), "{e:?}");
        let ok = parse_cam_text(p, &cam_text(&rot(), [1.0, 2.0, 3.0], K)).unwrap();
        assert_eq!(ok.t, [1.0, 2.0, 3.0]);
        assert_eq!(ok.depth_range, vec![425.0, 2.5, 192.0, 933.8]);
        // Without the depth line it still parses.
        let short = cam_text(&rot(), [0.0; 3], K);
        let short = &short[..short.find("\n\n425").unwrap()];
        assert!(parse_cam_text(p, short).unwrap().depth_range.is_empty());
    }
}
