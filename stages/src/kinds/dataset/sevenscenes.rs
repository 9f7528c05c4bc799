//! Microsoft RGB-D 7-Scenes -> manifest rows.
//!
//! Layout (the raw release, each `seq-XX.zip` unzipped in place):
//!
//! ```text
//! root/<scene>/seq-XX/frame-NNNNNN.color.png   8-bit RGB, 640x480 (or `.color.jpg`)
//! root/<scene>/seq-XX/frame-NNNNNN.depth.png   16-bit millimetres, 65535 = no depth
//! root/<scene>/seq-XX/frame-NNNNNN.pose.txt    4x4 camera-to-world, row-major, metres
//! root/<scene>/TrainSplit.txt, TestSplit.txt   optional; lines `sequence1`, `sequence2`, ...
//! ```
//!
//! Decisions:
//! - Intrinsics: the dataset's published values fx = fy = 585, cx = 320, cy = 240 at
//!   640x480, for every frame ([`INTRINSICS`]; the `intrinsics` param overrides them). The
//!   principal point is the nominal one, taken as published: the manifest puts pixel centres
//!   at integers, where the exact image centre would be (319.5, 239.5), but half a pixel is
//!   below the accuracy of those nominal values and every published evaluation uses 320/240.
//! - Depth is used as given. In the raw release depth is NOT registered to colour (the
//!   depth and colour sensors of the Kinect are a few centimetres apart and the published
//!   intrinsics are the depth camera's); like pi3's (and DUSt3R/Spann3R's) 7-Scenes
//!   evaluation we pair each colour image with its depth map pixel for pixel and accept that
//!   small misregistration instead of reprojecting depth into the colour camera.
//! - Poses are KinectFusion camera-to-world in the Kinect's camera axes (x right, y down,
//!   z forward: OpenCV's), metres: taken over as they are, the top 3x4 of the file.
//! - Split: the `split` param when set (every row); else `TrainSplit.txt`/`TestSplit.txt`
//!   of the scene (`sequenceN` names `seq-0N`); a sequence in neither, or a scene without
//!   split files, is `test` (this adapter exists for evaluation).
//! - Scene = `<scene>/seq-XX`, frame = NNNNNN (any start, gaps allowed: the number is the
//!   frame's position), dataset `7scenes`; source = the pose file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::common::{
    self, content_lines, entries, last_line, numbers, read_text, Adapted, Entry, Mat3, Problem,
};
use crate::tables::manifest::{CamToWorld, Intrinsics, ManifestRow};

pub const DATASET: &str = "7scenes";

/// The published 7-Scenes intrinsics (pixels, 640x480).
pub const INTRINSICS: Intrinsics = Intrinsics {
    fx: 585.0,
    fy: 585.0,
    cx: 320.0,
    cy: 240.0,
};

/// Every 7-Scenes image is 640x480; used as the size when files are not checked.
pub const SIZE: (u32, u32) = (640, 480);

/// Orthonormality tolerance for pose rotations. Looser than DTU's 1e-4: the poses are
/// float32 KinectFusion output printed to 8 digits, and the check is there to catch a wrong
/// file (a scaled, transposed or garbled matrix), not to grade the tracking.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// The split of sequences no split file lists.
pub const DEFAULT_SPLIT: &str = "test";

#[derive(Debug, Clone)]
pub struct Options {
    /// Keep only these: scene folder names (`chess`) or single sequences (`chess/seq-01`).
    /// Empty: everything.
    pub scenes: Vec<String>,
    /// Every row's split (the split files are then not read).
    pub split: Option<String>,
    pub intrinsics: Intrinsics,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            scenes: Vec::new(),
            split: None,
            intrinsics: INTRINSICS,
        }
    }
}

