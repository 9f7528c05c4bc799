//! `ott3r infer`: run the teacher (pi3) or a student on a folder of images and write the
//! exports into one output folder. It is a recipe in disguise: infer writes
//! `OUT/.ott3r/manifest.csv` and `OUT/.ott3r/infer.yaml` (ingest -> sample `chunks` -> teacher
//! -> filter -> export) and runs it with the engine, so a second call with the same images and
//! settings does nothing, a changed threshold reruns only filter and export, and a killed run
//! resumes. The export of the one scene is then copied to OUT.
//!
//! Videos (`.mp4`, `.mov`, `.mkv`, `.webm`) go into the manifest as they are: ingest decodes
//! their frames (`--every` / `--fps`), keyed by content, so a rerun decodes nothing.

use std::path::{Path, PathBuf};

use clap::{Args, ValueEnum};
use pipeline::error::{Error, Result};
use pipeline::executor::{Engine, RunOptions};
use pipeline::progress::Progress;
use pipeline::stage::Registry;
use serde_json::json;

use crate::kinds::teacher::params::{Labelling, TeacherCommon, TeacherModel, TeacherParams};
use crate::models::spec::{NetRun, Network, Pi3Weights, StudentWeights};

/// Image file extensions infer picks up from folders.
const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg"];

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum InferModel {
    Pi3,
    Student,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum InferEdge {
    Depth,
    DepthNormal,
    None,
}

#[derive(Args, Debug, Clone)]
pub struct InferArgs {
    /// Images, or folders of images (`.png`, `.jpg`, `.jpeg`), taken as one sequence in natural
    /// sort order (`frame2` before `frame10`); or videos (`.mp4`, `.mov`, `.mkv`, `.webm`,
    /// decoded by ffmpeg), one after the other as one sequence.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output folder (created; its `.ott3r/` keeps the run's state for reruns).
    #[arg(long, short)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "pi3")]
    pub model: InferModel,
    /// pi3: the released `model.safetensors` (f32, f16 or bf16).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// pi3: model config JSON; student: the checkpoint's JSON (default: beside the checkpoint).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// student: a `student.safetensors` a `train` stage wrote, or the folder holding it.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// student without --checkpoint: an untrained preset (`tiny`, `ott3r_small`, `ott3r_base`),
    /// for baselines and smoke tests.
    #[arg(long, value_enum)]
    pub preset: Option<crate::models::spec::StudentPreset>,
    /// Keep every k-th image (after sorting), or every k-th frame of a video. Default: every
    /// image, every 10th video frame (as pi3's example).
    #[arg(long)]
    pub every: Option<usize>,
    /// Videos: keep this many frames per second instead of --every.
    #[arg(long, conflicts_with = "every")]
    pub fps: Option<f64>,
    /// `budget` (pi3's 255,000-pixel rule), `budget:N`, or `WxH` in multiples of 14.
    #[arg(long, default_value = "budget")]
    pub resolution: crate::io::resolution::Resolution,
    /// Frames per forward pass; longer sequences run in overlapping chunks chained by Sim3.
    #[arg(long, default_value_t = 16)]
    pub chunk: usize,
    /// Frames shared by consecutive chunks (used to align them).
    #[arg(long, default_value_t = 4)]
    pub overlap: usize,
    /// Keep pixels with sigmoid(confidence) above this.
    #[arg(long, default_value_t = 0.1)]
    pub conf: f64,
    /// Drop depth edges: `depth` (rtol 0.03), `depth-normal`, or `none`.
    #[arg(long, value_enum, default_value = "depth")]
    pub edge: InferEdge,
    /// Keep the model's world frame instead of putting the first camera at the origin.
    #[arg(long)]
    pub no_gauge_fix: bool,
    /// Points in COLMAP's points3D.txt.
    #[arg(long, default_value_t = 100_000)]
    pub max_points3d: usize,
    /// Also write `fused.ply`: the cloud merged on a voxel grid whose edge is this fraction of
    /// the first frame's median depth (e.g. 0.005); 0 (default): no fused cloud.
    #[arg(long, default_value_t = 0.0)]
    pub fuse_voxel: f64,
    /// Chunks per forward pass.
    #[arg(long, default_value_t = 1)]
    pub batch_size: usize,
    /// Where the network runs: `cpu`, or in a `--features wgpu` build `wgpu`, `wgpu:N` (N-th
    /// discrete GPU), `wgpu:integrated:N`, `wgpu:cpu`, in a `--features cuda` build `cuda`,
    /// `cuda:N` (CUDA device N).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Weights and activations in `f32`, `bf16` or `f16` (outputs are f32 either way).
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: crate::placement::Precision,
    /// Camera poses: `none` (the camera head's, as the paper) or `photometric` (each chunk's
    /// consecutive frames aligned with the predicted depth: for frames that overlap in order,
    /// a video's or photos taken in sequence; docs/howto/infer.md).
    #[arg(long, value_enum, default_value = "none")]
    pub pose_refine: crate::models::refine::PoseRefine,
}

/// Images of `inputs` in order: files as given, folders' images in natural order. Videos are
/// taken as they are (their frames are picked by ingest), and not thinned by `every`.
pub fn collect_images(inputs: &[PathBuf], every: usize) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        let meta =
            std::fs::metadata(p).map_err(|e| Error::Usage(format!("`{}`: {e}", p.display())))?;
        if meta.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::Usage(format!("`{}`: {e}", p.display())))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.is_file()
                        && f.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                            let x = x.to_ascii_lowercase();
                            IMAGE_EXTENSIONS.contains(&x.as_str())
                                || crate::io::video::VIDEO_EXTENSIONS.contains(&x.as_str())
                        })
                })
                .collect();
            files.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
            if files.is_empty() {
                return Err(Error::Usage(format!(
                    "`{}` holds no .png / .jpg / .jpeg images or .mp4 / .mov / .mkv / .webm videos",
                    p.display()
                )));
            }
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    let videos = out
        .iter()
        .filter(|p| crate::io::video::is_video(&p.to_string_lossy()))
        .count();
    if videos > 0 && videos < out.len() {
        return Err(Error::Usage(format!(
            "give images or videos, not both ({videos} videos among {} inputs): for several scenes of both, write a recipe with `ott3r init`",
            out.len()
        )));
    }
    let every = if videos > 0 { 1 } else { every.max(1) };
    let out: Vec<PathBuf> = out.into_iter().step_by(every).collect();
    out.iter()
        .map(|p| {
            std::path::absolute(p).map_err(|e| Error::Usage(format!("`{}`: {e}", p.display())))
        })
        .collect()
}

