//! `ott3r init FOLDER -o DIR`: the first recipe of a domain, from a folder of images or
//! videos. It writes `DIR/<name>.csv` (the manifest: one row per image, one per video) and
//! `DIR/<name>.yaml` (a commented recipe reading it: labels -> cache -> student -> held-out
//! report) that `ott3r run` accepts as it is.
//!
//! Scenes: every video is one (`walk.mp4` is scene `walk`; `site/walk.mp4` is `site_walk`), and
//! every folder holding images directly is one, named by its path below FOLDER (FOLDER's own
//! images: FOLDER's name). The teacher is `ground_truth` when every image has a depth map, a
//! camera-to-world pose and the folder's intrinsics beside it (see [`truth_of`]), else `pi3`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use pipeline::error::{Error, Result};

use crate::infer::natural_cmp;
use crate::io::video::{is_video, VIDEO_EXTENSIONS};

const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg"];

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum InitTeacher {
    /// `ground-truth` when every image has depth, pose and intrinsics, else `pi3`.
    Auto,
    Pi3,
    GroundTruth,
}

#[derive(Args, Debug, Clone)]
pub struct InitArgs {
    /// A folder of videos (`.mp4`, `.mov`, `.mkv`, `.webm`: one scene each) and / or of
    /// sub-folders of images (`.png`, `.jpg`, `.jpeg`: one scene each).
    pub folder: PathBuf,
    /// Where the recipe and its manifest go (created).
    #[arg(long, short)]
    pub out: PathBuf,
    /// The domain's name: the files' names and the recipe's. Default: FOLDER's name.
    #[arg(long)]
    pub name: Option<String>,
    /// The teacher the labels come from.
    #[arg(long, value_enum, default_value = "auto")]
    pub teacher: InitTeacher,
    /// pi3's released `model.safetensors` (nothing is downloaded: see
    /// `docs/howto/pi3-weights.md`). Without it the recipe names a placeholder to fill in.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// pi3: a model config JSON, for weights that are not the released pi3's sizes.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Videos: keep every k-th frame. Default 10 (as pi3's example).
    #[arg(long)]
    pub every: Option<u32>,
    /// Videos: keep this many frames per second instead of --every.
    #[arg(long, conflicts_with = "every")]
    pub fps: Option<f64>,
    /// The student preset: `tiny` (a quick try on a CPU), `ott3r_small` or `ott3r_base` (the
    /// paper's 102M student).
    #[arg(long, default_value = "ott3r_small")]
    pub student: String,
    /// Training steps.
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Views per sample.
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// `WxH` in multiples of 14 that labels and student use. Default: 518 pixels on the longer
    /// side, the other from the first image's or video's aspect.
    #[arg(long)]
    pub resolution: Option<String>,
    /// Replace the files of an earlier `init` of the same name in DIR.
    #[arg(long)]
    pub force: bool,
}

/// What one scene is made of.
#[derive(Debug)]
enum SceneSource {
    Video(PathBuf),
    Images(Vec<PathBuf>),
}

/// Ground truth of one image: metric depth, camera-to-world pose (12 or 16 numbers), and the
/// folder's intrinsics (`fx fy cx cy`).
#[derive(Debug, Clone)]
struct Truth {
    depth: PathBuf,
    pose: String,
    intrinsics: [f64; 4],
}

fn usage(m: String) -> Error {
    Error::Usage(m)
}

fn ext_of(p: &Path) -> String {
    p.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default()
}

/// An image the scan takes: not a depth map (`*.depth.png`, files under `depth/`).
fn is_scene_image(p: &Path) -> bool {
    let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
    IMAGE_EXTENSIONS.contains(&ext_of(p).as_str())
        && !name.contains(".depth.")
        && p.parent().and_then(|d| d.file_name()) != Some(std::ffi::OsStr::new("depth"))
}

