//! COLMAP run on one sample: the binary found, the sample's images linked into one folder,
//! feature extraction, exhaustive matching and the mapper, the model registering most views
//! read back, and its poses scored ([`super::score`]).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use pipeline::stage::{Context as _, StageError, StageResult};

use super::model::{read_images_txt, RegisteredImage};
use super::score::{registered_poses, score};
use super::ColmapBaseline;
use crate::tables::eval::SampleEval;
use crate::tables::manifest_index::RowsByImage;
use crate::tables::samples::SampleRow;

/// Where `binary` resolves: a path (relative to `recipe_dir`) if it has a `/`, else the first
/// executable of that name on PATH. None when there is none.
pub fn find_binary(binary: &str, recipe_dir: &Path) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let ok = |p: &Path| {
        std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
    };
    if binary.contains('/') {
        let p = recipe_dir.join(binary);
        return ok(&p).then_some(p);
    }
    std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|d| d.join(binary))
            .find(|p| ok(p))
    })
}

/// Why a COLMAP subcommand did not succeed.
#[derive(Debug, thiserror::Error)]
pub(super) enum ColmapRunError {
    /// No such binary: the stage cannot run at all.
    #[error("COLMAP (`{binary}`) is not installed or not on PATH: install it (Debian: `apt install colmap`) or set `binary:` to its path")]
    NotInstalled {
        binary: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot run `{binary}`: {source}")]
    Spawn {
        binary: String,
        #[source]
        source: std::io::Error,
    },
    /// It ran and failed: a sample's status (the last lines of its output say why).
    #[error("`{binary} {command}` failed ({status}): {tail}")]
    Failed {
        binary: String,
        command: String,
        status: std::process::ExitStatus,
        tail: String,
    },
}

/// Runs one COLMAP subcommand; `Err` carries why (its stderr tail).
fn colmap(binary: &str, args: &[String], log: &Path) -> Result<(), ColmapRunError> {
    let out = Command::new(binary).args(args).output().map_err(|source| {
        let binary = binary.to_string();
        if source.kind() == std::io::ErrorKind::NotFound {
            ColmapRunError::NotInstalled { binary, source }
        } else {
            ColmapRunError::Spawn { binary, source }
        }
    })?;
    let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
    text += &String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .and_then(|mut f| std::io::Write::write_all(&mut f, text.as_bytes()));
    if out.status.success() {
        Ok(())
    } else {
        let tail: String = text
            .lines()
            .rev()
            .take(3)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join(" | ");
        Err(ColmapRunError::Failed {
            binary: binary.to_string(),
            command: args.first().cloned().unwrap_or_default(),
            status: out.status,
            tail,
        })
    }
}

/// A sample's outcome.
pub(super) struct Outcome {
    pub(super) eval: SampleEval,
    pub(super) registered: u32,
    pub(super) seconds: f64,
    pub(super) status: String,
}

/// The files of one sample's COLMAP run, all under its folder.
struct RunFiles {
    images: PathBuf,
    db: PathBuf,
    sparse: PathBuf,
    txt: PathBuf,
    log: PathBuf,
}

impl RunFiles {
    fn new(dir: &Path) -> RunFiles {
        RunFiles {
            images: dir.join("images"),
            db: dir.join("database.db"),
            sparse: dir.join("sparse"),
            txt: dir.join("txt"),
            log: dir.join("colmap.log"),
        }
    }
}

/// A path as a COLMAP argument.
fn arg(x: &Path) -> String {
    x.to_string_lossy().into_owned()
}

impl ColmapBaseline {
    pub(super) fn run_sample(
        &self,
        binary: &str,
        s: &SampleRow,
        gt: &dyn RowsByImage,
        dir: &Path,
    ) -> StageResult<Outcome> {
        let _ = std::fs::remove_dir_all(dir);
        let files = RunFiles::new(dir);
        let names = link_images(s, &files.images)?;
        std::fs::create_dir_all(&files.sparse).map_err(StageError::from_source)?;
        let t = Instant::now();
        let mut status = self
            .sparse_sfm(binary, &files)
            .map_err(StageError::from_source)?;
        let mut best: Vec<RegisteredImage> = Vec::new();
        if status == "ok" {
            best = largest_model(binary, &files, &mut status)?;
        }
        let seconds = t.elapsed().as_secs_f64();
        let (pred, truth) = registered_poses(s, gt, &names, &best)?;
        let registered = pred.len();
        let eval = score(s, pred, truth, &mut status)?;
        Ok(Outcome {
            eval,
            registered: registered as u32,
            seconds,
            status,
        })
    }

