//! Videos wherever images are taken: manifest rows naming a video become one row per kept frame,
//! decoded by the `ffmpeg` program into ingest's folder, keyed by the video's content; bad videos
//! are named errors (or `rejected` rows); `ott3r init` and `ott3r infer` take videos too.
//! Needs `ffmpeg` and `ffprobe` on PATH (`.ci/run` installs Debian's `ffmpeg`); without them
//! each test says it is skipped.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{fails, ok, ott3r, ott3r_env, query_csv, stderr};

pub fn ffmpeg_ready() -> bool {
    let works = |p: &str| {
        Command::new(p)
            .arg("-version")
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if works("ffmpeg") && works("ffprobe") {
        return true;
    }
    eprintln!("skipped: ffmpeg / ffprobe are not installed (Debian: apt install ffmpeg)");
    false
}

/// A `seconds`-long 10 fps 112x84 H.264 test pattern; `offset` shifts the pattern (another
/// video's content).
pub fn make_video(path: &Path, seconds: u32, offset: u32) {
    let src = format!("testsrc=size=112x84:rate=10:duration={seconds},hue=h={offset}");
    let o = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-f", "lavfi", "-i", &src])
        .args([
            "-pix_fmt",
            "yuv420p",
            "-c:v",
            "libx264",
            "-movflags",
            "+faststart",
        ])
        .arg(path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The first two thirds of `src`: a cut inside the data (the header still announces all of it).
fn truncated_copy(src: &Path, dst: &Path) {
    let b = std::fs::read(src).unwrap();
    std::fs::write(dst, &b[..b.len() * 2 / 3]).unwrap();
}

const RECIPE: &str = "name: v\nworkdir: work\nstages:\n  ingest:\n    kind: ingest\n    inputs: {manifest: m.csv}\n    with:\n      video: {every: 5}\n";

fn setup() -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().to_path_buf();
    std::fs::create_dir(dir.join("clips")).unwrap();
    make_video(&dir.join("clips/walk.mp4"), 3, 0);
    make_video(&dir.join("clips/yard.mp4"), 2, 90);
    std::fs::write(
        dir.join("m.csv"),
        "image,scene,dataset\nclips/walk.mp4,walk,site\nclips/yard.mp4,yard,site\n",
    )
    .unwrap();
    std::fs::write(dir.join("r.yaml"), RECIPE).unwrap();
    (d, dir)
}

#[test]
fn video_rows_become_frames_and_a_rerun_decodes_only_the_changed_video() {
    if !ffmpeg_ready() {
        return;
    }
    let (_d, dir) = setup();
    let first = ott3r(&dir, &["run", "r.yaml"]);
    let log = stderr(&first);
    ok(first);
    assert!(log.contains("2 video(s) decoded, 0 found"), "{log}");
    // 30 frames at every 5th: 0, 5, ..., 25; 20 frames: 0, ..., 15. `stride` says 5.
    let rows = query_csv(
        &dir,
        "SELECT scene, count(*) AS n, min(frame) AS lo, max(frame) AS hi, min(stride) AS s, max(width) AS w FROM ingest GROUP BY scene ORDER BY scene",
    );
    assert_eq!(
        rows,
        "scene,n,lo,hi,s,w\nwalk,6,0,25,5,112\nyard,4,0,15,5,112\n"
    );
    // Frames live in the workdir under the video's content hash.
    let walk = query_csv(
        &dir,
        "SELECT image FROM ingest WHERE scene = 'walk' ORDER BY frame",
    );
    let first_frame = walk.lines().nth(1).unwrap();
    assert!(
        first_frame.starts_with("ingest/frames/") && first_frame.ends_with("-every5/000000.png"),
        "{walk}"
    );
    assert!(dir.join("work").join(first_frame).is_file());
    // Nothing changed: fresh, nothing decoded.
    let again = ott3r(&dir, &["run", "r.yaml"]);
    let log = stderr(&again);
    ok(again);
    assert!(log.contains("nothing to do"), "{log}");
    // A changed video: only it is decoded again; the other scene's rows are what they were.
    make_video(&dir.join("clips/yard.mp4"), 3, 180);
    let changed = ott3r(&dir, &["run", "r.yaml"]);
    let log = stderr(&changed);
    ok(changed);
    assert!(log.contains("1 video(s) decoded, 1 found"), "{log}");
    let walk_after = query_csv(
        &dir,
        "SELECT image FROM ingest WHERE scene = 'walk' ORDER BY frame",
    );
    assert_eq!(walk, walk_after);
    let yard = query_csv(
        &dir,
        "SELECT count(*) AS n FROM ingest WHERE scene = 'yard'",
    );
    assert_eq!(yard, "n\n6\n");
    // The old video's frames are gone with the commit; the kept ones are listed.
    let folders: Vec<String> = std::fs::read_dir(dir.join("work/ingest/frames"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(folders.len(), 2, "{folders:?}");
}

#[test]
fn bad_videos_are_named_errors_or_rejected_rows() {
    if !ffmpeg_ready() {
        return;
    }
    let (_d, dir) = setup();
    truncated_copy(&dir.join("clips/walk.mp4"), &dir.join("clips/cut.mp4"));
    std::fs::write(dir.join("clips/empty.mp4"), b"").unwrap();
    // A file with sound and no picture.
    let o = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-y",
            "-f",
            "lavfi",
            "-i",
            "sine=duration=1",
            "-c:a",
            "aac",
        ])
        .arg(dir.join("clips/sound.mp4"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(
        dir.join("m.csv"),
        "image,scene,dataset\nclips/walk.mp4,walk,site\nclips/cut.mp4,cut,site\nclips/empty.mp4,empty,site\nclips/sound.mp4,sound,site\nclips/gone.mp4,gone,site\n",
    )
    .unwrap();
    let e = fails(ott3r(&dir, &["run", "r.yaml"]));
    assert!(e.contains("4 bad rows"), "{e}");
    for (line, name, why) in [
        (3, "cut.mp4", "truncated or damaged"),
        (4, "empty.mp4", "not a video ffprobe can read"),
        (5, "sound.mp4", "no video stream"),
        (6, "gone.mp4", "does not exist"),
    ] {
        let at = format!("m.csv:{line}: video `");
        let row = e
            .lines()
            .find(|l| l.contains(&at))
            .unwrap_or_else(|| panic!("no line for {name}:\n{e}"));
        assert!(row.contains(name) && row.contains(why), "{row}");
        // Messages are the same on every run: no ffmpeg context addresses in them.
        assert!(!row.contains(" @ 0x"), "{row}");
    }
    // `on_error: skip`: the good video is ingested, the others are rows of `rejected`.
    std::fs::write(
        dir.join("r.yaml"),
        format!("{RECIPE}      on_error: skip\n"),
    )
    .unwrap();
    ok(ott3r(&dir, &["run", "r.yaml"]));
    let n = query_csv(&dir, "SELECT count(*) AS n, min(scene) AS s FROM ingest");
    assert_eq!(n, "n,s\n6,walk\n");
    let rej = query_csv(&dir, "SELECT line FROM \"ingest.rejected\" ORDER BY line");
    assert_eq!(rej, "line\n3\n4\n5\n6\n");
    // A video row cannot carry one frame's depth or pose.
    std::fs::write(
        dir.join("m.csv"),
        "image,scene,dataset,depth\nclips/walk.mp4,walk,site,d.png\n",
    )
    .unwrap();
    let e = fails(ott3r(
        &dir,
        &["run", "r.yaml", "--set", "ingest.on_error=fail"],
    ));
    assert!(e.contains("cannot give `depth` or `pose`"), "{e}");
}

#[test]
fn without_ffmpeg_the_error_names_the_install() {
    if !ffmpeg_ready() {
        return;
    }
    let (_d, dir) = setup();
    let e = fails(ott3r_env(
        &dir,
        &["run", "r.yaml"],
        &[
            ("OTT3R_FFPROBE", "/nonexistent/ffprobe"),
            ("OTT3R_FFMPEG", "/nonexistent/ffmpeg"),
        ],
    ));
    assert!(
        e.contains("`/nonexistent/ffprobe` (ffmpeg) is not installed")
            && e.contains("apt install ffmpeg"),
        "{e}"
    );
    // Nothing was committed by the failed run.
    assert!(!dir.join("work/ingest/_stage.json").exists());
}

#[test]
fn a_bad_video_sampling_is_a_param_error() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("m.csv"), "image,scene,dataset\n").unwrap();
    std::fs::write(
        d.path().join("r.yaml"),
        RECIPE.replace("{every: 5}", "{every: 5, fps: 2}"),
    )
    .unwrap();
    let e = fails(ott3r(d.path(), &["run", "r.yaml"]));
    assert!(e.contains("video") && e.contains("not both"), "{e}");
}

#[test]
fn init_refuses_folders_without_scenes_naming_what_is_there() {
    let d = tempfile::tempdir().unwrap();
    let empty = d.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = fails(ott3r(d.path(), &["init", "empty", "-o", "out"]));
    assert!(
        e.contains("`empty` holds no images") && e.contains("it is empty"),
        "{e}"
    );
    let docs = d.path().join("docs");
    std::fs::create_dir(&docs).unwrap();
    std::fs::write(docs.join("notes.pdf"), b"%PDF").unwrap();
    std::fs::write(docs.join("list.txt"), b"x").unwrap();
    let e = fails(ott3r(d.path(), &["init", "docs", "-o", "out"]));
    assert!(
        e.contains("2 other file(s)") && e.contains("notes.pdf"),
        "{e}"
    );
    // A corrupt image is named.
    let bad = d.path().join("bad/scene1");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("0001.png"), b"not a png").unwrap();
    let e = fails(ott3r(d.path(), &["init", "bad", "-o", "out"]));
    assert!(e.contains("0001.png"), "{e}");
    assert!(!d.path().join("out/bad.yaml").exists());
}

#[test]
fn init_names_a_video_without_frames_and_a_missing_ffmpeg() {
    if !ffmpeg_ready() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("footage");
    std::fs::create_dir(&f).unwrap();
    make_video(&f.join("walk.mp4"), 1, 0);
    std::fs::write(f.join("broken.mov"), b"\0\0\0\x18ftypqt  ").unwrap();
    let e = fails(ott3r(d.path(), &["init", "footage", "-o", "out"]));
    assert!(e.contains("broken.mov"), "{e}");
    std::fs::remove_file(f.join("broken.mov")).unwrap();
    let e = fails(ott3r_env(
        d.path(),
        &["init", "footage", "-o", "out"],
        &[("OTT3R_FFPROBE", "/nonexistent/ffprobe")],
    ));
    assert!(e.contains("apt install ffmpeg"), "{e}");
}

#[test]
fn init_writes_a_manifest_and_a_recipe_run_accepts() {
    if !ffmpeg_ready() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("footage");
    std::fs::create_dir_all(f.join("aisle")).unwrap();
    make_video(&f.join("walk.mp4"), 2, 0);
    make_video(&f.join("yard.MOV"), 2, 60);
    // A folder of images: two frames taken from a third video.
    let tmp = d.path().join("aisle.mp4");
    make_video(&tmp, 1, 120);
    let o = Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(&tmp)
        .args(["-frames:v", "3"])
        .arg(f.join("aisle/img%02d.png"))
        .output()
        .unwrap();
    assert!(o.status.success());
    let out = ok(ott3r(
        d.path(),
        &["init", "footage", "-o", "dom", "--every", "4"],
    ));
    assert!(
        out.contains("3 scenes (2 videos, 1 image folders), 1 held out; teacher pi3"),
        "{out}"
    );
    let csv = std::fs::read_to_string(d.path().join("dom/footage.csv")).unwrap();
    assert_eq!(
        csv,
        "image,scene,split\n../footage/aisle/img01.png,aisle,train\n../footage/aisle/img02.png,aisle,train\n../footage/aisle/img03.png,aisle,train\n../footage/walk.mp4,walk,train\n../footage/yard.MOV,yard,test\n"
    );
    let recipe = std::fs::read_to_string(d.path().join("dom/footage.yaml")).unwrap();
    assert!(recipe.contains("video: {every: 4}"), "{recipe}");
    assert!(
        recipe.contains("weights: /path/to/pi3/model.safetensors"),
        "{recipe}"
    );
    // The recipe plans as it is (its placeholder weights are named when the teacher runs).
    let dag = ok(ott3r(d.path(), &["dag", "dom/footage.yaml"]));
    assert!(dag.contains("teacher") && dag.contains("report"), "{dag}");
    // The manifest part runs: frames of both videos, the images as they are.
    ok(ott3r(
        d.path(),
        &["run", "dom/footage.yaml", "--only", "ingest"],
    ));
    let rows = ok(ott3r(
        d.path(),
        &[
            "query",
            "dom/footage.yaml",
            "SELECT scene, split, count(*) AS n FROM ingest GROUP BY scene, split ORDER BY scene",
            "--format",
            "csv",
        ],
    ));
    assert_eq!(
        rows,
        "scene,split,n\naisle,train,3\nwalk,train,5\nyard,test,5\n"
    );
    // A second init of the same name does not overwrite without --force.
    let e = fails(ott3r(d.path(), &["init", "footage", "-o", "dom"]));
    assert!(e.contains("--force"), "{e}");
}

#[test]
fn infer_takes_a_video_and_a_rerun_decodes_nothing() {
    if !ffmpeg_ready() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    make_video(&d.path().join("walk.mp4"), 3, 0);
    let args = [
        "infer",
        "walk.mp4",
        "-o",
        "out",
        "--model",
        "student",
        "--preset",
        "tiny",
        "--resolution",
        "70x42",
        "--every",
        "5",
        "--chunk",
        "4",
        "--overlap",
        "2",
    ];
    let first = ott3r(d.path(), &args);
    let log = stderr(&first);
    ok(first);
    assert!(
        log.contains("infer: 1 video(s)") && log.contains("1 video(s) decoded"),
        "{log}"
    );
    assert!(d.path().join("out/points.ply").is_file());
    // 30 frames at every 5th: six depth maps.
    let depths = std::fs::read_dir(d.path().join("out/depth"))
        .unwrap()
        .count();
    assert!(depths >= 6, "{depths} depth files");
    let again = ott3r(d.path(), &args);
    let log = stderr(&again);
    ok(again);
    assert!(log.contains("nothing to do"), "{log}");
    // Images and videos together are refused, naming what to do instead.
    std::fs::write(d.path().join("a.png"), b"x").unwrap();
    let e = fails(ott3r(
        d.path(),
        &[
            "infer", "walk.mp4", "a.png", "-o", "o2", "--model", "student", "--preset", "tiny",
        ],
    ));
    assert!(
        e.contains("images or videos, not both") && e.contains("ott3r init"),
        "{e}"
    );
}