/// The scene name for a path below the root: `/` -> `_`, other odd characters -> `-`.
fn scene_name(rel: &Path) -> String {
    let s: String = rel
        .to_string_lossy()
        .chars()
        .map(|c| match c {
            '/' | '\\' => '_',
            c if c.is_alphanumeric() || "-_.".contains(c) => c,
            _ => '-',
        })
        .collect();
    s.trim_matches('.').to_string()
}

/// Every scene below `root`, by name, and the files that are neither images nor videos.
fn scan(root: &Path) -> Result<(BTreeMap<String, SceneSource>, Vec<PathBuf>)> {
    let mut scenes = BTreeMap::new();
    let mut other = Vec::new();
    let root_name = root
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "scene".into());
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let rd = std::fs::read_dir(&dir)
            .map_err(|e| Error::io_from(format!("cannot list `{}`", dir.display()), e))?;
        let mut images = Vec::new();
        for e in rd.flatten() {
            let p = e.path();
            let hidden = p
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with('.'));
            if hidden {
                continue;
            }
            if p.is_dir() {
                stack.push(p);
            } else if is_video(&p.to_string_lossy()) {
                let rel = p.strip_prefix(root).unwrap_or(&p).with_extension("");
                scenes.insert(scene_name(&rel), SceneSource::Video(p));
            } else if is_scene_image(&p) {
                images.push(p);
            } else if !IMAGE_EXTENSIONS.contains(&ext_of(&p).as_str()) {
                other.push(p);
            }
        }
        if !images.is_empty() {
            images.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
            let rel = dir.strip_prefix(root).unwrap_or(&dir);
            let name = if rel.as_os_str().is_empty() {
                scene_name(Path::new(&root_name))
            } else {
                scene_name(rel)
            };
            if scenes.contains_key(&name) {
                return Err(usage(format!(
                    "two scenes would be called `{name}` (a video and a folder of images): rename one under `{}`",
                    root.display()
                )));
            }
            scenes.insert(name, SceneSource::Images(images));
        }
    }
    other.sort();
    Ok((scenes, other))
}

/// Numbers of a small text file (whitespace, `,` or `;` separated).
fn numbers_in(p: &Path) -> Option<Vec<f64>> {
    let t = std::fs::read_to_string(p).ok()?;
    t.split(|c: char| c.is_whitespace() || c == ',' || c == ';')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<f64>().ok())
        .collect()
}

/// `fx fy cx cy` from `intrinsics.txt` (4 numbers, or 9 of a row-major K) in the image's folder
/// or, failing that, in the root.
fn intrinsics_for(dir: &Path, root: &Path) -> Option<[f64; 4]> {
    [dir, root].iter().find_map(|d| {
        let v = numbers_in(&d.join("intrinsics.txt"))?;
        match v.len() {
            4 => Some([v[0], v[1], v[2], v[3]]),
            9 => Some([v[0], v[4], v[2], v[5]]),
            _ => None,
        }
    })
}

/// The ground truth beside an image `dir/<base>[.color].<ext>`: depth `<base>.depth.png`
/// (16-bit millimetres) or `.depth.npy` (float32 metres), or `depth/<base>.png|.npy`; pose
/// `<base>.pose.txt` or `poses/<base>.txt` (4x4 or 3x4 camera-to-world, row-major: 7-Scenes'
/// layout); intrinsics as [`intrinsics_for`].
fn truth_of(image: &Path, root: &Path) -> Option<Truth> {
    let dir = image.parent()?;
    let stem = image.file_stem()?.to_str()?;
    let base = stem.strip_suffix(".color").unwrap_or(stem);
    let depth = [
        dir.join(format!("{base}.depth.png")),
        dir.join(format!("{base}.depth.npy")),
        dir.join("depth").join(format!("{base}.png")),
        dir.join("depth").join(format!("{base}.npy")),
    ]
    .into_iter()
    .find(|p| p.is_file())?;
    let pose_file = [
        dir.join(format!("{base}.pose.txt")),
        dir.join("poses").join(format!("{base}.txt")),
    ]
    .into_iter()
    .find(|p| p.is_file())?;
    let v = numbers_in(&pose_file)?;
    if v.len() != 12 && v.len() != 16 {
        return None;
    }
    let pose = v
        .iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(" ");
    Some(Truth {
        depth,
        pose,
        intrinsics: intrinsics_for(dir, root)?,
    })
}

