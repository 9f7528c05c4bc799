//! What the dataset adapters share: problems named `path:LINE: reason`, sorted folder
//! listings, number parsing with line numbers, rigid-transform maths, the header check of
//! images, and the folder-listing fingerprint.
//!
//! Everything here is pure std + `crate::tables::manifest` + `crate::io::image::image_size`, so the
//! adapters can be tested without the engine.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use crate::tables::manifest::{Intrinsics, ManifestRow};
pub use crate::tables::poses::{
    bottom_row_problem, det3, invert_rigid, nearest_rotation, orthonormal_error, pose,
    rotation_problem, Mat3, ROTATION_TOLERANCE,
};

/// One thing wrong with the dataset folder: a file (and line, when the problem is inside a
/// text file) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Problem {
    pub path: String,
    /// 1-based; `None` when the problem is the file as a whole (missing, unreadable).
    pub line: Option<u64>,
    pub reason: String,
}

impl Problem {
    pub fn at(path: &Path, line: u64, reason: impl Into<String>) -> Problem {
        Problem {
            path: path.display().to_string(),
            line: Some(line),
            reason: reason.into(),
        }
    }
    pub fn file(path: &Path, reason: impl Into<String>) -> Problem {
        Problem {
            path: path.display().to_string(),
            line: None,
            reason: reason.into(),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(l) => write!(f, "{}:{l}: {}", self.path, self.reason),
            None => write!(f, "{}: {}", self.path, self.reason),
        }
    }
}

/// Units of a ground-truth cloud, as the `gt_clouds` table writes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Units {
    Metres,
    Millimetres,
}

impl Units {
    pub fn as_str(self) -> &'static str {
        match self {
            Units::Metres => "m",
            Units::Millimetres => "mm",
        }
    }
}

/// A scene's ground-truth point cloud (one row of `gt_clouds`).
#[derive(Debug, Clone, PartialEq)]
pub struct GtCloud {
    pub dataset: String,
    pub scene: String,
    /// Absolute path of the cloud (e.g. a PLY).
    pub cloud: String,
    pub units: Units,
}

/// A frame's foreground mask (one row of `masks`).
#[derive(Debug, Clone, PartialEq)]
pub struct Mask {
    pub dataset: String,
    pub scene: String,
    pub frame: u32,
    pub mask: String,
}

/// What an adapter found: rows for the tables, and every problem (the stage fails when there
/// is any). Warnings are things that are odd but do not make a row wrong.
#[derive(Debug, Default)]
pub struct Adapted {
    pub rows: Vec<ManifestRow>,
    pub clouds: Vec<GtCloud>,
    pub masks: Vec<Mask>,
    pub problems: Vec<Problem>,
    pub warnings: Vec<String>,
}

impl Adapted {
    /// Puts everything in the order the manifest promises (dataset, scene, frame; plain
    /// string order, as `manifest::scenes` and `ingest` sort) so output does not depend on
    /// the file system's listing order.
    pub fn sort(&mut self) {
        self.rows
            .sort_by(|a, b| (&a.dataset, &a.scene, a.frame).cmp(&(&b.dataset, &b.scene, b.frame)));
        self.clouds
            .sort_by(|a, b| (&a.dataset, &a.scene).cmp(&(&b.dataset, &b.scene)));
        self.masks
            .sort_by(|a, b| (&a.dataset, &a.scene, a.frame).cmp(&(&b.dataset, &b.scene, b.frame)));
        self.problems.sort();
        self.problems.dedup();
    }
}

/// A folder entry.
#[derive(Debug, Clone)]
pub struct Entry {
    pub name: String,
    pub path: PathBuf,
    /// After following symlinks (datasets are often linked in from elsewhere).
    pub is_dir: bool,
}

