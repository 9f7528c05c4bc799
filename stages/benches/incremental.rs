//! A growing corpus at the paper's size: the data bench's 667,000-row manifest through
//! `ingest` -> `sample` -> `teacher` (the `ground_truth` teacher standing in for pi3: it reads
//! every sampled view's depth map), then 1% more rows as a new dataset's CSV in the manifest
//! folder, then a rerun with nothing changed. Reports each run's time and the teacher parts
//! computed and reused against the first run (the baseline, in the same process).
//!
//! Every row names its own depth file (hard links to one 8x6 `.npy` per scene, so the disk
//! holds one copy per scene but every path is a separate `stat` and stat-cache entry).
//!
//!     cargo bench -p ott3r --bench incremental
//!     OTT3R_BENCH_DIR=/tmp/grow cargo bench -p ott3r --bench incremental   # keep the folder

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use pipeline::executor::{Action, Engine, RunOptions, RunReport};
use pipeline::plan::plan;
use pipeline::progress::Progress;
use pipeline::recipe::Recipe;

const LENGTHS: [usize; 7] = [20, 45, 90, 150, 300, 600, 1000];

/// Writes `rows` manifest rows in scenes of cycling lengths, each row with its own depth path.
fn write_csv(path: &Path, depth_dir: &Path, master: &Path, dataset: &str, rows: usize) -> usize {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    writeln!(
        f,
        "image,scene,dataset,split,frame,width,height,fx,fy,cx,cy,depth,pose"
    )
    .unwrap();
    let (mut n, mut scene) = (0usize, 0usize);
    while n < rows {
        let len = LENGTHS[scene % LENGTHS.len()].min(rows - n);
        let dir = depth_dir.join(format!("{dataset}-s{scene:05}"));
        std::fs::create_dir_all(&dir).unwrap();
        // One copy per scene (a file takes at most 65,000 links on ext4).
        let scene_master = dir.join("master.npy");
        std::fs::copy(master, &scene_master).unwrap();
        for fr in 0..len {
            let d = dir.join(format!("{fr:05}.npy"));
            std::fs::hard_link(&scene_master, &d).unwrap();
            writeln!(
                f,
                "/data/{dataset}/s{scene:05}/{fr:05}.jpg,s{scene:05},{dataset},train,{fr},8,6,6.0,6.0,3.5,2.5,{},1 0 0 0 0 1 0 0 0 0 1 {}",
                d.display(),
                fr as f64 * 0.01
            )
            .unwrap();
        }
        n += len;
        scene += 1;
    }
    scene
}

fn run(recipe: &Path) -> (RunReport, f64) {
    let reg = ott3r_stages::registry();
    let p = plan(Recipe::load(recipe, &[]).unwrap(), &reg).unwrap();
    let t = Instant::now();
    let rep = Engine::new(&p, Progress::hidden())
        .unwrap()
        .run(&RunOptions::default())
        .unwrap();
    (rep, t.elapsed().as_secs_f64())
}

fn stage_line(rep: &RunReport, stage: &str) -> String {
    match rep
        .stages
        .iter()
        .find(|s| s.stage == stage)
        .map(|s| &s.action)
    {
        Some(Action::Ran {
            parts_run,
            parts_reused,
            parts,
            seconds,
            ..
        }) => {
            format!("{stage}: {parts_run} computed, {parts_reused} reused of {parts} parts, {seconds:.2} s")
        }
        Some(Action::Fresh) => format!("{stage}: fresh"),
        other => format!("{stage}: {other:?}"),
    }
}

fn main() {
    // `OTT3R_BENCH_DIR=/some/empty/dir` keeps the corpus and workdir there (to profile
    // `ott3r status` on it afterwards); by default a temporary folder.
    let tmp = tempfile::tempdir().unwrap();
    let kept = std::env::var_os("OTT3R_BENCH_DIR").map(std::path::PathBuf::from);
    let dir = kept.as_deref().unwrap_or(tmp.path());
    std::fs::create_dir_all(dir).unwrap();
    let master = dir.join("depth.npy");
    std::fs::write(
        &master,
        ott3r_stages::io::depth::npy_f32((6, 8), &[2.0f32; 48]),
    )
    .unwrap();
    let manifests = dir.join("manifests");
    std::fs::create_dir_all(&manifests).unwrap();
    let t = Instant::now();
    let scenes = write_csv(
        &manifests.join("corpus.csv"),
        &dir.join("depth"),
        &master,
        "corpus",
        667_000,
    );
    let write_s = t.elapsed().as_secs_f64();
    std::fs::write(
        dir.join("r.yaml"),
        "name: grow\nworkdir: work\nseed: 1\nstages:\n  ingest:\n    kind: ingest\n    inputs: {manifest: ./manifests}\n    with: {check_files: false}\n  sample:\n    kind: sample\n    inputs: {manifest: ingest}\n    with: {views: 20, strategy: mixed, hard_ratio: 0.5}\n  teacher:\n    kind: teacher\n    inputs: {samples: sample, manifest: ingest}\n    with: {model: ground_truth, samples_per_part: 8}\n",
    )
    .unwrap();
    let recipe = dir.join("r.yaml");
    println!("growing corpus: 667,000 rows in {scenes} scenes (CSV and depth links written in {write_s:.1} s), 2-core machine");

    let (first, t1) = run(&recipe);
    let (hashed, _) = pipeline::filehash::counters();
    println!(
        "  first run (baseline)          {t1:7.2} s   {}; {hashed} files hashed",
        stage_line(&first, "teacher")
    );

    let t = Instant::now();
    let added = write_csv(
        &manifests.join("added.csv"),
        &dir.join("depth"),
        &master,
        "added",
        6_670,
    );
    let add_s = t.elapsed().as_secs_f64();
    let (second, t2) = run(&recipe);
    let (hashed, hits) = pipeline::filehash::counters();
    println!(
        "  +1% rows ({added} new scenes, {add_s:.1} s to write) {t2:7.2} s = {:.1}% of the first; {}; {hashed} files hashed, {hits} stat hits",
        100.0 * t2 / t1,
        stage_line(&second, "teacher")
    );
    for s in ["ingest", "sample"] {
        println!("      {}", stage_line(&second, s));
    }

    let (third, t3) = run(&recipe);
    let (hashed, hits) = pipeline::filehash::counters();
    let fresh = third
        .stages
        .iter()
        .filter(|s| matches!(s.action, Action::Fresh))
        .count();
    println!("  no-op rerun                   {t3:7.2} s   {fresh} of {} stages fresh; {hashed} files hashed, {hits} stat hits", third.stages.len());
}