/// `p` relative to `from` (both absolute), with `..` where they part.
fn relative(p: &Path, from: &Path) -> PathBuf {
    let a: Vec<_> = p.components().collect();
    let b: Vec<_> = from.components().collect();
    let common = a.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common <= 1 {
        return p.to_path_buf();
    }
    let mut out = PathBuf::new();
    for _ in common..b.len() {
        out.push("..");
    }
    for c in &a[common..] {
        out.push(c);
    }
    out
}

/// The size of the first image or video (a video's via ffprobe through a decode check).
fn first_size(scenes: &BTreeMap<String, SceneSource>) -> Option<(u32, u32)> {
    scenes.values().find_map(|s| match s {
        SceneSource::Images(v) => crate::io::image::image_size(&v[0].to_string_lossy()).ok(),
        SceneSource::Video(p) => crate::io::video::frame_size(p).ok(),
    })
}

/// 518 pixels on the longer side, the shorter from the aspect, both multiples of 14.
fn resolution_for(size: Option<(u32, u32)>) -> String {
    let (w, h) = size.unwrap_or((518, 224));
    let (long, short) = (w.max(h) as f64, w.min(h) as f64);
    let other = ((518.0 * short / long / 14.0).round() as u32).max(1) * 14;
    if w >= h {
        format!("518x{other}")
    } else {
        format!("{other}x518")
    }
}

/// YAML scalar for a path or free text: the serialiser quotes what needs quoting.
fn yaml(s: &str) -> Result<String> {
    serde_saphyr::to_string(&s)
        .map(|t| t.trim_end().to_string())
        .map_err(|e| Error::io_from("cannot write a YAML scalar", e))
}

/// Runs `init`; returns the recipe's path.
pub fn run(a: &InitArgs) -> Result<PathBuf> {
    let root = source_root(a)?;
    let (scenes, other) = scan(&root)?;
    if scenes.is_empty() {
        return Err(no_scenes(a, &other));
    }
    warn_left_out(&other);
    check_readable(&scenes)?;
    let name = domain_name(a, &root)?;
    let truth = complete_truth(&scenes, &root);
    let ground_truth = pick_ground_truth(a, truth.is_some())?;
    let out =
        std::path::absolute(&a.out).map_err(|e| usage(format!("`{}`: {e}", a.out.display())))?;
    std::fs::create_dir_all(&out)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", out.display()), e))?;
    let csv_path = out.join(format!("{name}.csv"));
    let recipe_path = out.join(format!("{name}.yaml"));
    for p in [&csv_path, &recipe_path] {
        if p.exists() && !a.force {
            return Err(usage(format!(
                "`{}` exists: pass --force to replace it, or --name for another domain",
                p.display()
            )));
        }
    }
    let test = held_out(scenes.len());
    let csv = manifest_csv(
        &scenes,
        &test,
        truth.as_ref().filter(|_| ground_truth),
        &out,
    )?;
    let resolution = match &a.resolution {
        Some(r) => r.clone(),
        None => resolution_for(first_size(&scenes)),
    };
    let recipe = recipe_text(a, &name, &scenes, ground_truth, &resolution, &out)?;
    write_file(&csv_path, csv)?;
    write_file(&recipe_path, recipe)?;
    print_summary(a, &scenes, &test, ground_truth, &csv_path, &recipe_path);
    Ok(recipe_path)
}