/// Natural order: runs of digits compare by value (`img2` < `img10`), the rest bytewise.
pub fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let (mut a, mut b) = (a.as_bytes(), b.as_bytes());
    loop {
        match (a.first(), b.first()) {
            (None, None) => return std::cmp::Ordering::Equal,
            (None, _) => return std::cmp::Ordering::Less,
            (_, None) => return std::cmp::Ordering::Greater,
            (Some(x), Some(y)) if x.is_ascii_digit() && y.is_ascii_digit() => {
                let na = a.iter().take_while(|c| c.is_ascii_digit()).count();
                let nb = b.iter().take_while(|c| c.is_ascii_digit()).count();
                let (da, db) = (trim_zeros(&a[..na]), trim_zeros(&b[..nb]));
                let o = da
                    .len()
                    .cmp(&db.len())
                    .then_with(|| da.cmp(db))
                    .then_with(|| na.cmp(&nb));
                if o.is_ne() {
                    return o;
                }
                a = &a[na..];
                b = &b[nb..];
            }
            (Some(x), Some(y)) => {
                if x != y {
                    return x.cmp(y);
                }
                a = &a[1..];
                b = &b[1..];
            }
        }
    }
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().take_while(|&&c| c == b'0').count();
    &d[k.min(d.len().saturating_sub(1))..]
}

