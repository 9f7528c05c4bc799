//! The sharded path on a real SLURM: Debian's `slurm-wlm` and `munge`, one node on loopback,
//! started by `deploy/slurm/local-cluster.sh` in a temp folder and ended by its daemons' ids.
//! The jobs are the shipped templates in `deploy/slurm/`, submitted with `sbatch` as a user
//! would. Without the packages (or without root, which slurmd needs) each test says so in one
//! line and returns; `.ci/run` installs them, so CI runs them.

use crate::common::*;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

fn have(prog: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {prog}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

impl Cluster {
    fn start(test: &str) -> Option<Cluster> {
        let missing: Vec<&str> = ["munged", "mungekey", "slurmctld", "slurmd", "sbatch"]
            .into_iter()
            .filter(|p| !have(p))
            .collect();
        if !missing.is_empty() {
            eprintln!(
                "{test}: skipped: SLURM is not installed (no {}; `apt-get install slurm-wlm munge`)",
                missing.join(", ")
            );
            return None;
        }
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("{test}: skipped: slurmd must run as root to start jobs");
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let script = repo_root().join("deploy/slurm/local-cluster.sh");
        let o = Command::new(&script)
            .args(["start", dir.path().join("slurm").to_str().unwrap()])
            .output()
            .unwrap();
        let conf = dir.path().join("slurm/slurm.conf");
        let c = Cluster { dir, conf };
        assert!(
            o.status.success(),
            "the one-node cluster did not start:\n{}\n{}",
            stdout(&o),
            stderr(&o)
        );
        Some(c)
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    fn cmd(&self, prog: &str) -> Command {
        let mut c = Command::new(prog);
        c.env("SLURM_CONF", &self.conf).current_dir(self.path());
        c
    }

    fn run(&self, prog: &str, args: &[&str]) -> String {
        let o = self.cmd(prog).args(args).output().unwrap();
        assert!(
            o.status.success(),
            "`{prog} {}` failed:\n{}{}",
            args.join(" "),
            stdout(&o),
            stderr(&o)
        );
        stdout(&o)
    }

    /// `sbatch --parsable ARGS` with `env` added to the job's environment; the job id.
    fn sbatch(&self, args: &[&str], env: &[(&str, &str)]) -> String {
        let mut c = self.cmd("sbatch");
        c.arg("--parsable").args(args);
        for (k, v) in env {
            c.env(k, v);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "sbatch failed: {}", stderr(&o));
        stdout(&o).trim().split(';').next().unwrap().to_string()
    }

    /// Each task of job `id` (an array's tasks, or the job itself) and its state.
    fn states(&self, id: &str) -> BTreeMap<String, String> {
        let o = self
            .cmd("scontrol")
            .args(["show", "job", id, "--oneliner"])
            .output()
            .unwrap();
        let mut out = BTreeMap::new();
        for line in stdout(&o).lines() {
            let field = |k: &str| {
                line.split_whitespace()
                    .find_map(|f| f.strip_prefix(k))
                    .map(str::to_string)
            };
            let task = field("ArrayTaskId=").unwrap_or_default();
            if let Some(state) = field("JobState=") {
                out.insert(task, state);
            }
        }
        out
    }

    /// Waits until every task of `id` has ended (any final state), at most `limit`.
    fn wait(&self, id: &str, limit: Duration) -> BTreeMap<String, String> {
        let t = Instant::now();
        loop {
            let st = self.states(id);
            let done = |s: &String| {
                [
                    "COMPLETED",
                    "FAILED",
                    "CANCELLED",
                    "TIMEOUT",
                    "NODE_FAIL",
                    "OUT_OF_MEMORY",
                ]
                .contains(&s.as_str())
            };
            if !st.is_empty() && st.values().all(done) {
                return st;
            }
            assert!(
                t.elapsed() < limit,
                "job {id} not finished after {limit:?}: {st:?}\n{}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// The jobs' and daemons' logs, for a failure message.
    fn logs(&self) -> String {
        let mut s = String::new();
        let mut files: Vec<PathBuf> = std::fs::read_dir(self.path())
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|e| e == "log"))
            .collect();
        files.push(self.path().join("slurm/log/slurmctld.log"));
        files.sort();
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(25).collect();
            s += &format!("== {}\n", f.display());
            for l in tail.into_iter().rev() {
                s += l;
                s.push('\n');
            }
        }
        s
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.cmd("scancel").args(["--user", "root"]).output();
        let _ = Command::new(repo_root().join("deploy/slurm/local-cluster.sh"))
            .args(["stop", self.path().join("slurm").to_str().unwrap()])
            .output();
    }
}

/// `status --json` of one stage.
fn stage_status(dir: &Path, recipe: &str, stage: &str, sets: &[String]) -> serde_json::Value {
    let mut a: Vec<&str> = vec!["status", recipe, "--json"];
    for s in sets {
        a.extend(["--set", s]);
    }
    let v: serde_json::Value = serde_json::from_str(&ok(ott3r(dir, &a))).unwrap();
    v.as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == stage)
        .unwrap()
        .clone()
}

fn with_sets(args: &[&str], sets: &[String]) -> Vec<String> {
    let mut a: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    for s in sets {
        a.push("--set".into());
        a.push(s.clone());
    }
    a
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn slurm_array_then_commit_job_equals_an_unsharded_run() {
    let Some(c) = Cluster::start("slurm_array_then_commit_job_equals_an_unsharded_run") else {
        return;
    };
    let t0 = Instant::now();
    let demo = repo_root().join("recipes/demo.yaml");
    let demo = demo.to_str().unwrap();
    let sets = small_teacher_sets;
    let shared = c.path().join("shared");
    let (sharded, local) = (
        sets(shared.to_str().unwrap()),
        sets(c.path().join("local").to_str().unwrap()),
    );
    // Upstream once, unsharded, as the template's header says.
    let up = ["synthetic", "ingest", "distill", "sample"];
    let mut a = vec!["run".to_string(), demo.to_string()];
    for s in up {
        a.extend(["--only".to_string(), s.to_string()]);
    }
    ok(ott3r(c.path(), &strs(&with_sets(&strs(&a), &sharded))));

    let env = [("OTT3R", bin())];
    let shard_script = repo_root().join("deploy/slurm/shard-array.sbatch");
    let commit_script = repo_root().join("deploy/slurm/commit.sbatch");
    let mut args = vec![
        "--array=0-2".to_string(),
        "-c".into(),
        "1".into(),
        "-o".into(),
        "shard-%A_%a.log".into(),
        shard_script.to_str().unwrap().into(),
        demo.into(),
        "teacher".into(),
    ];
    args.extend(with_sets(&[], &sharded));
    let array = c.sbatch(&strs(&args), &env);
    let mut args = vec![
        format!("--dependency=afterany:{array}"),
        "-c".into(),
        "1".into(),
        "-o".into(),
        "commit-%j.log".into(),
        commit_script.to_str().unwrap().into(),
        demo.into(),
        "--only".into(),
        "teacher".into(),
    ];
    args.extend(with_sets(&[], &sharded));
    let commit = c.sbatch(&strs(&args), &env);
    let limit = Duration::from_secs(300);
    let st = c.wait(&array, limit);
    assert!(
        st.values().all(|s| s == "COMPLETED"),
        "{st:?}\n{}",
        c.logs()
    );
    let st = c.wait(&commit, limit);
    assert_eq!(st.values().next().unwrap(), "COMPLETED", "{}", c.logs());

    // Each task ran its own parts and recorded them; the commit job computed none.
    let teacher = stage_status(c.path(), demo, "teacher", &sharded);
    assert_eq!(teacher["state"], "fresh", "{teacher}\n{}", c.logs());
    let parts = teacher["parts"].as_u64().unwrap() as usize;
    assert!(parts >= 6, "{teacher}");
    for k in 0..3 {
        let log = std::fs::read_to_string(c.path().join(format!("shard-{array}_{k}.log"))).unwrap();
        let mine = (0..parts).filter(|p| p % 3 == k).count();
        assert!(
            log.contains(&format!("shard done: ran {mine} parts; "))
                && log.contains(&format!("of {parts} parts recorded (not committed")),
            "shard {k}: {log}"
        );
    }
    let log = std::fs::read_to_string(c.path().join(format!("commit-{commit}.log"))).unwrap();
    assert!(log.contains(&format!("ran 0 of {parts} parts")), "{log}");

    // The same stages unsharded: the same rows, byte for byte (equal content hashes).
    let mut a = vec!["run".to_string(), demo.to_string()];
    for s in up.iter().chain(["teacher"].iter()) {
        a.extend(["--only".to_string(), s.to_string()]);
    }
    ok(ott3r(c.path(), &strs(&with_sets(&strs(&a), &local))));
    let unsharded = stage_status(c.path(), demo, "teacher", &local);
    assert_eq!(unsharded["fingerprint"], teacher["fingerprint"]);
    assert_eq!(unsharded["rows"], teacher["rows"]);
    assert_eq!(unsharded["content"], teacher["content"]);
    let manual = t0.elapsed();

    // The same with `ott3r submit slurm`: refused while the upstream is not committed (it
    // says what to run), then one command submits both jobs.
    let third = sets(c.path().join("submitted").to_str().unwrap());
    let submit = |extra: &[&str]| {
        let mut a = vec![
            "submit", "slurm", demo, "--stage", "teacher", "--shards", "2",
        ];
        a.extend(extra);
        let mut a = with_sets(&a, &third);
        a.extend(["--", "-c", "1"].iter().map(|s| s.to_string()));
        let mut cmd = Command::new(bin());
        cmd.args(&a)
            .current_dir(c.path())
            .env("SLURM_CONF", &c.conf);
        cmd.output().unwrap()
    };
    let e = fails(submit(&[]));
    assert!(
        e.contains("not committed") && e.contains("--only synthetic --only ingest"),
        "{e}"
    );
    let mut a = vec!["run".to_string(), demo.to_string()];
    for s in up {
        a.extend(["--only".to_string(), s.to_string()]);
    }
    ok(ott3r(c.path(), &strs(&with_sets(&strs(&a), &third))));
    let out = ok(submit(&["--commit-only"]));
    assert!(
        out.contains("squeue -j") && out.contains("ott3r status"),
        "{out}"
    );
    let ids: Vec<String> = out
        .lines()
        .last()
        .unwrap()
        .split_whitespace()
        .map(str::to_string)
        .collect();
    assert_eq!(ids.len(), 2, "{out}");
    assert!(c.wait(&ids[0], limit).values().all(|s| s == "COMPLETED"));
    assert_eq!(c.wait(&ids[1], limit).values().next().unwrap(), "COMPLETED");
    let submitted = stage_status(c.path(), demo, "teacher", &third);
    assert_eq!(submitted["state"], "fresh", "{submitted}");
    assert_eq!(submitted["content"], teacher["content"]);
    eprintln!(
        "slurm: 3-task array + commit job of the demo's teacher ({parts} parts) in {:.1} s; `ott3r submit slurm` with 2 shards in {:.1} s more",
        manual.as_secs_f64(),
        (t0.elapsed() - manual).as_secs_f64()
    );
}

/// A stage of 12 parts, each a second of `sleep` that logs which array task ran it.
const PARTS: usize = 12;
fn slow_parts(workdir: &str) -> String {
    format!(
        r#"name: slow
workdir: {workdir}
stages:
  slow:
    kind: command
    with:
      output: csv
      parts: {PARTS}
      argv: [sh, -c, "echo {{part}} ${{SLURM_ARRAY_TASK_ID:-commit}} >> \"$OTT3R_TEST_LOG\"; sleep 1; printf 'part,sq\n{{part}},%d\n' $(({{part}}*{{part}})) > {{output}}"]
"#
    )
}

/// Part executions in the log, by part.
fn executions(log: &Path) -> BTreeMap<usize, Vec<String>> {
    let mut m: BTreeMap<usize, Vec<String>> = BTreeMap::new();
    for l in std::fs::read_to_string(log).unwrap_or_default().lines() {
        let mut f = l.split_whitespace();
        let part: usize = f.next().unwrap().parse().unwrap();
        m.entry(part)
            .or_default()
            .push(f.next().unwrap_or("?").to_string());
    }
    m
}

/// The processes whose environment says they belong to array task `task` of `job`.
fn task_pids(job: &str, task: usize) -> Vec<i32> {
    let want = [
        format!("SLURM_ARRAY_JOB_ID={job}"),
        format!("SLURM_ARRAY_TASK_ID={task}"),
    ];
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(env) = std::fs::read(e.path().join("environ")) else {
            continue;
        };
        let vars: Vec<String> = env
            .split(|b| *b == 0)
            .map(|v| String::from_utf8_lossy(v).into_owned())
            .collect();
        if want.iter().all(|w| vars.contains(w)) {
            out.push(pid);
        }
    }
    out
}

/// The `slurmstepd` processes of job `job` (they name it in their command line).
fn stepd_pids(job: &str) -> Vec<i32> {
    let tag = format!("[{job}.");
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter_map(|e| {
            let pid = e.file_name().to_string_lossy().parse::<i32>().ok()?;
            let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
            let cmd = String::from_utf8_lossy(&cmd).into_owned();
            (cmd.starts_with("slurmstepd") && cmd.contains(&tag)).then_some(pid)
        })
        .collect()
}

#[test]
fn slurm_cancelled_preempted_and_lost_tasks_lose_no_part() {
    let Some(c) = Cluster::start("slurm_cancelled_preempted_and_lost_tasks_lose_no_part") else {
        return;
    };
    let t0 = Instant::now();
    let shared = c.path().join("shared");
    std::fs::write(
        c.path().join("r.yaml"),
        slow_parts(shared.to_str().unwrap()),
    )
    .unwrap();
    let log = c.path().join("parts.txt");
    let recipe = c.path().join("r.yaml");
    let recipe = recipe.to_str().unwrap();
    let env = [
        ("OTT3R", bin()),
        ("OTT3R_TEST_LOG", log.to_str().unwrap()),
        // A lost task's lock is taken over 3 s after its last heartbeat.
        ("OTT3R_LOCK_LEASE", "3"),
        ("OTT3R_TERM_GRACE", "10"),
    ];
    let shard_script = repo_root().join("deploy/slurm/shard-array.sbatch");
    let array = c.sbatch(
        &[
            "--array=0-2",
            "--requeue",
            "-c",
            "1",
            "-o",
            "shard-%A_%a.log",
            "--open-mode=append",
            shard_script.to_str().unwrap(),
            recipe,
            "slow",
        ],
        &env,
    );
    let commit_script = repo_root().join("deploy/slurm/commit.sbatch");
    let commit = c.sbatch(
        &[
            &format!("--dependency=afterany:{array}"),
            "-c",
            "1",
            "-o",
            "commit-%j.log",
            commit_script.to_str().unwrap(),
            recipe,
        ],
        &env,
    );
    // Waits until task `k` has started a second part of its own (one is recorded, one is in
    // flight), at most a minute.
    let started_two = |k: usize| {
        let t = Instant::now();
        loop {
            let by_k = executions(&log)
                .values()
                .flatten()
                .filter(|t| **t == k.to_string())
                .count();
            if by_k >= 2 {
                return;
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "task {k} did not start two parts: {:?}\n{}",
                executions(&log),
                c.logs()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    // Task 0: cancelled by its user mid-part.
    started_two(0);
    let st = ok(ott3r(c.path(), &["status", recipe]));
    let line = st.lines().find(|l| l.starts_with("slow")).unwrap();
    assert!(
        line.contains("parts recorded, ") && line.contains(" running"),
        "status shows the live shards: {st}"
    );
    c.run("scancel", &[&format!("{array}_0")]);
    // Task 1: preempted: SIGTERM to the task, which stops after its part and exits 75; the
    // scheduler requeues it (RequeueExit=75) and it finishes its parts.
    started_two(1);
    c.run(
        "scancel",
        &["--full", "--signal=TERM", &format!("{array}_1")],
    );
    // Task 2: its node dies: slurmd and every process of the task killed at once, then
    // slurmd started again; the scheduler requeues the task (`--requeue`), whose rerun
    // finds the dead task's lock and takes it over.
    started_two(2);
    let pid = std::fs::read_to_string(c.path().join("slurm/slurmd.pid")).unwrap();
    let job_of_task = c.run(
        "scontrol",
        &["show", "job", &format!("{array}_2"), "--oneliner"],
    );
    let job_id = job_of_task
        .split_whitespace()
        .find_map(|f| f.strip_prefix("JobId="))
        .unwrap()
        .to_string();
    let mut victims = vec![pid.trim().parse::<i32>().unwrap()];
    victims.extend(stepd_pids(&job_id));
    victims.extend(task_pids(&array, 2));
    // SAFETY: plain kill(2) on processes this test started.
    for p in victims {
        unsafe {
            libc::kill(p, libc::SIGKILL);
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let host = c.run("hostname", &["-s"]);
    c.run(
        "slurmd",
        &["-f", c.conf.to_str().unwrap(), "-N", host.trim()],
    );

    let restarted = t0.elapsed();
    let limit = Duration::from_secs(300);
    let tasks = c.wait(&array, limit);
    let array_done = t0.elapsed();
    let st = c.wait(&commit, limit);
    assert_eq!(st.values().next().unwrap(), "COMPLETED", "{}", c.logs());
    assert_eq!(
        tasks.get("0").map(String::as_str),
        Some("CANCELLED"),
        "{tasks:?}"
    );
    assert_eq!(
        tasks.get("1").map(String::as_str),
        Some("COMPLETED"),
        "{tasks:?}"
    );
    let shard1 = std::fs::read_to_string(c.path().join(format!("shard-{array}_1.log"))).unwrap();
    assert!(
        shard1.contains("stopped by SIGTERM") && shard1.contains("shard done"),
        "task 1 stopped on SIGTERM, then ran again after its requeue: {shard1}"
    );

    let shard2 = std::fs::read_to_string(c.path().join(format!("shard-{array}_2.log"))).unwrap();
    assert!(
        shard2.contains("taking over the lock `") && shard2.contains("shard done"),
        "task 2's rerun took over the lock its killed run left: {shard2}"
    );

    // Every part recorded once and committed; a part ran at most twice (the ones in flight
    // when a task was cancelled, preempted or lost).
    let st = stage_status(c.path(), recipe, "slow", &[]);
    assert_eq!(st["state"], "fresh", "{st}\n{}", c.logs());
    assert_eq!(st["parts"].as_u64(), Some(PARTS as u64));
    let ex = executions(&log);
    assert_eq!(ex.len(), PARTS, "{ex:?}");
    let redone: usize = ex.values().map(|v| v.len() - 1).sum();
    assert!(ex.values().all(|v| v.len() <= 2), "{ex:?}");
    assert!(
        redone <= 3,
        "one part in flight per interrupted task: {ex:?}"
    );

    // And the result is the unsharded run's, byte for byte.
    let (d, _) = recipe_dir(&slow_parts(c.path().join("local").to_str().unwrap()));
    let other = d.path().join("other-log.txt");
    ok(ott3r_env(
        d.path(),
        &["run", "r.yaml", "-q"],
        &[("OTT3R_TEST_LOG", other.to_str().unwrap())],
    ));
    let unsharded = stage_status(d.path(), "r.yaml", "slow", &[]);
    assert_eq!(unsharded["content"], st["content"]);
    assert_eq!(unsharded["rows"], st["rows"]);
    eprintln!(
        "slurm: 3 shards of {PARTS} one-second parts; task 0 cancelled, task 1 preempted (SIGTERM, requeued), task 2's node lost; parts redone {redone}, lost 0, result equal; {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    eprintln!(
        "slurm: executions by part (array task or `commit`): {ex:?}; slurmd restarted at {:.1} s, array ended at {:.1} s",
        restarted.as_secs_f64(),
        array_done.as_secs_f64()
    );
}