/// FOLDER, absolute, once it is known to be a folder.
fn source_root(a: &InitArgs) -> Result<PathBuf> {
    let meta = std::fs::metadata(&a.folder)
        .map_err(|e| usage(format!("`{}`: {e}", a.folder.display())))?;
    if !meta.is_dir() {
        return Err(usage(format!(
            "`{}` is not a folder: give the folder that holds your videos or image folders",
            a.folder.display()
        )));
    }
    std::path::absolute(&a.folder).map_err(|e| usage(format!("`{}`: {e}", a.folder.display())))
}

/// The error for a FOLDER without a scene, naming what it holds instead.
fn no_scenes(a: &InitArgs, other: &[PathBuf]) -> Error {
    let found = if other.is_empty() {
        "it is empty".to_string()
    } else {
        let names: Vec<String> = other
            .iter()
            .take(5)
            .map(|p| format!("`{}`", p.display()))
            .collect();
        format!(
            "it holds {} other file(s): {}{}",
            other.len(),
            names.join(", "),
            if other.len() > 5 { ", ..." } else { "" }
        )
    };
    usage(format!(
        "`{}` holds no images (.{}) or videos (.{}): {found}",
        a.folder.display(),
        IMAGE_EXTENSIONS.join(", ."),
        VIDEO_EXTENSIONS.join(", .")
    ))
}

fn warn_left_out(other: &[PathBuf]) {
    // Text files are poses and intrinsics; anything else left out is worth a word.
    let ignored: Vec<&PathBuf> = other.iter().filter(|p| ext_of(p) != "txt").collect();
    if let Some(first) = ignored.first() {
        tracing::warn!(
            "init: left out {} file(s) that are neither images nor videos, e.g. `{}`",
            ignored.len(),
            first.display()
        );
    }
}

/// A video that cannot be read fails here, naming it, rather than hours later.
fn check_readable(scenes: &BTreeMap<String, SceneSource>) -> Result<()> {
    for s in scenes.values() {
        match s {
            SceneSource::Video(p) => {
                crate::io::video::frame_size(p).map_err(|e| usage(e.to_string()))?;
            }
            SceneSource::Images(v) => {
                for p in v {
                    crate::io::image::image_size(&p.to_string_lossy())
                        .map_err(|e| usage(e.to_string()))?;
                }
            }
        }
    }
    Ok(())
}

/// `--name`, else FOLDER's name.
fn domain_name(a: &InitArgs, root: &Path) -> Result<String> {
    let name = match &a.name {
        Some(n) => n.clone(),
        None => scene_name(Path::new(
            root.file_name().unwrap_or(std::ffi::OsStr::new("domain")),
        )),
    };
    if name.is_empty() || name.contains(['/', '\\']) {
        return Err(usage(format!("--name `{name}`: give a plain file name")));
    }
    Ok(name)
}

/// Every image's ground truth, or `None` when one image (or any video) has none.
fn complete_truth(
    scenes: &BTreeMap<String, SceneSource>,
    root: &Path,
) -> Option<BTreeMap<PathBuf, Truth>> {
    let mut all = BTreeMap::new();
    let mut complete = true;
    for s in scenes.values() {
        match s {
            SceneSource::Video(_) => complete = false,
            SceneSource::Images(v) => {
                for p in v {
                    match truth_of(p, root) {
                        Some(t) => {
                            all.insert(p.clone(), t);
                        }
                        None => complete = false,
                    }
                }
            }
        }
    }
    complete.then_some(all)
}

/// Whether the teacher is `ground_truth`, from `--teacher` and whether every image has one.
fn pick_ground_truth(a: &InitArgs, has_truth: bool) -> Result<bool> {
    let ground_truth = match (a.teacher, has_truth) {
        (InitTeacher::GroundTruth, false) => {
            return Err(usage(format!(
                "--teacher ground-truth: not every image under `{}` has a depth map (`<name>.depth.png` or `depth/<name>.png`), a pose (`<name>.pose.txt`, camera-to-world) and an `intrinsics.txt` beside it (videos never do)",
                a.folder.display()
            )))
        }
        (InitTeacher::GroundTruth, true) => true,
        (InitTeacher::Pi3, _) => false,
        (InitTeacher::Auto, t) => t,
    };
    if ground_truth && (a.weights.is_some() || a.config.is_some()) {
        tracing::warn!("init: --weights and --config are for pi3; the ground truth needs none");
    }
    Ok(ground_truth)
}