fn abs(p: &Path) -> Result<String> {
    let a =
        std::fs::canonicalize(p).map_err(|e| Error::Usage(format!("`{}`: {e}", p.display())))?;
    Ok(a.to_string_lossy().into_owned())
}

/// The teacher stage's params for the flags: the same types a recipe's `teacher` reads.
fn teacher_params(a: &InferArgs) -> Result<TeacherParams> {
    let net = match a.model {
        InferModel::Pi3 => {
            let w = a.weights.as_deref().ok_or_else(|| Error::Usage("--model pi3 needs --weights model.safetensors (the released checkpoint; nothing is downloaded)".into()))?;
            if a.checkpoint.is_some() || a.preset.is_some() {
                return Err(Error::Usage(
                    "--checkpoint and --preset are for --model student".into(),
                ));
            }
            Network::Pi3(Pi3Weights {
                weights: abs(w)?,
                config: a.config.as_deref().map(abs).transpose()?,
            })
        }
        InferModel::Student => {
            if a.weights.is_some() {
                return Err(Error::Usage("--model student takes --checkpoint (a train stage's student.safetensors), not --weights".into()));
            }
            match (&a.checkpoint, a.preset) {
                (Some(c), None) => {
                    let c = if c.is_dir() { c.join("student.safetensors") } else { c.clone() };
                    Network::Student(StudentWeights {
                        checkpoint: Some(abs(&c)?),
                        config: a.config.as_deref().map(abs).transpose()?,
                        preset: None,
                    })
                }
                (None, Some(p)) => Network::Student(StudentWeights {
                    preset: Some(p),
                    ..StudentWeights::default()
                }),
                _ => return Err(Error::Usage("--model student needs --checkpoint (or --preset for an untrained baseline), not both".into())),
            }
        }
    };
    // Checked here too, so a typo fails before any image is read.
    crate::placement::check_device_name(&a.device)
        .map_err(|e| Error::Usage(format!("--device: {e}")))?;
    Ok(TeacherParams {
        model: TeacherModel::Net {
            net,
            run: NetRun {
                device: a.device.clone(),
                precision: a.precision,
            },
            labelling: Labelling {
                batch_size: a.batch_size,
                pose_refine: a.pose_refine,
            },
        },
        common: TeacherCommon {
            samples_per_part: 1,
            resolution: Some(a.resolution),
            ..TeacherCommon::default()
        },
    })
}

/// The recipe infer runs (`OUT/.ott3r/infer.yaml`).
pub fn recipe_text(a: &InferArgs) -> Result<String> {
    if a.chunk < 2 {
        return Err(Error::Usage("--chunk must be at least 2".into()));
    }
    if a.overlap == 0 || a.overlap >= a.chunk {
        return Err(Error::Usage(format!(
            "--overlap must be at least 1 and below --chunk ({})",
            a.chunk
        )));
    }
    if !(a.fuse_voxel.is_finite() && (0.0..=1.0).contains(&a.fuse_voxel)) {
        return Err(Error::Usage(format!(
            "--fuse-voxel must be in [0, 1] (a fraction of the first frame's median depth), not {}",
            a.fuse_voxel
        )));
    }
    // Every value goes into a typed recipe and through the YAML serialiser: a path with `'`,
    // `:`, `#` or spaces is quoted by the serialiser, not by hand.
    let teacher = serde_json::to_value(teacher_params(a)?)
        .map_err(|e| Error::Usage(format!("teacher params: {e}")))?;
    let edge = match a.edge {
        InferEdge::Depth => "depth",
        InferEdge::DepthNormal => "depth_normal",
        InferEdge::None => "none",
    };
    let gauge = if a.no_gauge_fix {
        "none"
    } else {
        "first_camera"
    };
    let stage = |kind: &str, inputs: serde_json::Value, with: serde_json::Value| InferStage {
        kind: kind.to_string(),
        inputs,
        with,
    };
    let video = match (a.every, a.fps) {
        (_, Some(f)) => json!({"video": {"fps": f}}),
        (Some(k), None) => json!({"video": {"every": k}}),
        (None, None) => json!({}),
    };
    let recipe = InferRecipe {
        name: "infer",
        workdir: "./work",
        stages: InferStages {
            ingest: stage("ingest", json!({"manifest": "./manifest.csv"}), video),
            sample: stage(
                "sample",
                json!({"manifest": "ingest"}),
                json!({"strategy": "chunks", "views": a.chunk, "overlap": a.overlap}),
            ),
            teacher: stage("teacher", json!({"samples": "sample"}), teacher),
            filter: stage(
                "filter",
                json!({"teacher": "teacher"}),
                json!({"conf_threshold": a.conf, "edge": edge}),
            ),
            export: stage(
                "export",
                json!({"teacher": "teacher", "masks": "filter"}),
                json!({"align": "chunks", "gauge": gauge, "max_points3d": a.max_points3d, "fuse_voxel": a.fuse_voxel}),
            ),
        },
    };
    let yaml = serde_saphyr::to_string(&recipe)
        .map_err(|e| Error::io_from("cannot write the infer recipe", e))?;
    Ok(format!(
        "# Written by `ott3r infer`; rerun infer (or `ott3r run` on this file) to update.\n{yaml}"
    ))
}