    /// Feature extraction, exhaustive matching and the mapper; `Ok` with the status (`ok`, or
    /// why a step failed), `Err` only when COLMAP is not installed.
    fn sparse_sfm(&self, binary: &str, files: &RunFiles) -> Result<String, ColmapRunError> {
        let gpu = if self.p.use_gpu { "1" } else { "0" };
        let steps: Vec<Vec<String>> = vec![
            vec![
                "feature_extractor".into(),
                "--database_path".into(),
                arg(&files.db),
                "--image_path".into(),
                arg(&files.images),
                "--ImageReader.single_camera".into(),
                (self.p.single_camera as u8).to_string(),
                "--SiftExtraction.use_gpu".into(),
                gpu.into(),
            ],
            vec![
                "exhaustive_matcher".into(),
                "--database_path".into(),
                arg(&files.db),
                "--SiftMatching.use_gpu".into(),
                gpu.into(),
            ],
            vec![
                "mapper".into(),
                "--database_path".into(),
                arg(&files.db),
                "--image_path".into(),
                arg(&files.images),
                "--output_path".into(),
                arg(&files.sparse),
            ],
        ];
        for step in &steps {
            match colmap(binary, step, &files.log) {
                Ok(()) => {}
                Err(e @ ColmapRunError::NotInstalled { .. }) => return Err(e),
                Err(e) => return Ok(e.to_string()),
            }
        }
        Ok("ok".to_string())
    }
}

/// Links the sample's images into `images` under unique names in view order (COLMAP reads the
/// folder); returns the names.
fn link_images(s: &SampleRow, images: &Path) -> StageResult<Vec<String>> {
    std::fs::create_dir_all(images).with_context(|| format!("`{}`", images.display()))?;
    let mut names = Vec::new();
    for (k, img) in s.images.iter().enumerate() {
        let base = Path::new(img)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("image");
        let name = format!("{k:03}_{base}");
        let src = std::fs::canonicalize(pipeline::filehash::resolve(img))
            .with_context(|| format!("sample `{}` view {k}: `{img}`", s.sample_id))?;
        std::os::unix::fs::symlink(&src, images.join(&name))
            .with_context(|| format!("`{}`", images.join(&name).display()))?;
        names.push(name);
    }
    Ok(names)
}

/// The mapper may write several models (0, 1, ...): the one registering most views, each
/// converted to text first. A failed conversion or no model at all sets `status`.
fn largest_model(
    binary: &str,
    files: &RunFiles,
    status: &mut String,
) -> StageResult<Vec<RegisteredImage>> {
    let mut best: Vec<RegisteredImage> = Vec::new();
    let mut models: Vec<PathBuf> = std::fs::read_dir(&files.sparse)
        .map(|d| {
            d.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir())
                .collect()
        })
        .unwrap_or_default();
    models.sort();
    for (i, m) in models.iter().enumerate() {
        let out = files.txt.join(i.to_string());
        std::fs::create_dir_all(&out).map_err(StageError::from_source)?;
        if let Err(e) = colmap(
            binary,
            &[
                "model_converter".into(),
                "--input_path".into(),
                arg(m),
                "--output_path".into(),
                arg(&out),
                "--output_type".into(),
                "TXT".into(),
            ],
            &files.log,
        ) {
            *status = e.to_string();
            continue;
        }
        let text = std::fs::read_to_string(out.join("images.txt"))
            .with_context(|| format!("`{}`", out.join("images.txt").display()))?;
        let imgs = read_images_txt(&text).map_err(StageError::from_source)?;
        if imgs.len() > best.len() {
            best = imgs;
        }
    }
    if models.is_empty() {
        *status = "the mapper produced no model".into();
    }
    Ok(best)
}