/// Held out for the report: every fifth scene in name order (at least one) when there are
/// two or more; a single scene holds out its last fifth instead (the sample stage's tail).
fn held_out(n: usize) -> Vec<bool> {
    (0..n)
        .map(|i| n >= 2 && (i % 5 == 4 || (n < 5 && i == n - 1)))
        .collect()
}

fn write_file(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    std::fs::write(path, bytes)
        .map_err(|e| Error::io_from(format!("cannot write `{}`", path.display()), e))
}

fn print_summary(
    a: &InitArgs,
    scenes: &BTreeMap<String, SceneSource>,
    test: &[bool],
    ground_truth: bool,
    csv_path: &Path,
    recipe_path: &Path,
) {
    let n = scenes.len();
    let videos = scenes
        .values()
        .filter(|s| matches!(s, SceneSource::Video(_)))
        .count();
    println!(
        "{} scenes ({videos} videos, {} image folders), {} held out; teacher {}",
        n,
        n - videos,
        test.iter().filter(|t| **t).count().max(usize::from(n == 1)),
        if ground_truth { "ground_truth" } else { "pi3" }
    );
    // Paths as the user wrote `-o`, so the printed command can be pasted.
    let shown = |f: &Path| {
        a.out
            .join(f.file_name().unwrap_or_default())
            .display()
            .to_string()
    };
    println!("wrote {}", shown(csv_path));
    println!("wrote {}", shown(recipe_path));
    if !ground_truth && a.weights.is_none() {
        println!(
            "next: set `weights:` in the teacher stage to your pi3 model.safetensors, then `ott3r run {}`",
            shown(recipe_path)
        );
    } else {
        println!("next: ott3r run {}", shown(recipe_path));
    }
}

fn manifest_csv(
    scenes: &BTreeMap<String, SceneSource>,
    test: &[bool],
    truth: Option<&BTreeMap<PathBuf, Truth>>,
    out: &Path,
) -> Result<Vec<u8>> {
    let io = Error::io_source::<csv::Error>;
    let mut w = csv::Writer::from_writer(Vec::new());
    let mut header = vec!["image", "scene", "split"];
    if truth.is_some() {
        header.extend(["depth", "pose", "fx", "fy", "cx", "cy"]);
    }
    w.write_record(&header).map_err(io)?;
    let rel = |p: &Path| relative(p, out).to_string_lossy().into_owned();
    for ((scene, src), test) in scenes.iter().zip(test) {
        let split = if *test { "test" } else { "train" };
        let files: Vec<&PathBuf> = match src {
            SceneSource::Video(p) => vec![p],
            SceneSource::Images(v) => v.iter().collect(),
        };
        for f in files {
            let mut row = vec![rel(f), scene.clone(), split.to_string()];
            if let Some(t) = truth.and_then(|t| t.get(f)) {
                row.push(rel(&t.depth));
                row.push(t.pose.clone());
                row.extend(t.intrinsics.iter().map(|x| x.to_string()));
            }
            w.write_record(&row).map_err(io)?;
        }
    }
    w.into_inner().map_err(Error::io_source)
}

fn recipe_text(
    a: &InitArgs,
    name: &str,
    scenes: &BTreeMap<String, SceneSource>,
    ground_truth: bool,
    resolution: &str,
    out: &Path,
) -> Result<String> {
    let r = RecipeText {
        a,
        name,
        n: scenes.len(),
        ground_truth,
        resolution,
        out,
    };
    let mut text = String::new();
    let w = &mut text;
    r.header(w)?;
    r.ingest(w)?;
    r.distill_and_sample(w);
    r.teacher(w)?;
    r.filter_cache_and_train(w);
    r.export(w);
    r.bench(w);
    if ground_truth {
        r.evals(w);
    }
    r.report(w)?;
    Ok(text)
}