/// The recipe `infer` writes, in the order a reader expects (serde keeps field order).
#[derive(serde::Serialize)]
struct InferRecipe {
    name: &'static str,
    workdir: &'static str,
    stages: InferStages,
}

#[derive(serde::Serialize)]
struct InferStages {
    ingest: InferStage,
    sample: InferStage,
    teacher: InferStage,
    filter: InferStage,
    export: InferStage,
}

#[derive(serde::Serialize)]
struct InferStage {
    kind: String,
    inputs: serde_json::Value,
    /// Params; an empty map is left out.
    #[serde(skip_serializing_if = "is_empty_object")]
    with: serde_json::Value,
}

fn is_empty_object(v: &serde_json::Value) -> bool {
    v.as_object().is_some_and(|m| m.is_empty())
}

/// The smallest image side infer accepts: below it there is not one 14-pixel patch's worth of
/// detail per side after any resize worth the name.
pub const MIN_SIDE: u32 = 32;

/// Refuses images too small to mean anything (by name), and warns once, naming them, about
/// images whose aspect ratio differs from the first's: every view is stretched to one model
/// resolution, so those come out distorted.
pub fn check_sizes(images: &[PathBuf]) -> Result<()> {
    let mut sizes = Vec::with_capacity(images.len());
    let mut small = Vec::new();
    for p in images {
        let (w, h) = crate::io::image::image_size(&p.to_string_lossy())
            .map_err(|e| Error::Usage(e.to_string()))?;
        if w.min(h) < MIN_SIDE {
            small.push(format!("`{}` ({w}x{h})", p.display()));
        }
        sizes.push((w, h));
    }
    if !small.is_empty() {
        return Err(Error::Usage(format!(
            "{} image(s) below {MIN_SIDE} pixels on a side: {}",
            small.len(),
            small.join(", ")
        )));
    }
    let Some(&(w0, h0)) = sizes.first() else {
        return Ok(());
    };
    let ratio = |w: u32, h: u32| w as f64 / h as f64;
    let odd: Vec<String> = images
        .iter()
        .zip(&sizes)
        .filter(|(_, &(w, h))| (ratio(w, h) / ratio(w0, h0) - 1.0).abs() > 0.01)
        .map(|(p, &(w, h))| format!("`{}` ({w}x{h})", p.display()))
        .collect();
    if !odd.is_empty() {
        let shown: Vec<&str> = odd.iter().take(5).map(String::as_str).collect();
        tracing::warn!(
            "infer: {} of {} images have another aspect ratio than the first (`{}`, {w0}x{h0}) and are stretched to the model's resolution: {}{}",
            odd.len(),
            images.len(),
            images[0].display(),
            shown.join(", "),
            if odd.len() > 5 { format!(" and {} more", odd.len() - 5) } else { String::new() }
        );
    }
    Ok(())
}

