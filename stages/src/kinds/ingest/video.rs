//! Manifest rows that name a video: each becomes one row per kept frame, the frames decoded by
//! ffmpeg (`crate::io::video`) into ingest's own folder of the workdir,
//! `<stage>/frames/<video content>-<sampling>/NNNNNN.png`.
//!
//! Frames are keyed by the video's content and the sampling, and a folder's `frames.json`
//! lists what it holds, so a rerun whose CSV changed (another video added) finds the other
//! videos' frames and decodes nothing of them; their rows, and so the teacher parts of their
//! scenes, stay as they were. Each part lists the frame files it uses among its stored
//! artifacts, so the commit keeps exactly the frames of the videos still in the manifest.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use pipeline::dataset::FileRecord;
use pipeline::stage::{StageContext, StageError, StageResult};
use serde::{Deserialize, Serialize};

use super::rows::Rejected;
use crate::io::video::{decode, is_video, VideoError, VideoSampling};
use crate::tables::manifest::ManifestRow;

/// What a frames folder holds (`frames.json`).
#[derive(Debug, Serialize, Deserialize)]
struct FramesIndex {
    video_content: String,
    sampling: String,
    stride: u32,
    frames: Vec<FrameEntry>,
}

#[derive(Debug, Serialize, Deserialize)]
struct FrameEntry {
    /// The frame's index in the video (see `DecodedFrame::index`).
    index: u32,
    width: u32,
    height: u32,
    file: FileRecord,
}

/// The rows of `rows` with every video row replaced by its frames' rows, the rows of videos that
/// failed (reasons for `rejected`), and the artifacts the kept frames live in.
pub(super) struct Expanded {
    pub rows: Vec<ManifestRow>,
    pub rejected: Vec<Rejected>,
    pub stored: Vec<FileRecord>,
    /// Videos decoded now, and videos whose frames were found from an earlier run.
    pub decoded: usize,
    pub reused: usize,
}

/// A row naming a video may not give what only one frame can have.
fn video_row_problem(r: &ManifestRow) -> Option<String> {
    if r.depth.is_some() || r.pose.is_some() {
        return Some(format!(
            "`{}` is a video: a video row cannot give `depth` or `pose` (they belong to one frame; extract the frames and list them as images)",
            r.image
        ));
    }
    if r.frame != u32::MAX {
        return Some(format!(
            "`{}` is a video: a video row cannot give `frame` (its frames are numbered from the video)",
            r.image
        ));
    }
    None
}

pub(super) fn expand(
    ctx: &StageContext,
    sampling: &VideoSampling,
    rows: Vec<ManifestRow>,
) -> StageResult<Expanded> {
    let mut out = Expanded {
        rows: Vec::with_capacity(rows.len()),
        rejected: Vec::new(),
        stored: Vec::new(),
        decoded: 0,
        reused: 0,
    };
    // Frames of a scene's second video follow its first's.
    let mut next_frame: HashMap<(String, String), u32> = HashMap::new();
    for r in rows {
        if !is_video(&r.image) {
            out.rows.push(r);
            continue;
        }
        let reject = |reason: String| Rejected {
            source: r.source.clone(),
            line: r.line,
            image: r.image.clone(),
            reason,
        };
        if let Some(why) = video_row_problem(&r) {
            out.rejected.push(reject(why));
            continue;
        }
        let (index, fresh) = match frames_of(ctx, sampling, &r.image) {
            Ok(x) => x,
            // Not the row's fault: no video of any row can be read.
            Err(e @ VideoError::ToolMissing { .. }) => return Err(StageError::new(e.to_string())),
            Err(e) => {
                out.rejected.push(reject(e.to_string()));
                continue;
            }
        };
        if fresh {
            out.decoded += 1;
        } else {
            out.reused += 1;
        }
        let offset = next_frame
            .entry((r.dataset.clone(), r.scene.clone()))
            .or_insert(0);
        let base = *offset;
        for f in &index.frames {
            let mut row = r.clone();
            row.image = pipeline::filehash::table_path(&f.file.key);
            row.frame = base.saturating_add(f.index);
            row.width = f.width;
            row.height = f.height;
            row.stride = index.stride;
            *offset = (*offset).max(row.frame.saturating_add(1));
            out.rows.push(row);
        }
        out.stored
            .extend(index.frames.iter().map(|f| f.file.clone()));
        out.stored.push(index_record(ctx, &index)?);
    }
    Ok(out)
}

fn folder(content: &str, tag: &str) -> String {
    // 16 hex digits (64 bits) tell a user's videos apart; the full hash is in frames.json.
    format!("frames/{}-{tag}", &content[..content.len().min(16)])
}

