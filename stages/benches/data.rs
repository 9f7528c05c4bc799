//! The data stages at the paper's corpus size: a 667,000-row manifest (sizes in columns, so
//! no image files) through `ingest` -> `distill` -> `sample`, timed per stage through the
//! engine. Baseline in the same run: reading the same CSV with the csv crate alone.
//!
//!     cargo bench -p ott3r --bench data

use std::io::Write;
use std::time::Instant;

use pipeline::executor::{Action, Engine, RunOptions};
use pipeline::plan::plan;
use pipeline::progress::Progress;
use pipeline::recipe::Recipe;

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // Scene lengths cycle through 20..=1000 frames, like a mixed video / photo corpus.
    let lengths = [20usize, 45, 90, 150, 300, 600, 1000];
    let target = 667_000usize;
    let t = Instant::now();
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("m.csv")).unwrap());
    writeln!(f, "image,scene,dataset,split,width,height").unwrap();
    let (mut rows, mut scene) = (0usize, 0usize);
    while rows < target {
        let len = lengths[scene % lengths.len()].min(target - rows);
        let ds = [
            "co3d",
            "arkitscenes",
            "megadepth",
            "scannetpp",
            "habitat",
            "blendedmvs",
        ][scene % 6];
        for fr in 0..len {
            writeln!(
                f,
                "/data/{ds}/s{scene:05}/{fr:05}.jpg,s{scene:05},{ds},train,518,224"
            )
            .unwrap();
        }
        rows += len;
        scene += 1;
    }
    drop(f);
    let write_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let mut rdr = csv::Reader::from_path(dir.join("m.csv")).unwrap();
    let n = rdr.records().filter(|r| r.is_ok()).count();
    let csv_s = t.elapsed().as_secs_f64();
    assert_eq!(n, target);

    std::fs::write(
        dir.join("r.yaml"),
        "name: bench\nworkdir: work\nseed: 1\nstages:\n  ingest:\n    kind: ingest\n    inputs: {manifest: ./m.csv}\n    with: {check_files: false}\n  distill:\n    kind: distill\n    inputs: {manifest: ingest}\n  sample:\n    kind: sample\n    inputs: {manifest: distill}\n    with: {views: 20, strategy: mixed, hard_ratio: 0.5}\n",
    )
    .unwrap();
    let reg = ott3r_stages::registry();
    let p = plan(Recipe::load(&dir.join("r.yaml"), &[]).unwrap(), &reg).unwrap();
    let t = Instant::now();
    let rep = Engine::new(&p, Progress::hidden())
        .unwrap()
        .run(&RunOptions::default())
        .unwrap();
    let total = t.elapsed().as_secs_f64();
    println!("data stages on a {target}-row manifest ({scene} scenes of 20..1000 frames), 2-core machine");
    println!("  writing the CSV (test helper)   {write_s:7.2} s");
    println!("  baseline: csv crate, parse only {csv_s:7.2} s");
    for s in &rep.stages {
        if let Action::Ran { seconds, .. } = s.action {
            println!("  {:<31} {seconds:7.2} s", s.stage);
        }
    }
    println!(
        "  ingest + distill + sample       {total:7.2} s   ({:.1}x the bare CSV parse)",
        total / csv_s
    );
    let c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("work/sample/_stage.json")).unwrap())
            .unwrap();
    let d: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("work/distill/_stage.json")).unwrap())
            .unwrap();
    println!(
        "  distill kept {} of {} rows; sample wrote {} samples",
        d["summary"]["rows_out"], d["summary"]["rows_in"], c["summary"]["samples"]
    );
}