/// Runs infer; returns the files written into `OUT` (relative names).
pub fn run(a: &InferArgs, registry: &Registry, progress: Progress) -> Result<Vec<String>> {
    let images = collect_images(&a.inputs, a.every.unwrap_or(1))?;
    let videos = images
        .iter()
        .any(|p| crate::io::video::is_video(&p.to_string_lossy()));
    if !videos {
        check_sizes(&images)?;
    }
    let recipe = recipe_text(a)?;
    let state = a.out.join(".ott3r");
    // OUT is infer's: refuse a folder that holds files an earlier infer did not write.
    if a.out.is_dir() && !state.is_dir() {
        let foreign: Vec<String> = std::fs::read_dir(&a.out)
            .map_err(|e| Error::io_from(format!("`{}`", a.out.display()), e))?
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        if !foreign.is_empty() {
            return Err(Error::Usage(format!(
                "`{}` is not empty and holds no earlier infer results ({}): infer replaces what it wrote there, so give it an empty or new folder",
                a.out.display(),
                foreign.iter().take(5).map(|f| format!("`{f}`")).collect::<Vec<_>>().join(", ")
            )));
        }
    }
    std::fs::create_dir_all(&state)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", state.display()), e))?;
    let mut csv = csv::Writer::from_writer(Vec::new());
    let io = Error::io_source::<csv::Error>;
    csv.write_record(["image", "scene", "dataset", "frame"])
        .map_err(io)?;
    for (i, p) in images.iter().enumerate() {
        // A video's frames are numbered from the video (one after another's).
        let frame = if videos { String::new() } else { i.to_string() };
        csv.write_record([p.to_string_lossy().as_ref(), "sequence", "infer", &frame])
            .map_err(io)?;
    }
    let csv = csv.into_inner().map_err(Error::io_source)?;
    write_if_changed(&state.join("manifest.csv"), &csv)?;
    let recipe_path = state.join("infer.yaml");
    write_if_changed(&recipe_path, recipe.as_bytes())?;
    tracing::info!(
        "infer: {} {}, recipe `{}`",
        images.len(),
        if videos { "video(s)" } else { "images" },
        recipe_path.display()
    );

    let plan = pipeline::cli::load(
        &pipeline::cli::RecipeArgs {
            recipe: recipe_path,
            set: Vec::new(),
        },
        registry,
    )?;
    let engine = Engine::new(&plan, progress)?;
    engine.run(&RunOptions::default())?;

    // Copy the one scene's export folder to OUT.
    let folder = state
        .join("work/export")
        .join(crate::io::names::scene_folder("infer", "sequence"));
    let mut written = Vec::new();
    copy_tree(&folder, &a.out, &folder, &mut written)?;
    written.sort();
    remove_stale(&a.out, &state, &written)?;
    Ok(written)
}

/// Removes what an earlier infer wrote into `out` that this one did not (the depth maps of
/// frames that are gone): the files listed in `.ott3r/written.txt`, and, for results of
/// versions that kept no list, any file under the folders this run wrote into. Then records
/// this run's list.
fn remove_stale(out: &Path, state: &Path, written: &[String]) -> Result<()> {
    let list = state.join("written.txt");
    let now: std::collections::BTreeSet<&str> = written.iter().map(String::as_str).collect();
    let mut before: Vec<String> = std::fs::read_to_string(&list)
        .map(|t| t.lines().map(str::to_string).collect())
        .unwrap_or_default();
    let dirs: std::collections::BTreeSet<&str> = written
        .iter()
        .filter_map(|w| w.split_once('/').map(|(d, _)| d))
        .collect();
    for d in dirs {
        let mut found = Vec::new();
        let sub = out.join(d);
        if sub.is_dir() {
            copy_listing(&sub, out, &mut found);
        }
        before.extend(found);
    }
    let mut removed = 0;
    for f in before.iter().filter(|f| !now.contains(f.as_str())) {
        let p = out.join(f);
        if p.is_file() {
            std::fs::remove_file(&p).map_err(|e| {
                Error::io_from(format!("cannot remove the stale `{}`", p.display()), e)
            })?;
            removed += 1;
        }
    }
    if removed > 0 {
        tracing::info!(
            "infer: removed {removed} file(s) of an earlier infer that this one did not write"
        );
    }
    write_if_changed(&list, (written.join("\n") + "\n").as_bytes())
}

