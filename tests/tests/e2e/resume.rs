//! Killing a run at any instant loses no committed part; the next run redoes only what was
//! in flight and the datasets come out byte-identical. Two runs on one workdir: the second
//! refuses.

use crate::common;
use common::*;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn records(work: &Path) -> BTreeSet<usize> {
    let dir = work.join("slow/_parts");
    let Ok(rd) = std::fs::read_dir(&dir) else {
        return BTreeSet::new();
    };
    rd.filter_map(|e| {
        let n = e.ok()?.file_name().to_string_lossy().into_owned();
        n.strip_prefix("part-")?.strip_suffix(".json")?.parse().ok()
    })
    .collect()
}

fn log_parts(log: &Path) -> Vec<usize> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| l.trim().parse().ok())
        .collect()
}

fn datasets(work: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    tree(work)
        .into_iter()
        .filter(|(k, _)| k.ends_with(".parquet"))
        .collect()
}

#[test]
fn killed_run_resumes_redoing_only_the_part_in_flight() {
    let (d, _) = recipe_dir(&slow_recipe("work", 12));
    let log = d.path().join("log.txt");
    let work = d.path().join("work");
    let mut child = spawn(
        d.path(),
        &["run", "r.yaml"],
        &[("OTT3R_TEST_LOG", log.to_str().unwrap())],
    );
    let t = Instant::now();
    while records(&work).len() < 5 {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "run made no progress"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let committed = records(&work);
    let first_run = log_parts(&log);
    assert!(committed.len() < 12, "killed before the end");
    assert!(!work.join("slow/_stage.json").exists());
    // No half-written file under a final name: every part file is a complete Parquet file.
    for (k, v) in datasets(&work) {
        assert_eq!(&v[v.len() - 4..], b"PAR1", "{k} is incomplete");
    }

    std::fs::write(&log, "").unwrap();
    let o = Command::new(bin())
        .current_dir(d.path())
        .args(["--no-progress", "run", "r.yaml", "--json"])
        .env("OTT3R_TEST_LOG", &log)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("taking over the lock") && err.contains("is no longer running"),
        "{err}"
    );
    let second_run: BTreeSet<usize> = log_parts(&log).into_iter().collect();
    let expected: BTreeSet<usize> = (0..12).filter(|i| !committed.contains(i)).collect();
    assert_eq!(
        second_run, expected,
        "the resumed run computes exactly the parts without a record"
    );
    // At most the one part that was in flight ran twice.
    let twice: Vec<_> = first_run
        .iter()
        .filter(|p| second_run.contains(p))
        .collect();
    assert!(twice.len() <= 1, "parts done twice: {twice:?}");

    let (u, _) = recipe_dir(&slow_recipe("work", 12));
    let o = Command::new(bin())
        .current_dir(u.path())
        .args(["--no-progress", "-q", "run", "r.yaml"])
        .env("OTT3R_TEST_LOG", u.path().join("log.txt"))
        .output()
        .unwrap();
    assert!(o.status.success());
    let a = datasets(&work);
    let b = datasets(&u.path().join("work"));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    assert_eq!(a.len(), 13);
    assert!(
        a == b,
        "resumed datasets are byte-identical to an uninterrupted run"
    );
}

