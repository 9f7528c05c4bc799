//! Video files as sequences of frames, decoded by the `ffmpeg` program (as `colmap`, an
//! external tool: Debian's `ffmpeg` package; `OTT3R_FFMPEG` / `OTT3R_FFPROBE` name other
//! binaries).
//!
//! A decode is strict, because a silently short scene is worse than a failed one: ffmpeg runs
//! at `-v error`, and any message it prints there (a truncated file's "partial file", "File
//! ended prematurely", a corrupt packet) fails the video; so does a frame count well below what
//! the container's header announces (a file cut inside its data, which some demuxers pass
//! quietly), and a video that yields no frame.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// File extensions taken as videos wherever images are taken.
pub const VIDEO_EXTENSIONS: &[&str] = &["mp4", "mov", "mkv", "webm"];

/// Whether `path` names a video (by its extension, case-insensitive).
pub fn is_video(path: &str) -> bool {
    let name = path.rsplit(['/', '\\']).next().unwrap_or(path);
    name.rsplit_once('.')
        .is_some_and(|(_, ext)| VIDEO_EXTENSIONS.contains(&ext.to_ascii_lowercase().as_str()))
}

/// Which frames of a video become images (the `video:` param of `ingest`, `ott3r init` and
/// `ott3r infer --every / --fps`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VideoSampling {
    /// Keep every k-th decoded frame, starting with the first. Default 10 (pi3's own example
    /// reads a video at an interval of 10). Give `every` or `fps`, not both.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every: Option<u32>,
    /// Keep this many frames per second of video instead (ffmpeg's `fps` filter: evenly in
    /// time, whatever the source rate). Default: `every`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fps: Option<f64>,
    /// Shrink frames whose longer side exceeds this many pixels (aspect kept; never enlarged).
    /// Default: the video's own size. pi3 and the students read at most 518 pixels a side, so
    /// `max_side: 1024` keeps a 4K phone video's frames a sixteenth of the size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_side: Option<u32>,
}

/// The interval pi3's example reads videos at.
pub const DEFAULT_EVERY: u32 = 10;

/// [`VideoSampling`] checked: one way of picking frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameStep {
    Every(u32),
    Fps(f64),
}

impl VideoSampling {
    /// The frame rule, or what is wrong with the param (`every: 0`, both given, a bad rate).
    pub fn step(&self) -> Result<FrameStep, String> {
        match (self.every, self.fps) {
            (Some(_), Some(_)) => Err("give `every` or `fps`, not both".into()),
            (Some(0), None) => Err("`every` must be at least 1".into()),
            (Some(k), None) => Ok(FrameStep::Every(k)),
            (None, Some(f)) if !(f.is_finite() && f > 0.0) => {
                Err(format!("`fps` must be a positive number, not {f}"))
            }
            (None, Some(f)) => Ok(FrameStep::Fps(f)),
            (None, None) => Ok(FrameStep::Every(DEFAULT_EVERY)),
        }
    }
    /// What the sampling is, as a file-name-safe tag (`every10`, `fps2.5-max1024`): frames of
    /// one video under two samplings live side by side.
    pub fn tag(&self) -> Result<String, String> {
        let mut t = match self.step()? {
            FrameStep::Every(k) => format!("every{k}"),
            FrameStep::Fps(f) => format!("fps{f}"),
        };
        if let Some(m) = self.max_side {
            if m == 0 {
                return Err("`max_side` must be at least 1".into());
            }
            t.push_str(&format!("-max{m}"));
        }
        Ok(t)
    }
}

/// Why a video gave no frames.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("`{program}` (ffmpeg) is not installed or not on PATH: install it (Debian / Ubuntu: `apt install ffmpeg`; macOS: `brew install ffmpeg`) or set {env} to its path")]
    ToolMissing { program: String, env: &'static str },
    #[error("video `{path}`: {message}")]
    Unreadable { path: String, message: String },
    #[error("video `{path}`: no frames decoded (an empty or truncated file?)")]
    NoFrames { path: String },
    #[error("video `{path}`: decoded {got} frames, its header announces about {expected}: the file is truncated or damaged")]
    Short {
        path: String,
        got: usize,
        expected: usize,
    },
    #[error("video `{path}`: {what}: {source}")]
    Io {
        path: String,
        what: String,
        source: std::io::Error,
    },
}

/// One decoded frame: its index in the video's own frame sequence (for `fps` sampling, the
/// output index) and the PNG it was written to.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    pub index: u32,
    pub png: PathBuf,
}

/// A video's frames under one sampling, as PNGs in a folder the caller owns.
#[derive(Debug, Clone)]
pub struct Decoded {
    pub frames: Vec<DecodedFrame>,
    /// Source frames per kept frame (the manifest's `stride`): `every`, or for `fps` the
    /// source rate over the kept rate, rounded, at least 1.
    pub stride: u32,
}

fn program(env: &'static str, default: &str) -> String {
    std::env::var(env)
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| default.to_string())
}

