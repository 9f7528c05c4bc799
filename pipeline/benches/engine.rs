//! Engine overhead at the paper's corpus size: a stage holding 667,000 rows in 1,000 parts,
//! and a downstream stage reading all of it. Prints the time of the first run (which does
//! the work), of a no-op run and of `status` (the overhead this benchmark is about), and of
//! `status --verify` (re-hashing every byte) as the baseline a no-op run avoids.
//!
//!     cargo bench -p ott3r-pipeline --bench engine [-- WORKDIR]

use std::time::Instant;

use pipeline::executor::{Engine, RunOptions};
use pipeline::plan::plan;
use pipeline::progress::Progress;
use pipeline::recipe::Recipe;
use pipeline::testkit;

fn main() {
    let arg = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let tmp = tempfile::tempdir().unwrap();
    let dir = arg
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir).unwrap();
    let recipe = dir.join("bench.yaml");
    std::fs::write(
        &recipe,
        "name: bench\nworkdir: work\nseed: 1\nstages:\n  corpus:\n    kind: seq\n    with: {parts: 1000, rows_per_part: 667}\n  sums:\n    kind: sum\n    inputs: {rows: corpus}\n",
    )
    .unwrap();
    let reg = testkit::registry();
    let load = || plan(Recipe::load(&recipe, &[]).unwrap(), &reg).unwrap();

    let p = load();
    let t = Instant::now();
    let rep = Engine::new(&p, Progress::hidden())
        .unwrap()
        .run(&RunOptions::default())
        .unwrap();
    let first = t.elapsed().as_secs_f64();
    assert_eq!(rep.ran().len(), 2);

    let time = |f: &dyn Fn()| -> Vec<f64> {
        (0..7)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect()
    };
    let noop = time(&|| {
        let p = load();
        let r = Engine::new(&p, Progress::hidden())
            .unwrap()
            .run(&RunOptions::default())
            .unwrap();
        assert!(r.ran().is_empty());
    });
    let status = time(&|| {
        let p = load();
        let s = Engine::new(&p, Progress::hidden())
            .unwrap()
            .status(false)
            .unwrap();
        assert_eq!(s.len(), 2);
    });
    let t = Instant::now();
    let p = load();
    Engine::new(&p, Progress::hidden())
        .unwrap()
        .status(true)
        .unwrap();
    let verify = t.elapsed().as_secs_f64();

    let med = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    let (noop, status) = (med(noop), med(status));
    let bytes: u64 = walk_size(&dir.join("work"));
    println!(
        "engine overhead, 2 stages, 1000 + 1000 parts, 667,000 rows, {:.1} MB on disk",
        bytes as f64 / 1e6
    );
    println!("  first run (does the work)      {first:8.3} s");
    println!("  no-op run (median of 7)        {noop:8.3} s");
    println!("  status (median of 7)           {status:8.3} s");
    println!(
        "  status --verify (re-hash all)  {verify:8.3} s   = {:.1}x the no-op run",
        verify / noop
    );
    println!("  no-op run / first run          {:8.4}", noop / first);
}

fn walk_size(d: &std::path::Path) -> u64 {
    let mut n = 0;
    for e in std::fs::read_dir(d).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            n += walk_size(&e.path());
        } else {
            n += e.metadata().unwrap().len();
        }
    }
    n
}