/// Every file under `dir`, named relative to `root`.
fn copy_listing(dir: &Path, root: &Path, out: &mut Vec<String>) {
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            copy_listing(&p, root, out);
        } else if let Ok(rel) = p.strip_prefix(root) {
            out.push(rel.to_string_lossy().into_owned());
        }
    }
}

fn write_if_changed(p: &Path, bytes: &[u8]) -> Result<()> {
    if std::fs::read(p).ok().as_deref() == Some(bytes) {
        return Ok(());
    }
    std::fs::write(p, bytes)
        .map_err(|e| Error::io_from(format!("cannot write `{}`", p.display()), e))
}

fn copy_tree(dir: &Path, out: &Path, root: &Path, written: &mut Vec<String>) -> Result<()> {
    let io = |p: &Path, e: std::io::Error| Error::io_from(format!("`{}`", p.display()), e);
    for e in std::fs::read_dir(dir).map_err(|e| io(dir, e))? {
        let p = e.map_err(|e| io(dir, e))?.path();
        let rel = p.strip_prefix(root).expect("below the root");
        let dst = out.join(rel);
        if p.is_dir() {
            std::fs::create_dir_all(&dst).map_err(|e| io(&dst, e))?;
            copy_tree(&p, out, root, written)?;
        } else {
            std::fs::copy(&p, &dst).map_err(|e| io(&dst, e))?;
            written.push(rel.to_string_lossy().into_owned());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cmp::Ordering::*;

    #[test]
    fn natural_order_compares_digit_runs_by_value() {
        assert_eq!(natural_cmp("img2.png", "img10.png"), Less);
        assert_eq!(natural_cmp("img10.png", "img2.png"), Greater);
        assert_eq!(natural_cmp("a/frame_0009.jpg", "a/frame_0010.jpg"), Less);
        assert_eq!(natural_cmp("x1", "x01"), Less); // equal value: fewer digits first
        assert_eq!(natural_cmp("b", "a9"), Greater);
        let mut v = vec!["f10", "f9", "f100", "f1"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["f1", "f9", "f10", "f100"]);
    }

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        a: InferArgs,
    }

    #[test]
    fn the_recipe_keeps_paths_with_quotes_colons_and_hashes_as_they_are() {
        use clap::Parser;
        let d = tempfile::tempdir().unwrap();
        let odd = d.path().join("it's: #1 \"w\" .safetensors");
        std::fs::write(&odd, b"x").unwrap();
        // The recipe `infer` writes for `--weights <odd path>` and `extra` arguments.
        let recipe = |extra: &[&str]| {
            let mut args: Vec<std::ffi::OsString> = vec![
                "infer".into(),
                d.path().into(),
                "--out".into(),
                d.path().join("out").into(),
                "--weights".into(),
                odd.clone().into(),
            ];
            args.extend(extra.iter().map(|a| a.into()));
            let text = recipe_text(&Cli::parse_from(args).a).unwrap();
            pipeline::recipe::Recipe::parse(&text, "infer.yaml", d.path()).unwrap()
        };
        let r = recipe(&[]);
        let teacher = &r.stages["teacher"].params;
        let want = std::fs::canonicalize(&odd).unwrap();
        assert_eq!(teacher["weights"], want.to_string_lossy().as_ref());
        assert_eq!(teacher["model"], "pi3");
        assert_eq!(
            r.stages.keys().collect::<Vec<_>>(),
            ["ingest", "sample", "teacher", "filter", "export"]
        );
        assert_eq!(r.stages["filter"].params["edge"], "depth");
        assert!(teacher.get("pose_refine").is_none(), "{teacher:?}");
        let r = recipe(&["--pose-refine", "photometric"]);
        assert_eq!(r.stages["teacher"].params["pose_refine"], "photometric");
    }
}