/// Runs `cmd`; a program that cannot be started is [`VideoError::ToolMissing`].
fn output(
    mut cmd: Command,
    prog: &str,
    env: &'static str,
    path: &str,
) -> Result<std::process::Output, VideoError> {
    cmd.stdin(Stdio::null());
    cmd.output().map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            VideoError::ToolMissing {
                program: prog.to_string(),
                env,
            }
        } else {
            VideoError::Io {
                path: path.to_string(),
                what: format!("cannot run `{prog}`"),
                source: e,
            }
        }
    })
}

/// ffmpeg's complaint, shortened: its lines without the `[demuxer @ 0xADDRESS]` prefixes (an
/// address differs on every run, and the message lands in the `rejected` table), each said
/// once, the first three.
fn complaint(stderr: &[u8]) -> String {
    let text = String::from_utf8_lossy(stderr);
    let mut lines: Vec<&str> = Vec::new();
    for l in text.lines() {
        let mut l = l.trim();
        if l.starts_with('[') {
            if let Some(end) = l.find(']').filter(|&e| l[..e].contains(" @ 0x")) {
                l = l[end + 1..].trim();
            }
        }
        if !l.is_empty() && !lines.contains(&l) {
            lines.push(l);
        }
    }
    let mut msg = lines.iter().take(3).copied().collect::<Vec<_>>().join("; ");
    if lines.len() > 3 {
        msg.push_str(&format!(" (and {} more)", lines.len() - 3));
    }
    msg
}

/// What the container's header says of the first video stream.
struct Probe {
    /// Frames per second (`avg_frame_rate`), when known.
    rate: Option<f64>,
    /// Frames in the stream (`nb_frames`, or duration x rate), when known.
    frames: Option<f64>,
    /// Width and height of its frames.
    size: Option<(u32, u32)>,
}

fn ratio(s: &str) -> Option<f64> {
    let (a, b) = s.split_once('/').unwrap_or((s, "1"));
    let (a, b) = (a.trim().parse::<f64>().ok()?, b.trim().parse::<f64>().ok()?);
    (b > 0.0 && a > 0.0).then_some(a / b)
}

fn probe(video: &Path, shown: &str) -> Result<Probe, VideoError> {
    let prog = program("OTT3R_FFPROBE", "ffprobe");
    let mut cmd = Command::new(&prog);
    cmd.args(["-v", "error", "-select_streams", "v:0", "-show_entries"])
        .arg("stream=avg_frame_rate,nb_frames,duration,width,height:format=duration")
        .args(["-of", "json"])
        .arg(video);
    let out = output(cmd, &prog, "OTT3R_FFPROBE", shown)?;
    if !out.status.success() || !out.stderr.is_empty() {
        return Err(VideoError::Unreadable {
            path: shown.to_string(),
            message: format!("not a video ffprobe can read: {}", complaint(&out.stderr)),
        });
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| VideoError::Unreadable {
            path: shown.to_string(),
            message: format!("ffprobe printed no JSON ({e})"),
        })?;
    let Some(stream) = v["streams"].get(0) else {
        return Err(VideoError::Unreadable {
            path: shown.to_string(),
            message: "no video stream".into(),
        });
    };
    let num = |x: &serde_json::Value| x.as_str().and_then(|s| s.parse::<f64>().ok());
    let rate = stream["avg_frame_rate"].as_str().and_then(ratio);
    let duration = num(&stream["duration"]).or_else(|| num(&v["format"]["duration"]));
    let frames = num(&stream["nb_frames"]).or_else(|| Some(duration? * rate?));
    let dim = |k: &str| stream[k].as_u64().map(|x| x as u32);
    let size = dim("width").zip(dim("height"));
    Ok(Probe { rate, frames, size })
}

/// The size of `video`'s frames, after checking that ffprobe reads it and finds a video stream
/// with frames in it (`ott3r init` fails on a bad video before anything runs).
pub fn frame_size(video: &Path) -> Result<(u32, u32), VideoError> {
    let shown = video.display().to_string();
    let p = probe(video, &shown)?;
    if p.frames.is_some_and(|n| n < 1.0) {
        return Err(VideoError::NoFrames { path: shown });
    }
    match p.size {
        Some((w, h)) if w > 0 && h > 0 => Ok((w, h)),
        _ => Err(VideoError::NoFrames { path: shown }),
    }
}