/// The frames of `video` under `sampling`: from an earlier run's folder when it is whole, else
/// decoded now (`true`).
fn frames_of(
    ctx: &StageContext,
    sampling: &VideoSampling,
    video: &str,
) -> Result<(FramesIndex, bool), VideoError> {
    let unreadable = |message: String| VideoError::Unreadable {
        path: video.to_string(),
        message,
    };
    let tag = sampling.tag().map_err(unreadable)?;
    let content = pipeline::filehash::hash_named(video).map_err(|e| unreadable(e.to_string()))?;
    let dir = folder(&content, &tag);
    if let Some(index) = earlier(ctx, &dir, &content, &tag) {
        return Ok((index, false));
    }
    let local = LocalVideo::open(video)?;
    let tmp = tempfile::Builder::new()
        .prefix("ott3r-frames-")
        .tempdir()
        .map_err(|e| VideoError::Io {
            path: video.to_string(),
            what: "cannot make a temporary folder".into(),
            source: e,
        })?;
    let decoded = decode(local.path(), video, sampling, tmp.path())?;
    let mut frames = Vec::with_capacity(decoded.frames.len());
    for f in &decoded.frames {
        let bytes = std::fs::read(&f.png).map_err(|e| VideoError::Io {
            path: video.to_string(),
            what: format!("cannot read the decoded frame `{}`", f.png.display()),
            source: e,
        })?;
        let (width, height) = crate::io::image::image_size(&f.png.display().to_string())
            .map_err(|e| unreadable(format!("decoded frame {}: {e}", f.index)))?;
        let file = ctx
            .put_artifact(&format!("{dir}/{:06}.png", f.index), bytes.into())
            .map_err(|e| unreadable(e.to_string()))?;
        frames.push(FrameEntry {
            index: f.index,
            width,
            height,
            file,
        });
    }
    let index = FramesIndex {
        video_content: content,
        sampling: tag,
        stride: decoded.stride,
        frames,
    };
    Ok((index, true))
}

/// The index of an earlier decode whose files are all still there, as it recorded them.
fn earlier(ctx: &StageContext, dir: &str, content: &str, tag: &str) -> Option<FramesIndex> {
    let key = format!("{}/{dir}/frames.json", ctx.stage);
    let bytes = ctx.store.get(&key).ok()??;
    let index: FramesIndex = serde_json::from_slice(&bytes).ok()?;
    if index.video_content != content || index.sampling != tag || index.frames.is_empty() {
        return None;
    }
    let listed: HashMap<String, u64> = ctx
        .store
        .list(&format!("{}/{dir}/", ctx.stage))
        .ok()?
        .into_iter()
        .map(|o| (o.key, o.size))
        .collect();
    index
        .frames
        .iter()
        .all(|f| listed.get(&f.file.key) == Some(&f.file.bytes))
        .then_some(index)
}

/// Writes `frames.json` (at once, or again when reused: the part's artifacts must name it).
fn index_record(ctx: &StageContext, index: &FramesIndex) -> StageResult<FileRecord> {
    let dir = folder(&index.video_content, &index.sampling);
    let bytes = serde_json::to_vec_pretty(index)
        .map_err(|e| StageError::new(format!("frames index: {e}")))?;
    ctx.put_artifact(&format!("{dir}/frames.json"), bytes.into())
}

/// A video as a local file ffmpeg can open: the file itself, or an object-store video copied
/// into a temporary file.
enum LocalVideo {
    Path(PathBuf),
    Copy(tempfile::NamedTempFile),
}

impl LocalVideo {
    fn open(video: &str) -> Result<LocalVideo, VideoError> {
        let resolved = pipeline::filehash::resolve(video);
        if !resolved.contains("://") {
            let p = PathBuf::from(&resolved);
            if !p.is_file() {
                return Err(VideoError::Unreadable {
                    path: video.to_string(),
                    message: "no such file".into(),
                });
            }
            return Ok(LocalVideo::Path(p));
        }
        let bytes = crate::io::image::read_bytes(video).map_err(|e| VideoError::Unreadable {
            path: video.to_string(),
            message: e.to_string(),
        })?;
        let ext = video.rsplit('.').next().unwrap_or("mp4");
        let mut f = tempfile::Builder::new()
            .suffix(&format!(".{ext}"))
            .tempfile()
            .map_err(|e| VideoError::Io {
                path: video.to_string(),
                what: "cannot make a temporary file".into(),
                source: e,
            })?;
        std::io::Write::write_all(&mut f, &bytes).map_err(|e| VideoError::Io {
            path: video.to_string(),
            what: "cannot copy it to a temporary file".into(),
            source: e,
        })?;
        Ok(LocalVideo::Copy(f))
    }
    fn path(&self) -> &Path {
        match self {
            LocalVideo::Path(p) => p,
            LocalVideo::Copy(f) => f.path(),
        }
    }
}

/// The videos a CSV names (resolved as its rows are), for the part key: a changed video must
/// change its CSV's part. Reading the CSV is skipped when no video extension occurs in it.
pub(super) fn videos_named(csv: &Path, display: &str) -> Vec<String> {
    let Ok(bytes) = std::fs::read(csv) else {
        return Vec::new();
    };
    let lower = String::from_utf8_lossy(&bytes).to_ascii_lowercase();
    if !crate::io::video::VIDEO_EXTENSIONS
        .iter()
        .any(|e| lower.contains(&format!(".{e}")))
    {
        return Vec::new();
    }
    let (mut raw, mut unknown) = (Vec::new(), Vec::new());
    if super::csv::read_csv(csv, display, false, &mut raw, &mut unknown).is_err() {
        return Vec::new();
    }
    let mut v: Vec<String> = raw
        .iter()
        .filter_map(|r| r.get("image"))
        .filter(|i| is_video(i))
        .map(|i| super::csv::resolve(i, &raw[0].base))
        .collect();
    v.sort();
    v.dedup();
    v
}