/// The entries of `dir` sorted by name; hidden names (`.DS_Store`, `._x`) are skipped. An
/// unreadable folder or a name that is not UTF-8 (the manifest stores paths as UTF-8) is a
/// problem.
pub fn entries(dir: &Path, problems: &mut Vec<Problem>) -> Vec<Entry> {
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) => {
            problems.push(Problem::file(dir, format!("cannot list the folder ({e})")));
            return Vec::new();
        }
    };
    let mut out = Vec::new();
    for e in rd {
        let e = match e {
            Ok(e) => e,
            Err(err) => {
                problems.push(Problem::file(
                    dir,
                    format!("cannot list the folder ({err})"),
                ));
                continue;
            }
        };
        let path = e.path();
        let Some(name) = e.file_name().to_str().map(str::to_string) else {
            problems.push(Problem::file(&path, "the name is not UTF-8"));
            continue;
        };
        if name.starts_with('.') {
            continue;
        }
        let is_dir = std::fs::metadata(&path)
            .map(|m| m.is_dir())
            .unwrap_or(false);
        out.push(Entry { name, path, is_dir });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    out
}

/// Reads a text file; a missing, unreadable or non-UTF-8 file is a problem.
pub fn read_text(path: &Path) -> Result<String, Problem> {
    let bytes = std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Problem::file(path, "does not exist")
        } else {
            Problem::file(path, format!("cannot read it ({e})"))
        }
    })?;
    String::from_utf8(bytes).map_err(|e| {
        // Report the line of the first bad byte, like every other problem inside a file.
        let line = e.as_bytes()[..e.utf8_error().valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64
            + 1;
        Problem::at(path, line, "not UTF-8 text")
    })
}

/// Why a line's token is not a number [`numbers`] takes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NumberError {
    #[error("`{0}` is not finite")]
    NotFinite(String),
    #[error("`{0}` is not a number")]
    NotANumber(String),
}

/// The numbers on one line, or the reason they are not numbers. NaN and infinities are
/// refused: no field of either format may hold them.
pub fn numbers(line: &str) -> Result<Vec<f64>, NumberError> {
    line.split_whitespace()
        .map(|t| match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(NumberError::NotFinite(t.to_string())),
            Err(_) => Err(NumberError::NotANumber(t.to_string())),
        })
        .collect()
}

/// Non-empty lines with their 1-based numbers (CR of CRLF files stripped by `trim`).
pub fn content_lines(text: &str) -> Vec<(u64, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i as u64 + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect()
}

/// The number of the last line (where "the file ends early" is reported).
pub fn last_line(text: &str) -> u64 {
    text.lines().count().max(1) as u64
}

/// Why the principal point does not fit a `w` x `h` image, if it does not: outside the
/// image, or more than a quarter of the image from its centre. That is how intrinsics
/// written for another resolution show (MVSNet's *training* cams are for a 4x smaller
/// image than their images, a resized copy of a dataset keeps the original K); every
/// metric would be silently wrong, so it is an error.
pub fn principal_point_problem(k: &Intrinsics, w: u32, h: u32) -> Option<String> {
    let (wf, hf) = (w as f64, h as f64);
    let inside = k.cx >= 0.0 && k.cx <= wf && k.cy >= 0.0 && k.cy <= hf;
    let central = (k.cx - wf / 2.0).abs() <= wf / 4.0 && (k.cy - hf / 2.0).abs() <= hf / 4.0;
    if inside && central {
        return None;
    }
    let hint = if k.cx > 0.0 && k.cy > 0.0 {
        format!(
            "; they look like intrinsics for a {:.0}x{:.0} image",
            2.0 * k.cx,
            2.0 * k.cy
        )
    } else {
        String::new()
    };
    Some(format!(
        "principal point ({}, {}) does not fit the {w}x{h} image{hint} (rescale K for the image's size)",
        k.cx, k.cy
    ))
}