/// `seq-01` -> 1.
fn seq_number(name: &str) -> Option<u32> {
    let d = name.strip_prefix("seq-")?;
    (!d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
        .then(|| d.parse().ok())
        .flatten()
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Color,
    Depth,
    Pose,
}

/// `frame-000012.color.png` -> ("000012", Color). Other names are not frame files.
fn frame_file(name: &str) -> Option<(&str, Kind)> {
    let rest = name.strip_prefix("frame-")?;
    let (digits, kind) = rest.split_once('.')?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let kind = match kind {
        // The raw release ships PNG; common redistributions re-encode to JPEG.
        "color.png" | "color.jpg" | "color.jpeg" => Kind::Color,
        "depth.png" => Kind::Depth,
        "pose.txt" => Kind::Pose,
        _ => return None,
    };
    Some((digits, kind))
}

/// Reads a 7-Scenes tree. Image sizes are [`SIZE`] until `common::check_files` reads them.
pub fn adapt(root: &Path, opts: &Options) -> Adapted {
    let mut out = Adapted::default();
    let mut asked = vec![false; opts.scenes.len()];
    let top = entries(root, &mut out.problems);
    for scene in top.iter().filter(|e| e.is_dir) {
        let scene_asked = opts.scenes.iter().any(|s| s == &scene.name);
        let prefix = format!("{}/", scene.name);
        let any_seq_asked = opts.scenes.iter().any(|s| s.starts_with(&prefix));
        if !opts.scenes.is_empty() && !scene_asked && !any_seq_asked {
            continue;
        }
        let inner = entries(&scene.path, &mut out.problems);
        let seqs: Vec<&Entry> = inner
            .iter()
            .filter(|e| e.is_dir && seq_number(&e.name).is_some())
            .collect();
        if seqs.is_empty() {
            // The raw download ships every sequence as `seq-XX.zip` next to the split files.
            let zips = inner
                .iter()
                .filter(|e| !e.is_dir && e.name.starts_with("seq-") && e.name.ends_with(".zip"))
                .count();
            if zips > 0 {
                out.problems.push(Problem::file(
                    &scene.path,
                    format!(
                        "holds {zips} seq-XX.zip files but no seq-XX folder: unzip them in place"
                    ),
                ));
            }
            // Other folders without sequences are not scenes (unless asked for: reported below).
            continue;
        }
        let splits = match opts.split {
            Some(_) => BTreeMap::new(),
            None => read_splits(&inner, &mut out.problems),
        };
        for seq in seqs {
            let full = format!("{}/{}", scene.name, seq.name);
            let hit: Vec<usize> = (0..opts.scenes.len())
                .filter(|&i| opts.scenes[i] == scene.name || opts.scenes[i] == full)
                .collect();
            if !opts.scenes.is_empty() && hit.is_empty() {
                continue;
            }
            for i in hit {
                asked[i] = true;
            }
            let n = seq_number(&seq.name).unwrap_or_default();
            let split = match (&opts.split, splits.get(&n)) {
                (Some(s), _) => s.clone(),
                (None, Some(s)) => s.to_string(),
                (None, None) => {
                    if !splits.is_empty() {
                        out.warnings.push(format!(
                            "`{full}` is in neither TrainSplit.txt nor TestSplit.txt: split `{DEFAULT_SPLIT}`"
                        ));
                    }
                    DEFAULT_SPLIT.to_string()
                }
            };
            adapt_sequence(&full, &seq.path, &split, &opts.intrinsics, &mut out);
        }
    }
    for (s, hit) in opts.scenes.iter().zip(asked) {
        if !hit {
            out.problems.push(Problem::file(
                root,
                format!("scene `{s}` (param `scenes`) is not there, or holds no seq-XX folder"),
            ));
        }
    }
    out.sort();
    out
}

/// Sequence number -> split, from the scene's `TrainSplit.txt` and `TestSplit.txt` (file
/// names matched case-insensitively: copies of the dataset differ).
fn read_splits(inner: &[Entry], problems: &mut Vec<Problem>) -> BTreeMap<u32, &'static str> {
    let mut map: BTreeMap<u32, (&'static str, PathBuf, u64)> = BTreeMap::new();
    for (file, split) in [("trainsplit.txt", "train"), ("testsplit.txt", "test")] {
        let Some(e) = inner
            .iter()
            .find(|e| !e.is_dir && e.name.to_ascii_lowercase() == file)
        else {
            continue;
        };
        let text = match read_text(&e.path) {
            Ok(t) => t,
            Err(p) => {
                problems.push(p);
                continue;
            }
        };
        for (line, l) in content_lines(&text) {
            let n = l
                .to_ascii_lowercase()
                .strip_prefix("sequence")
                .filter(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
                .and_then(|d| d.parse::<u32>().ok());
            let Some(n) = n else {
                problems.push(Problem::at(
                    &e.path,
                    line,
                    format!("expected `sequenceN` (N = the seq-XX number), found `{l}`"),
                ));
                continue;
            };
            match map.get(&n) {
                Some((other, p, l0)) if *other != split => problems.push(Problem::at(
                    &e.path,
                    line,
                    format!(
                        "sequence {n} is also listed as `{other}` at {}:{l0}",
                        p.display()
                    ),
                )),
                Some(_) => {} // listed twice in one file: harmless
                None => {
                    map.insert(n, (split, e.path.clone(), line));
                }
            }
        }
    }
    map.into_iter().map(|(n, (s, _, _))| (n, s)).collect()
}

#[derive(Default)]
struct Slots {
    stem: String,
    color: Option<PathBuf>,
    depth: Option<PathBuf>,
    pose: Option<PathBuf>,
}

fn adapt_sequence(scene: &str, dir: &Path, split: &str, k: &Intrinsics, out: &mut Adapted) {
    let files = entries(dir, &mut out.problems);
    let frames = frame_slots(&files, &mut out.problems);
    if frames.is_empty() {
        out.problems.push(Problem::file(
            dir,
            "holds no frame-NNNNNN.color.png (or .color.jpg) / .depth.png / .pose.txt files",
        ));
        return;
    }
    for (n, s) in frames {
        let Some((color, depth, pose)) = complete_frame(dir, &s, &mut out.problems) else {
            continue;
        };
        out.rows.push(ManifestRow {
            image: color.display().to_string(),
            scene: scene.to_string(),
            dataset: DATASET.to_string(),
            split: split.to_string(),
            frame: n,
            width: SIZE.0,
            height: SIZE.1,
            intrinsics: Some(*k),
            depth: Some(depth.display().to_string()),
            pose: Some(pose),
            stride: 1,
            source: s
                .pose
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            line: 1,
        });
    }
}

/// A sequence folder's frame files by frame number; a file that would claim a frame or a slot
/// twice is a problem.
fn frame_slots(files: &[Entry], problems: &mut Vec<Problem>) -> BTreeMap<u32, Slots> {
    let mut frames: BTreeMap<u32, Slots> = BTreeMap::new();
    for f in files.iter().filter(|e| !e.is_dir) {
        let Some((digits, kind)) = frame_file(&f.name) else {
            continue;
        };
        let Ok(n) = digits.parse::<u32>() else {
            problems.push(Problem::file(&f.path, "frame number does not fit 32 bits"));
            continue;
        };
        let stem = format!("frame-{digits}");
        let s = frames.entry(n).or_insert_with(|| Slots {
            stem: stem.clone(),
            ..Default::default()
        });
        if s.stem != stem {
            // `frame-12` next to `frame-000012`: two files would claim one frame.
            problems.push(Problem::file(
                &f.path,
                format!("frame {n} is also named `{}`", s.stem),
            ));
            continue;
        }
        let slot = match kind {
            Kind::Color => &mut s.color,
            Kind::Depth => &mut s.depth,
            Kind::Pose => &mut s.pose,
        };
        if let Some(prev) = slot.as_ref() {
            // `frame-000012.color.png` beside `frame-000012.color.jpg`: which is the frame?
            problems.push(Problem::file(
                &f.path,
                format!(
                    "frame {n} also has `{}`: keep one of the two",
                    prev.file_name()
                        .map(|x| x.to_string_lossy().into_owned())
                        .unwrap_or_default()
                ),
            ));
            continue;
        }
        *slot = Some(f.path.clone());
    }
    frames
}

/// A frame's image, depth map and parsed pose, or `None` (with its problems) when one is
/// missing or the pose is bad.
fn complete_frame(
    dir: &Path,
    s: &Slots,
    problems: &mut Vec<Problem>,
) -> Option<(PathBuf, PathBuf, CamToWorld)> {
    let missing = |what: &str, ext: &str| {
        Problem::file(
            &dir.join(format!("{}.{ext}", s.stem)),
            format!("missing {what}"),
        )
    };
    let mut ok = true;
    if s.color.is_none() {
        problems.push(missing("image (.color.png or .color.jpg)", "color.png"));
        ok = false;
    }
    if s.depth.is_none() {
        problems.push(missing("depth map", "depth.png"));
        ok = false;
    }
    let pose = match &s.pose {
        None => {
            problems.push(missing("pose", "pose.txt"));
            None
        }
        Some(p) => match parse_pose(p) {
            Ok(m) => Some(m),
            Err(e) => {
                problems.extend(e);
                None
            }
        },
    };
    let (Some(color), Some(depth), Some(pose), true) = (s.color.clone(), s.depth.clone(), pose, ok)
    else {
        return None;
    };
    Some((color, depth, pose))
}

/// A `frame-NNNNNN.pose.txt`: 4 rows of 4 numbers, camera-to-world; every problem is named
/// with its line.
pub fn parse_pose(path: &Path) -> Result<CamToWorld, Vec<Problem>> {
    let text = read_text(path).map_err(|p| vec![p])?;
    parse_pose_text(path, &text)
}

pub fn parse_pose_text(path: &Path, text: &str) -> Result<CamToWorld, Vec<Problem>> {
    let lines = content_lines(text);
    let mut problems = Vec::new();
    let mut m: Vec<Vec<f64>> = Vec::with_capacity(4);
    for (i, &(line, l)) in lines.iter().enumerate() {
        if i == 4 {
            problems.push(Problem::at(
                path,
                line,
                "more than 4 rows (a 4x4 camera-to-world matrix is expected)",
            ));
            break;
        }
        match numbers(l) {
            Ok(v) if v.len() == 4 => m.push(v),
            Ok(v) => problems.push(Problem::at(
                path,
                line,
                format!("expected 4 numbers in row {}, found {}", i + 1, v.len()),
            )),
            Err(e) => problems.push(Problem::at(path, line, e.to_string())),
        }
    }
    if lines.len() < 4 {
        problems.push(Problem::at(
            path,
            last_line(text),
            format!(
                "expected 4 rows of 4 numbers (a 4x4 camera-to-world matrix), found {} rows",
                lines.len()
            ),
        ));
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    if let Some(e) = common::bottom_row_problem(&m[3]) {
        problems.push(Problem::at(path, lines[3].0, e));
    }
    let r: Mat3 = [
        [m[0][0], m[0][1], m[0][2]],
        [m[1][0], m[1][1], m[1][2]],
        [m[2][0], m[2][1], m[2][2]],
    ];
    if let Some(e) = common::rotation_problem(&r, ROTATION_TOLERANCE) {
        problems.push(Problem::at(path, lines[0].0, e));
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    Ok(common::pose(&r, &[m[0][3], m[1][3], m[2][3]]))
}

#[cfg(test)]
mod tests {
    use super::super::common::testutil::{depth_png, rgb_png, write};
    use super::*;

    /// A pose: rotation of `deg` degrees about y, translation (x, 0, 1).
    fn pose_text(deg: f64, x: f64) -> String {
        let (s, c) = deg.to_radians().sin_cos();
        format!(
            "{c:.9e}\t0\t{s:.9e}\t{x}\n0\t1\t0\t0\n{:.9e}\t0\t{c:.9e}\t1\n0\t0\t0\t1\n",
            -s
        )
    }

    fn frame(dir: &Path, n: u32, x: f64) {
        rgb_png(&dir.join(format!("frame-{n:06}.color.png")), 8, 6);
        depth_png(&dir.join(format!("frame-{n:06}.depth.png")), 8, 6, 1234);
        write(
            &dir.join(format!("frame-{n:06}.pose.txt")),
            pose_text(10.0 * n as f64, x).as_bytes(),
        );
    }

    /// chess (seq-01 train, seq-02 test), fire (no split files), a non-scene folder.
    fn tree() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        let r = dir.path();
        for n in [2, 0, 1] {
            frame(&r.join("chess/seq-01"), n, n as f64);
        }
        frame(&r.join("chess/seq-02"), 0, 5.0);
        write(&r.join("chess/TrainSplit.txt"), b"sequence1\r\n");
        write(&r.join("chess/TestSplit.txt"), b"sequence2\n\n");
        frame(&r.join("fire/seq-03"), 7, 0.0);
        write(&r.join("fire/seq-03/Thumbs.db"), b"x");
        write(&r.join("notes/readme.txt"), b"not a scene");
        dir
    }

    #[test]
    fn rows_in_order_with_splits_intrinsics_and_poses() {
        let dir = tree();
        let mut a = adapt(dir.path(), &Options::default());
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        assert!(a.warnings.is_empty(), "{:?}", a.warnings);
        let got: Vec<(&str, &str, u32)> = a
            .rows
            .iter()
            .map(|r| (r.scene.as_str(), r.split.as_str(), r.frame))
            .collect();
        assert_eq!(
            got,
            vec![
                ("chess/seq-01", "train", 0),
                ("chess/seq-01", "train", 1),
                ("chess/seq-01", "train", 2),
                ("chess/seq-02", "test", 0),
                ("fire/seq-03", "test", 7),
            ]
        );
        let r = &a.rows[2];
        assert_eq!(r.dataset, "7scenes");
        assert_eq!(r.intrinsics, Some(INTRINSICS));
        assert_eq!((r.width, r.height), (640, 480));
        assert!(
            r.image.ends_with("chess/seq-01/frame-000002.color.png"),
            "{}",
            r.image
        );
        assert!(r
            .depth
            .as_deref()
            .unwrap()
            .ends_with("chess/seq-01/frame-000002.depth.png"));
        assert!(r.source.ends_with("frame-000002.pose.txt"));
        // Camera-to-world taken over as written: 20 degrees about y, t = (2, 0, 1).
        let p = r.pose.unwrap().to_row();
        let (s, c) = 20f64.to_radians().sin_cos();
        let want = [c, 0.0, s, 2.0, 0.0, 1.0, 0.0, 0.0, -s, 0.0, c, 1.0];
        assert!(
            p.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9),
            "{p:?}"
        );
        // Header check fills the real size and checks the depth map's size.
        common::check_files(&mut a.rows, &mut a.problems);
        assert_eq!((a.rows[0].width, a.rows[0].height), (8, 6));
        // ... and 585/320/240 do not fit an 8x6 image: that is reported, per image.
        assert_eq!(a.problems.len(), 5);
        assert!(
            a.problems[0].reason.contains("principal point (320, 240)"),
            "{}",
            a.problems[0]
        );
    }

    #[test]
    fn options_restrict_override_and_report_unknown_scenes() {
        let dir = tree();
        let k = Intrinsics {
            fx: 5.0,
            fy: 5.0,
            cx: 4.0,
            cy: 3.0,
        };
        let opts = Options {
            scenes: vec!["chess/seq-02".into(), "fire".into(), "office".into()],
            split: Some("val".into()),
            intrinsics: k,
        };
        let mut a = adapt(dir.path(), &opts);
        let got: Vec<(&str, &str)> = a
            .rows
            .iter()
            .map(|r| (r.scene.as_str(), r.split.as_str()))
            .collect();
        assert_eq!(got, vec![("chess/seq-02", "val"), ("fire/seq-03", "val")]);
        assert_eq!(a.problems.len(), 1);
        assert!(
            a.problems[0]
                .to_string()
                .contains("scene `office` (param `scenes`) is not there"),
            "{}",
            a.problems[0]
        );
        common::check_files(&mut a.rows, &mut a.problems);
        assert_eq!(
            a.problems.len(),
            1,
            "overridden intrinsics fit the 8x6 images"
        );
        assert_eq!(a.rows[0].intrinsics, Some(k));
    }

    #[test]
    fn malformed_pose_missing_depth_and_bad_split_are_all_reported() {
        let dir = tree();
        let r = dir.path();
        let seq = r.join("chess/seq-01");
        write(
            &seq.join("frame-000001.pose.txt"),
            b"1 0 0 0\n0 1 zero 0\n\n0 0 1 0\n0 0 0 1\n",
        );
        std::fs::remove_file(seq.join("frame-000002.depth.png")).unwrap();
        write(
            &seq.join("frame-000000.pose.txt"),
            b"1 0 0 0\n0 1 0 0\n0 0 1 0\n",
        );
        write(
            &r.join("chess/TestSplit.txt"),
            b"sequence2\nseq3\nsequence1\n",
        );
        write(&r.join("fire/seq-03/frame-000008.color.png"), b"");
        let a = adapt(r, &Options::default());
        let msgs: Vec<String> = a.problems.iter().map(|p| p.to_string()).collect();
        let has = |s: &str| msgs.iter().any(|m| m.contains(s));
        let p = |f: &str| seq.join(f).display().to_string();
        assert!(
            has(&format!(
                "{}:2: `zero` is not a number",
                p("frame-000001.pose.txt")
            )),
            "{msgs:#?}"
        );
        assert!(
            has(&format!(
                "{}:3: expected 4 rows of 4 numbers",
                p("frame-000000.pose.txt")
            )),
            "{msgs:#?}"
        );
        assert!(
            has(&format!(
                "{}: missing depth map",
                p("frame-000002.depth.png")
            )),
            "{msgs:#?}"
        );
        assert!(has("TestSplit.txt:2: expected `sequenceN`"), "{msgs:#?}");
        assert!(
            has("TestSplit.txt:3: sequence 1 is also listed as `train`"),
            "{msgs:#?}"
        );
        assert!(
            has("fire/seq-03/frame-000008.depth.png: missing depth map"),
            "{msgs:#?}"
        );
        assert!(
            has("fire/seq-03/frame-000008.pose.txt: missing pose"),
            "{msgs:#?}"
        );
        assert_eq!(msgs.len(), 7, "{msgs:#?}");
        // Only frames without a problem become rows (the stage fails on any problem anyway).
        assert_eq!(
            a.rows.iter().filter(|r| r.scene == "chess/seq-01").count(),
            0
        );
        assert_eq!(a.rows.len(), 2);
    }

    #[test]
    fn pose_checks() {
        let p = Path::new("p.txt");
        let e = parse_pose_text(p, "1 0 0 0\n0 1 0 0\n0 0 2 0\n0 0 0 1\n").unwrap_err();
        assert!(
            e[0].to_string()
                .starts_with("p.txt:1: the rotation is not orthonormal"),
            "{}",
            e[0]
        );
        let e = parse_pose_text(p, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n").unwrap_err();
        assert!(
            e[0].to_string()
                .starts_with("p.txt:4: the last row must be `0 0 0 1`"),
            "{}",
            e[0]
        );
        let e = parse_pose_text(p, "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n0 0 0 1\n").unwrap_err();
        assert_eq!(e.len(), 2);
        assert!(e[0]
            .to_string()
            .contains("p.txt:2: expected 4 numbers in row 2, found 3"));
        assert!(e[1].to_string().contains("p.txt:5: more than 4 rows"));
        let ok = parse_pose_text(p, &pose_text(30.0, -1.5)).unwrap().to_row();
        assert_eq!(ok[3], -1.5);
    }

    /// The redistribution's layout (`../shared/data/7scenes/redkitchen`): JPEG colour, a test
    /// sequence numbered from 500, and here a gap.
    #[test]
    fn jpeg_frames_numbered_from_any_start_with_gaps() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("redkitchen/seq-02");
        for n in [500u32, 501, 503] {
            frame(&seq, n, n as f64);
            let png = seq.join(format!("frame-{n:06}.color.png"));
            std::fs::rename(&png, seq.join(format!("frame-{n:06}.color.jpg"))).unwrap();
        }
        write(&dir.path().join("redkitchen/TestSplit.txt"), b"sequence2\n");
        let a = adapt(dir.path(), &Options::default());
        assert!(a.problems.is_empty(), "{:?}", a.problems);
        let got: Vec<(u32, &str)> = a.rows.iter().map(|r| (r.frame, r.split.as_str())).collect();
        assert_eq!(got, vec![(500, "test"), (501, "test"), (503, "test")]);
        assert!(
            a.rows[2]
                .image
                .ends_with("redkitchen/seq-02/frame-000503.color.jpg"),
            "{}",
            a.rows[2].image
        );
        // Both encodings of one frame: which is it? Named, not guessed.
        rgb_png(&seq.join("frame-000501.color.png"), 8, 6);
        let a = adapt(dir.path(), &Options::default());
        assert_eq!(a.problems.len(), 1, "{:?}", a.problems);
        let m = a.problems[0].to_string();
        assert!(
            m.contains("frame 501 also has `frame-000501.color.jpg`")
                || m.contains("frame 501 also has `frame-000501.color.png`"),
            "{m}"
        );
    }

    #[test]
    fn zipped_sequences_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        write(&dir.path().join("heads/seq-01.zip"), b"PK");
        let a = adapt(dir.path(), &Options::default());
        assert_eq!(a.problems.len(), 1);
        assert!(
            a.problems[0].reason.contains("unzip them"),
            "{}",
            a.problems[0]
        );
    }
}