/// Decodes the frames of `video` that `sampling` keeps into `dir` (which must exist and be
/// empty) as `NNNNNN.png`, numbered by [`DecodedFrame::index`]. `shown` is how messages name
/// the video.
pub fn decode(
    video: &Path,
    shown: &str,
    sampling: &VideoSampling,
    dir: &Path,
) -> Result<Decoded, VideoError> {
    let bad = |m: String| VideoError::Unreadable {
        path: shown.to_string(),
        message: m,
    };
    let step = sampling.step().map_err(bad)?;
    let probe = probe(video, shown)?;
    let mut filters = Vec::new();
    match step {
        FrameStep::Every(k) => filters.push(format!("select=not(mod(n\\,{k}))")),
        FrameStep::Fps(f) => filters.push(format!("fps={f}")),
    }
    if let Some(m) = sampling.max_side {
        filters.push(format!(
            "scale=w='min({m},iw)':h='min({m},ih)':force_original_aspect_ratio=decrease"
        ));
    }
    let prog = program("OTT3R_FFMPEG", "ffmpeg");
    let mut cmd = Command::new(&prog);
    cmd.args(["-v", "error", "-nostdin", "-i"])
        .arg(video)
        .arg("-vf")
        .arg(filters.join(","))
        // Every selected frame once, no duplicates to fill a constant rate.
        .args(["-fps_mode", "vfr", "-start_number", "0"])
        .arg(dir.join("%06d.png"));
    let out = output(cmd, &prog, "OTT3R_FFMPEG", shown)?;
    if !out.status.success() || !out.stderr.is_empty() {
        let mut message = complaint(&out.stderr);
        if message.is_empty() {
            message = format!("ffmpeg failed ({})", out.status);
        }
        return Err(bad(format!(
            "ffmpeg could not decode it whole (truncated or damaged?): {message}"
        )));
    }
    let mut names: Vec<(u32, PathBuf)> = std::fs::read_dir(dir)
        .map_err(|e| VideoError::Io {
            path: shown.to_string(),
            what: format!("cannot list `{}`", dir.display()),
            source: e,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| {
            let n = p.file_stem()?.to_str()?.parse::<u32>().ok()?;
            Some((n, p))
        })
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(VideoError::NoFrames {
            path: shown.to_string(),
        });
    }
    let (stride, expected) = match step {
        FrameStep::Every(k) => (k, probe.frames.map(|n| (n / k as f64).ceil())),
        FrameStep::Fps(f) => (
            probe
                .rate
                .map(|r| (r / f).round().max(1.0) as u32)
                .unwrap_or(1),
            probe
                .frames
                .zip(probe.rate)
                .map(|(n, r)| (n / r * f).floor()),
        ),
    };
    // Headers round durations and variable-rate phone videos drift: a tenth short (and one
    // frame) is the container's imprecision, more is missing data.
    if let Some(e) = expected {
        if (names.len() as f64) < 0.9 * e - 1.0 {
            return Err(VideoError::Short {
                path: shown.to_string(),
                got: names.len(),
                expected: e as usize,
            });
        }
    }
    let frames = names
        .into_iter()
        .map(|(n, png)| DecodedFrame {
            index: match step {
                FrameStep::Every(k) => n.saturating_mul(k),
                FrameStep::Fps(_) => n,
            },
            png,
        })
        .collect();
    Ok(Decoded { frames, stride })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn videos_are_told_by_their_extension() {
        assert!(is_video("/a/walk.MP4"));
        assert!(is_video("s3://b/x/y.webm"));
        assert!(is_video("clip.mkv") && is_video("c.mov"));
        assert!(!is_video("/a/mp4/frame.png"));
        assert!(!is_video("mp4"));
    }

    #[test]
    fn sampling_is_one_rule_with_a_tag() {
        let s = VideoSampling::default();
        assert_eq!(s.step(), Ok(FrameStep::Every(DEFAULT_EVERY)));
        assert_eq!(s.tag().unwrap(), "every10");
        let s = VideoSampling {
            fps: Some(2.5),
            max_side: Some(1024),
            ..Default::default()
        };
        assert_eq!(s.tag().unwrap(), "fps2.5-max1024");
        let both = VideoSampling {
            every: Some(3),
            fps: Some(1.0),
            max_side: None,
        };
        assert!(both.step().unwrap_err().contains("not both"));
        let zero = VideoSampling {
            every: Some(0),
            ..Default::default()
        };
        assert!(zero.step().is_err());
        let nan = VideoSampling {
            fps: Some(f64::NAN),
            ..Default::default()
        };
        assert!(nan.step().is_err());
    }

    #[test]
    fn complaints_lose_their_addresses_and_repeats() {
        let err = b"[NULL @ 0x55d166e41a40] Invalid NAL unit size (265 > 101).\n\
[mov,mp4,m4a @ 0x55d1] stream 0, offset 0x136c: partial file\n\
[mov,mp4,m4a @ 0x66e2] stream 0, offset 0x136c: partial file\n\
File ended prematurely\n[x] kept\nfifth\n";
        assert_eq!(
            complaint(err),
            "Invalid NAL unit size (265 > 101).; stream 0, offset 0x136c: partial file; File ended prematurely (and 2 more)"
        );
    }

    #[test]
    fn a_missing_program_names_the_install() {
        let e = output(
            Command::new("/nonexistent/ffmpeg-for-a-test"),
            "/nonexistent/ffmpeg-for-a-test",
            "OTT3R_FFMPEG",
            "v.mp4",
        )
        .unwrap_err();
        let m = e.to_string();
        assert!(
            m.contains("apt install ffmpeg") && m.contains("OTT3R_FFMPEG"),
            "{m}"
        );
    }
}
