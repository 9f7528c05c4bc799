//! The Guide's walkthrough (`docs/guide/walkthrough.md`), run as printed: every line that starts
//! with `ott3r ` in its ```` ```sh ```` blocks, in order, on a set this test makes (two short
//! videos encoded by ffmpeg from synthetic frames, and a folder of images). ```` ```bash ````
//! blocks are the full-size commands that take hours: not run.
//!
//! What the test changes in a command, and why:
//! - `~` is the test's folder (the user's home in the Guide): `~/footage` is the generated set,
//!   `~/weights/pi3/model.safetensors` the golden tiny pi3 (random weights of the real
//!   architecture at a 64-wide size: the released 959M model is not in the repository) with its
//!   point head made smooth ([`smooth_point_head`]). Random weights give every pixel its own
//!   random depth, which the depth-edge filter rightly drops whole, and a cache with no pixel
//!   left trains nothing; real pi3 depth is smooth.
//! - `init` gets `--config` for that tiny model's sizes, as the Guide says to do for weights of
//!   another size than the released pi3's.

use std::path::Path;
use std::process::Command;

use crate::common::{ok, ott3r, repo_root, stdout};

/// Splits a command line as a POSIX shell would for the Guide's commands: words, and
/// double-quoted strings without escapes.
fn words(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut any = false;
    for c in line.chars() {
        match c {
            '"' => {
                quoted = !quoted;
                any = true;
            }
            c if c.is_whitespace() && !quoted => {
                if any {
                    out.push(std::mem::take(&mut cur));
                    any = false;
                }
            }
            c => {
                cur.push(c);
                any = true;
            }
        }
    }
    assert!(!quoted, "unbalanced quotes in `{line}`");
    if any {
        out.push(cur);
    }
    out
}

/// The `ott3r` commands of the page's ```` ```sh ```` blocks, in order.
fn commands(page: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_sh = false;
    for line in page.lines() {
        let t = line.trim();
        if let Some(info) = t.strip_prefix("```") {
            in_sh = !in_sh && info.trim() == "sh";
            continue;
        }
        if in_sh && t.starts_with("ott3r ") {
            out.push(t.to_string());
        }
    }
    out
}