/// Reads every image header (and that of PNG depth maps) in parallel: fills `width` and
/// `height` from the image, and reports unreadable images, depth maps of another size and
/// intrinsics that do not fit the image.
pub fn check_files(rows: &mut [ManifestRow], problems: &mut Vec<Problem>) {
    use rayon::prelude::*;
    let found: Vec<Vec<Problem>> = rows
        .par_iter_mut()
        .map(|r| {
            let mut out = Vec::new();
            match crate::io::image::image_size(&r.image) {
                Ok((w, h)) => {
                    r.width = w;
                    r.height = h;
                }
                Err(e) => {
                    out.push(Problem::file(Path::new(&r.image), e.to_string()));
                    return out;
                }
            }
            if let Some(d) = r
                .depth
                .as_deref()
                .filter(|d| d.to_ascii_lowercase().ends_with(".png"))
            {
                match crate::io::image::image_size(d) {
                    Ok((w, h)) if (w, h) != (r.width, r.height) => out.push(Problem::file(
                        Path::new(d),
                        format!(
                            "depth map is {w}x{h} but its image is {}x{}",
                            r.width, r.height
                        ),
                    )),
                    Ok(_) => {}
                    Err(e) => out.push(Problem::file(Path::new(d), e.to_string())),
                }
            }
            if let Some(k) = &r.intrinsics {
                if let Some(m) = principal_point_problem(k, r.width, r.height) {
                    out.push(Problem::file(Path::new(&r.image), m));
                }
            }
            out
        })
        .collect();
    problems.extend(found.into_iter().flatten());
}

/// The listing (relative path and size of every file, contents not read) of `base`, or of
/// only `base/<u>` for each `u` in `under` when it is not empty, hashed. Part of the
/// `dataset` stage's fingerprint, so that adding, removing or rewriting (to another size) a
/// frame reruns the stage, without hashing gigabytes of images on every `status`. Hidden
/// files are left out (the adapters ignore them too); symlinks are followed, to a depth
/// of 16 folders, which also stops link cycles.
pub fn listing_fingerprint(base: &Path, under: &[String]) -> serde_json::Value {
    let mut files: BTreeMap<String, u64> = BTreeMap::new();
    let mut errors: Vec<String> = Vec::new();
    fn walk(
        dir: &Path,
        rel: &str,
        depth: usize,
        files: &mut BTreeMap<String, u64>,
        errors: &mut Vec<String>,
    ) {
        if depth > 16 {
            errors.push(format!(
                "`{rel}`: folders nested deeper than 16 (a symlink cycle?)"
            ));
            return;
        }
        let rd = match std::fs::read_dir(dir) {
            Ok(rd) => rd,
            Err(e) => {
                errors.push(format!("`{}`: {e}", dir.display()));
                return;
            }
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') {
                continue;
            }
            let r = if rel.is_empty() {
                name
            } else {
                format!("{rel}/{name}")
            };
            match std::fs::metadata(e.path()) {
                Ok(m) if m.is_dir() => walk(&e.path(), &r, depth + 1, files, errors),
                Ok(m) => {
                    files.insert(r, m.len());
                }
                // A dangling symlink: its name still counts (it is in the listing).
                Err(_) => {
                    files.insert(r, u64::MAX);
                }
            }
        }
    }
    if under.is_empty() {
        walk(base, "", 0, &mut files, &mut errors);
    } else {
        let mut seen: Vec<&str> = Vec::new();
        for u in under {
            let u = u.trim_matches('/');
            if seen.contains(&u) {
                continue;
            }
            seen.push(u);
            let p = base.join(u);
            match std::fs::metadata(&p) {
                Ok(m) if m.is_dir() => walk(&p, u, 0, &mut files, &mut errors),
                Ok(m) => {
                    files.insert(u.to_string(), m.len());
                }
                Err(_) => errors.push(format!("`{u}` is missing")),
            }
        }
    }
    let mut h = blake3::Hasher::new();
    let mut bytes: u64 = 0;
    for (name, size) in &files {
        h.update(name.as_bytes());
        h.update(&[0]);
        h.update(&size.to_le_bytes());
        bytes = bytes.saturating_add(if *size == u64::MAX { 0 } else { *size });
    }
    errors.sort();
    for e in &errors {
        h.update(e.as_bytes());
    }
    serde_json::json!({
        "root": base.display().to_string(),
        "files": files.len(),
        "bytes": bytes,
        "listing": h.finalize().to_hex().to_string(),
        "errors": errors.len(),
    })
}

#[cfg(test)]
pub mod testutil {
    //! Fabricated dataset trees for the adapters' tests.
    use std::path::Path;