/// SIGTERM (what a scheduler sends before SIGKILL): the run finishes and records the part in
/// flight, takes no other, releases its lock and exits 75; the next run computes the rest.
#[test]
fn sigterm_stops_between_parts_records_the_one_in_flight_and_exits_75() {
    let (d, _) = recipe_dir(&slow_recipe("work", 12));
    let log = d.path().join("log.txt");
    let work = d.path().join("work");
    let child = Command::new(bin())
        .current_dir(d.path())
        .args(["--no-progress", "run", "r.yaml"])
        .env("OTT3R_TEST_LOG", &log)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while records(&work).len() < 3 {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "run made no progress"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // SAFETY: kill(2) on the child this test started.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(75), "{err}");
    assert!(err.contains("stopped by SIGTERM before part"), "{err}");
    assert!(!work.join("_locks/run").exists(), "the lock is released");
    // Every part that started was finished and recorded: none abandoned.
    let started: BTreeSet<usize> = log_parts(&log).into_iter().collect();
    let recorded = records(&work);
    assert_eq!(started, recorded, "{err}");
    assert!(recorded.len() < 12);

    std::fs::write(&log, "").unwrap();
    ok(ott3r_env(
        d.path(),
        &["run", "r.yaml", "-q"],
        &[("OTT3R_TEST_LOG", log.to_str().unwrap())],
    ));
    let rest: BTreeSet<usize> = log_parts(&log).into_iter().collect();
    let expected: BTreeSet<usize> = (0..12).filter(|i| !recorded.contains(i)).collect();
    assert_eq!(
        rest, expected,
        "the rerun computes exactly the parts not recorded"
    );
}

#[test]
fn an_unreadable_lock_file_is_named_with_how_to_clear_it() {
    let (d, _) = recipe_dir(&slow_recipe("work", 1));
    let lock = d.path().join("work/_locks/run");
    std::fs::create_dir_all(lock.parent().unwrap()).unwrap();
    for (body, what) in [
        (&b""[..], "is empty"),
        (&b"\x00garbage{"[..], "is not a lock record"),
    ] {
        std::fs::write(&lock, body).unwrap();
        let o = ott3r_env(
            d.path(),
            &["run", "r.yaml"],
            &[("OTT3R_TEST_LOG", "/dev/null")],
        );
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(&format!("the lock file `{}` {what}", lock.display()))
                && err.contains(&format!("delete it (`rm {}`)", lock.display())),
            "{err}"
        );
        assert!(lock.exists(), "never removed silently");
    }
    std::fs::remove_file(&lock).unwrap();
    ok(ott3r_env(
        d.path(),
        &["run", "r.yaml"],
        &[("OTT3R_TEST_LOG", "/dev/null")],
    ));
}

#[test]
fn a_second_concurrent_run_refuses() {
    let (d, _) = recipe_dir(&slow_recipe("work", 12));
    let log = d.path().join("log.txt");
    let mut child = spawn(
        d.path(),
        &["run", "r.yaml"],
        &[("OTT3R_TEST_LOG", log.to_str().unwrap())],
    );
    let t = Instant::now();
    while !d.path().join("work/_locks/run").exists() {
        assert!(t.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(5));
    }
    let o = ott3r_env(
        d.path(),
        &["run", "r.yaml"],
        &[("OTT3R_TEST_LOG", log.to_str().unwrap())],
    );
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("is in use") && err.contains(&format!("pid {}", child.id())),
        "{err}"
    );
    // Reading is allowed while a run writes.
    assert!(ott3r(d.path(), &["status", "r.yaml"]).status.success());
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn sharded_processes_then_commit_equal_a_plain_run() {
    let (d, _) = recipe_dir(&slow_recipe("work", 12));
    let log = d.path().join("log.txt");
    let env = [("OTT3R_TEST_LOG", log.to_str().unwrap())];
    // Three shard processes side by side on one workdir.
    let kids: Vec<_> = (0..3)
        .map(|i| {
            let shard = format!("{i}/3");
            spawn(
                d.path(),
                &["run", "r.yaml", "--only", "slow", "--shard", &shard],
                &env,
            )
        })
        .collect();
    for mut k in kids {
        assert!(k.wait().unwrap().success());
    }
    assert!(
        !d.path().join("work/slow/_stage.json").exists(),
        "shards never commit"
    );
    let st = ok(ott3r_env(d.path(), &["status", "r.yaml"], &env));
    assert!(st.contains("12 of 12 parts recorded"), "{st}");
    let rep = ok(ott3r_env(d.path(), &["run", "r.yaml", "--json"], &env));
    assert_eq!(parts_run(&rep, "slow"), Some(0));
    let mut ran: Vec<usize> = log_parts(&log);
    ran.sort();
    assert_eq!(
        ran,
        (0..12).collect::<Vec<_>>(),
        "each part ran exactly once"
    );

    let (u, _) = recipe_dir(&slow_recipe("work", 12));
    ok(ott3r_env(
        u.path(),
        &["run", "r.yaml"],
        &[("OTT3R_TEST_LOG", u.path().join("l").to_str().unwrap())],
    ));
    assert!(datasets(&d.path().join("work")) == datasets(&u.path().join("work")));
}