/// The held-out split: scenes of the manifest's `test` split, or a single scene's tail.
const HELD_OUT: &str = "test";

/// What `init` writes the recipe from; one method per block of the recipe, in its order.
struct RecipeText<'a> {
    a: &'a InitArgs,
    name: &'a str,
    n: usize,
    ground_truth: bool,
    resolution: &'a str,
    out: &'a Path,
}

impl RecipeText<'_> {
    fn single(&self) -> bool {
        self.n == 1
    }

    fn rtol(&self) -> f64 {
        // The 3% depth step of the reference is per pixel of a 518-wide map: narrower maps take
        // the same step per unit of image width (the filter's own advice).
        let width = self
            .resolution
            .split_once('x')
            .and_then(|(w, _)| w.parse::<f64>().ok())
            .unwrap_or(518.0);
        (0.03 * (518.0 / width).max(1.0) * 1000.0).round() / 1000.0
    }

    fn header(&self, w: &mut String) -> Result<()> {
        let (a, name, n, ground_truth) = (self.a, self.name, self.n, self.ground_truth);
        let _ = writeln!(
            w,
            "# The `{name}` domain, written by `ott3r init {}`.",
            a.folder.display()
        );
        let _ = writeln!(
            w,
            "# {n} scene(s) from {} -> labels ({}) -> training cache -> the `{}` student -> a\n# held-out report. Run it with `ott3r run {}`; rerun after any edit: only what\n# changed is recomputed. Every stage kind and param: `ott3r kinds KIND`.",
            a.folder.display(),
            if ground_truth { "the data's own depth and poses" } else { "the pi3 teacher" },
            a.student,
            a.out.join(format!("{name}.yaml")).display()
        );
        let _ = writeln!(w, "name: {}", yaml(name)?);
        let _ = writeln!(
            w,
            "# Datasets, labels, checkpoints and the report land here."
        );
        let _ = writeln!(w, "workdir: {}", yaml(&format!("work/{name}"))?);
        let _ = writeln!(w, "seed: 7");
        let _ = writeln!(w, "stages:");
        Ok(())
    }

    fn ingest(&self, w: &mut String) -> Result<()> {
        let (a, name) = (self.a, self.name);
        let _ = writeln!(w, "  # The manifest {name}.csv: one row per image or video (scene, split). Videos' frames are");
        let _ = writeln!(
            w,
            "  # decoded by ffmpeg into the workdir, keyed by the video's content."
        );
        let _ = writeln!(
            w,
            "  ingest:\n    kind: ingest\n    inputs: {{manifest: {}}}",
            yaml(&format!("./{name}.csv"))?
        );
        let _ = writeln!(w, "    with:\n      dataset: {}", yaml(name)?);
        match (a.every, a.fps) {
            (_, Some(f)) => {
                let _ = writeln!(
                    w,
                    "      video: {{fps: {f}}}             # frames per second kept from each video"
                );
            }
            (every, None) => {
                let _ = writeln!(
                    w,
                    "      video: {{every: {}}}           # every k-th video frame (`fps: 2` keeps 2 a second instead)",
                    every.unwrap_or(crate::io::video::DEFAULT_EVERY)
                );
            }
        }
        Ok(())
    }

    fn distill_and_sample(&self, w: &mut String) {
        let held_out = HELD_OUT;
        let _ = writeln!(
            w,
            "  # Long scenes thinned to at most 200 frames (stride grows with length, paper 3.2)."
        );
        let _ = writeln!(w, "  distill:\n    kind: distill\n    inputs: {{manifest: ingest}}\n    with:\n      max_frames: 200");
        let _ = writeln!(
            w,
            "  # Groups of views per scene, half temporal (small baseline), half strided (wide)."
        );
        let _ = writeln!(
            w,
            "  sample:\n    kind: sample\n    inputs: {{manifest: distill}}\n    with:"
        );
        let _ = writeln!(w, "      views: {}\n      strategy: mixed\n      hard_ratio: 0.5\n      short_scenes: fewer          # a scene with fewer frames than `views` is one smaller sample", self.a.views);
        if self.single() {
            let _ = writeln!(w, "      holdout_tail: 0.2            # one scene: its last fifth is held out (split `{held_out}`)\n      holdout_split: {held_out}");
        }
    }

    fn teacher(&self, w: &mut String) -> Result<()> {
        let (a, out, resolution) = (self.a, self.out, self.resolution);
        let _ = writeln!(
            w,
            "  # Dense labels per view: local point maps, confidences, camera poses."
        );
        let _ = writeln!(w, "  teacher:\n    kind: teacher");
        if self.ground_truth {
            let _ = writeln!(w, "    inputs: {{samples: sample, manifest: distill}}\n    with:\n      model: ground_truth          # the data's own depth maps, poses and intrinsics");
        } else {
            let _ = writeln!(w, "    inputs: {{samples: sample}}\n    with:\n      model: pi3                   # the 959M-parameter teacher (on a GPU: `device: wgpu` or `cuda` in such a build)");
            match &a.weights {
                Some(p) => {
                    let p = std::path::absolute(p).unwrap_or_else(|_| p.clone());
                    let _ = writeln!(
                        w,
                        "      weights: {}",
                        yaml(&relative(&p, out).to_string_lossy())?
                    );
                }
                None => {
                    let _ = writeln!(
                        w,
                        "      weights: {}   # fill in: your copy of pi3's released weights",
                        yaml("/path/to/pi3/model.safetensors")?
                    );
                }
            }
            if let Some(c) = &a.config {
                let c = std::path::absolute(c).unwrap_or_else(|_| c.clone());
                let _ = writeln!(
                    w,
                    "      config: {}",
                    yaml(&relative(&c, out).to_string_lossy())?
                );
            }
        }
        let _ = writeln!(w, "      resolution: {resolution}            # W x H in multiples of 14, for labels and student");
        Ok(())
    }

    fn filter_cache_and_train(&self, w: &mut String) {
        let (a, name, held_out, rtol) = (self.a, self.name, HELD_OUT, self.rtol());
        let _ = writeln!(w, "  # Which pixels to train on: sigmoid(confidence) > 0.1, no depth edges. Retuning reruns only\n  # this stage and the cache.");
        let _ = writeln!(w, "  filter:\n    kind: filter\n    inputs: {{teacher: teacher}}\n    with:\n      conf_threshold: 0.1\n      edge: depth\n      rtol: {rtol}                   # 3% per pixel at 518 pixels wide, scaled to this width");
        let _ = writeln!(w, "  # The training cache: `ott3r query {name}.yaml \"SELECT scene, count(*) FROM cache GROUP BY scene\"`.");
        let _ = writeln!(
            w,
            "  cache:\n    kind: quantize\n    inputs: {{teacher: teacher, filter: filter}}"
        );
        let _ = writeln!(w, "  # The student, distilled with the OTT3R losses; validated on the held-out split, checkpointed\n  # (a killed run resumes bit-exactly).");
        let _ = writeln!(
            w,
            "  train:\n    kind: train\n    inputs: {{cache: cache}}\n    with:\n      model: {}\n      steps: {}\n      warmup_steps: {}\n      lr: 0.0001\n      min_lr: 0.00001\n      views: {}\n      split: train\n      val_split: {held_out}              # held-out loss against the labels of unseen frames\n      val_samples: 4\n      val_every: {}\n      checkpoint_every: {}",
            a.student,
            a.steps,
            (a.steps / 20).clamp(1, 1000),
            a.views.min(8),
            (a.steps / 10).max(1),
            (a.steps / 10).max(1)
        );
    }

    fn export(&self, w: &mut String) {
        let (name, held_out, resolution, rtol) =
            (self.name, HELD_OUT, self.resolution, self.rtol());
        let _ = writeln!(w, "  # The trained student on the held-out frames, in overlapping chunks chained into one world:\n  # points.ply, a COLMAP model, depth maps, cameras.json, preview.png under work/{name}/export/.");
        // A single scene's tail is held out by `sample`, not by the manifest: export all of it.
        let only_test = if self.single() {
            String::new()
        } else {
            format!(", where: \"split = '{held_out}'\"")
        };
        let _ = writeln!(
            w,
            "  export_sample:\n    kind: sample\n    inputs: {{manifest: distill}}\n    with: {{strategy: chunks, views: {}, overlap: 2{only_test}}}",
            self.a.views.max(3)
        );
        let _ = writeln!(w, "  export_student:\n    kind: teacher\n    inputs: {{samples: export_sample, student: train}}\n    with: {{model: student, resolution: {resolution}}}");
        let _ = writeln!(w, "  export_filter:\n    kind: filter\n    inputs: {{teacher: export_student}}\n    with: {{conf_threshold: 0.1, edge: depth, rtol: {rtol}}}");
        let _ = writeln!(w, "  export:\n    kind: export\n    inputs: {{teacher: export_student, masks: export_filter}}\n    with: {{align: chunks, gauge: first_camera}}");
    }

    fn bench(&self, w: &mut String) {
        let resolution = self.resolution;
        let _ = writeln!(
            w,
            "  # Latency and peak memory of the student against the number of views."
        );
        let _ = writeln!(w, "  bench:\n    kind: bench\n    inputs: {{student: train}}\n    with: {{views: [2, 8], resolution: {resolution}, repeats: 2}}");
    }

    fn evals(&self, w: &mut String) {
        let (held_out, resolution) = (HELD_OUT, self.resolution);
        let _ = writeln!(w, "  # Held-out scores against the ground truth: the trained student and an untrained one.");
        for (stage, model) in [
            ("student", "{model: student"),
            ("untrained", "{model: student, preset: "),
        ] {
            let (inputs, with) = if stage == "student" {
                (
                    "{samples: sample, student: train}".to_string(),
                    format!("{model}, resolution: {resolution}}}"),
                )
            } else {
                (
                    "{samples: sample}".to_string(),
                    format!("{model}{}, resolution: {resolution}}}", self.a.student),
                )
            };
            let _ = writeln!(
                w,
                "  {stage}:\n    kind: teacher\n    inputs: {inputs}\n    with: {with}"
            );
            let _ = writeln!(w, "  {stage}_filter:\n    kind: filter\n    inputs: {{teacher: {stage}}}\n    with: {{conf_threshold: 0.0, edge: none}}");
            let _ = writeln!(w, "  {stage}_cache:\n    kind: quantize\n    inputs: {{teacher: {stage}, filter: {stage}_filter}}");
            let _ = writeln!(w, "  {stage}_eval:\n    kind: eval\n    inputs: {{predictions: {stage}_cache, ground_truth: distill}}\n    with: {{split: {held_out}}}");
        }
    }

    fn report(&self, w: &mut String) -> Result<()> {
        let (name, ground_truth) = (self.name, self.ground_truth);
        let _ = writeln!(w, "  # report.md under work/{name}/report/: learning curves with the held-out loss, the\n  # reconstruction's preview, latency{}.", if ground_truth { ", and the held-out metrics" } else { "" });
        let _ = writeln!(w, "  report:\n    kind: report\n    inputs:\n      training: train\n      reconstruction: export\n      efficiency: bench");
        if ground_truth {
            let _ = writeln!(
                w,
                "      trained: student_eval\n      untrained: untrained_eval\n      truth: distill"
            );
        }
        let _ = writeln!(
            w,
            "    with:\n      title: {}",
            yaml(&format!("{name}: the {} student", self.a.student))?
        );
        Ok(())
    }
}