    /// A `w` x `h` 8-bit RGB PNG (content irrelevant: only headers are read).
    pub fn rgb_png(path: &Path, w: u32, h: u32) {
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, w, h);
            e.set_color(png::ColorType::Rgb);
            e.set_depth(png::BitDepth::Eight);
            let mut wr = e.write_header().unwrap();
            wr.write_image_data(&vec![128u8; (w * h * 3) as usize])
                .unwrap();
        }
        write(path, &out);
    }

    /// A `w` x `h` 16-bit grey PNG of `mm` millimetres everywhere (7-Scenes' depth format).
    pub fn depth_png(path: &Path, w: u32, h: u32, mm: u16) {
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, w, h);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            let mut wr = e.write_header().unwrap();
            let px: Vec<u8> = (0..w * h).flat_map(|_| mm.to_be_bytes()).collect();
            wr.write_image_data(&px).unwrap();
        }
        write(path, &out);
    }

    pub fn write(path: &Path, bytes: &[u8]) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, bytes).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_inverse_round_trips() {
        // Rotation of 90 degrees about z, then a translation.
        let r = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let t = [1.0, 2.0, 3.0];
        let inv = invert_rigid(&r, &t);
        let ri: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| inv.rotation[(i, j)]));
        let ti = inv.translation.into();
        let back = invert_rigid(&ri, &ti);
        assert_eq!(back, pose(&r, &t));
        assert_eq!(rotation_problem(&r, 1e-12), None);
        let mirror = [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(rotation_problem(&mirror, 1e-4)
            .unwrap()
            .contains("reflection"));
        let scaled = [[1.001, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(rotation_problem(&scaled, 1e-4)
            .unwrap()
            .contains("not orthonormal"));
        assert!(rotation_problem(&[[f64::NAN; 3]; 3], 1e-4).is_some());
    }

    #[test]
    fn numbers_and_lines() {
        assert_eq!(numbers(" 1 -2.5e-1\t3 ").unwrap(), vec![1.0, -0.25, 3.0]);
        assert!(numbers("1 x")
            .unwrap_err()
            .to_string()
            .contains("`x` is not a number"));
        assert!(numbers("inf")
            .unwrap_err()
            .to_string()
            .contains("not finite"));
        assert_eq!(content_lines("a\r\n\n b \n"), vec![(1, "a"), (3, "b")]);
        assert_eq!(
            format!("{}", Problem::at(Path::new("/x/p.txt"), 3, "bad")),
            "/x/p.txt:3: bad"
        );
        assert_eq!(
            format!("{}", Problem::file(Path::new("/x/p.png"), "missing")),
            "/x/p.png: missing"
        );
    }

    #[test]
    fn principal_point_check() {
        let k = Intrinsics {
            fx: 2892.0,
            fy: 2883.0,
            cx: 823.2,
            cy: 619.1,
        };
        assert_eq!(principal_point_problem(&k, 1600, 1200), None);
        let small = Intrinsics {
            fx: 361.5,
            fy: 360.4,
            cx: 82.9,
            cy: 66.0,
        };
        let m = principal_point_problem(&small, 640, 512).unwrap();
        assert!(m.contains("166x132"), "{m}");
    }

    #[test]
    fn listing_changes_with_files_not_with_contents_of_same_size() {
        let dir = tempfile::tempdir().unwrap();
        let base = dir.path();
        testutil::write(&base.join("a/x.txt"), b"12");
        testutil::write(&base.join("b/y.txt"), b"1");
        let f0 = listing_fingerprint(base, &[]);
        testutil::write(&base.join("a/x.txt"), b"34");
        assert_eq!(listing_fingerprint(base, &[]), f0, "same names and sizes");
        testutil::write(&base.join("a/.DS_Store"), b"junk");
        assert_eq!(
            listing_fingerprint(base, &[]),
            f0,
            "hidden files do not count"
        );
        let only_a = listing_fingerprint(base, &["a".into()]);
        testutil::write(&base.join("b/z.txt"), b"1");
        assert_ne!(listing_fingerprint(base, &[]), f0, "a new file");
        assert_eq!(
            listing_fingerprint(base, &["a".into()]),
            only_a,
            "outside the scenes asked for"
        );
        testutil::write(&base.join("a/x.txt"), b"345");
        assert_ne!(
            listing_fingerprint(base, &["a".into()]),
            only_a,
            "another size"
        );
        assert_eq!(listing_fingerprint(base, &[])["files"], 3);
    }
}