/// Copies the pi3 weights `src` to `dst` with the point head's projection replaced: weight 0,
/// bias putting each 14x14 patch's pixels on a grid of rays at depth 1 (channels
/// `c * 196 + i * 14 + j` of the pixel shuffle: x, y, log-depth). Every other tensor is kept.
fn smooth_point_head(src: &Path, dst: &Path) {
    let mut b = std::fs::read(src).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    let range = |name: &str| {
        let t = &header[name];
        assert_eq!(t["dtype"], "F32", "{name}");
        let o = t["data_offsets"].as_array().unwrap();
        let (lo, hi) = (
            o[0].as_u64().unwrap() as usize,
            o[1].as_u64().unwrap() as usize,
        );
        (8 + n + lo, 8 + n + hi)
    };
    let (lo, hi) = range("point_head.proj.weight");
    b[lo..hi].fill(0);
    let (lo, hi) = range("point_head.proj.bias");
    assert_eq!(hi - lo, 588 * 4, "3 channels x 14 x 14");
    for c in 0..3 {
        for i in 0..14 {
            for j in 0..14 {
                let v: f32 = match c {
                    0 => (j as f32 - 6.5) / 14.0,
                    1 => (i as f32 - 6.5) / 14.0,
                    _ => 0.0,
                };
                let at = lo + 4 * (c * 196 + i * 14 + j);
                b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
    }
    std::fs::write(dst, b).unwrap();
}

/// Frames of a synthetic scene (the `synthetic` kind's renders) as a 10 fps H.264 video.
fn encode(frames: &Path, video: &Path) {
    let o = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-framerate", "10", "-i"])
        .arg(frames.join("%04d.png"))
        .args(["-pix_fmt", "yuv420p", "-c:v", "libx264"])
        .arg(video)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn guide_walkthrough_runs_as_printed() {
    if !crate::video::ffmpeg_ready() {
        return;
    }
    let page = std::fs::read_to_string(repo_root().join("docs/guide/walkthrough.md")).unwrap();
    let cmds = commands(&page);
    assert!(
        cmds.first().is_some_and(|c| c.starts_with("ott3r init"))
            && cmds.iter().any(|c| c.starts_with("ott3r run"))
            && cmds.iter().any(|c| c.starts_with("ott3r query")),
        "the walkthrough should init, run and query: {cmds:?}"
    );
    let home = tempfile::tempdir().unwrap();
    let h = home.path();
    // Three synthetic scenes: two become videos, one a folder of images.
    std::fs::write(
        h.join("frames.yaml"),
        "name: frames\nworkdir: frames\nseed: 3\nstages:\n  synthetic:\n    kind: synthetic\n    with: {scenes: 3, frames: 24, width: 112, height: 84, kinds: [room]}\n",
    )
    .unwrap();
    ok(ott3r(h, &["run", "frames.yaml"]));
    let scenes: Vec<_> = {
        let mut v: Vec<_> = std::fs::read_dir(h.join("frames/synthetic/scenes"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    assert_eq!(scenes.len(), 3);
    let footage = h.join("footage");
    std::fs::create_dir_all(footage.join("aisle")).unwrap();
    encode(&scenes[0].join("rgb"), &footage.join("walk.mp4"));
    encode(&scenes[1].join("rgb"), &footage.join("yard.mp4"));
    for e in std::fs::read_dir(scenes[2].join("rgb")).unwrap() {
        let p = e.unwrap().path();
        let name = format!("img{}", p.file_name().unwrap().to_string_lossy());
        std::fs::copy(&p, footage.join("aisle").join(name)).unwrap();
    }
    let golden = repo_root().join("tests/golden/pi3_tiny");
    std::fs::create_dir_all(h.join("weights/pi3")).unwrap();
    smooth_point_head(
        &golden.join("weights.safetensors"),
        &h.join("weights/pi3/model.safetensors"),
    );
    let home_s = h.to_string_lossy().into_owned();
    for cmd in &cmds {
        let mut args = words(&cmd.replace('~', &home_s));
        assert_eq!(args.remove(0), "ott3r");
        if args[0] == "init" {
            args.push("--config".into());
            args.push(golden.join("config.json").to_string_lossy().into_owned());
        }
        let argv: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = ott3r(h, &argv);
        assert!(
            o.status.success(),
            "`{cmd}` failed:\n{}\n{}",
            stdout(&o),
            String::from_utf8_lossy(&o.stderr)
        );
        if args[0] == "init" {
            // What the Guide shows init printing.
            let printed = stdout(&o);
            for line in printed.lines().filter(|l| !l.starts_with("wrote")) {
                assert!(
                    page.contains(line.trim()),
                    "init printed `{line}`, the Guide does not show it"
                );
            }
        }
    }
    let report = h.join("warehouse/work/footage/report/report.md");
    let text = std::fs::read_to_string(&report)
        .unwrap_or_else(|e| panic!("no report at {}: {e}", report.display()));
    assert!(
        text.contains("Learning curves") && text.contains("Reconstructions"),
        "{text}"
    );
    assert!(h.join("warehouse/work/footage/export").is_dir());
}

#[test]
fn the_command_splitter_keeps_quoted_sql_whole() {
    assert_eq!(
        words("ott3r query r.yaml \"SELECT a, b FROM t\" --format csv"),
        [
            "ott3r",
            "query",
            "r.yaml",
            "SELECT a, b FROM t",
            "--format",
            "csv"
        ]
    );
    let page = "text\n```sh\nott3r a\n```\n```bash\nott3r b\n```\n```sh\nott3r c\n```\n";
    assert_eq!(commands(page), ["ott3r a", "ott3r c"]);
}
