//! The Kubernetes templates' contract, without a cluster: each pod of the Indexed Job runs
//! the container's own command line with `JOB_COMPLETION_INDEX` as Kubernetes sets it, then
//! the commit Job's command line runs; together they must equal one unsharded run. What a
//! cluster adds (the mounts, the Secret, retries per index) is not exercised here.

use crate::common::*;

use serde_json::Value;

fn job(file: &str) -> Value {
    let p = repo_root().join("deploy/k8s").join(file);
    let text = std::fs::read_to_string(&p).unwrap();
    serde_saphyr::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn container(job: &Value) -> &Value {
    &job["spec"]["template"]["spec"]["containers"][0]
}

fn env_of(c: &Value, name: &str) -> Option<String> {
    c["env"]
        .as_array()?
        .iter()
        .find(|e| e["name"] == name)
        .and_then(|e| e["value"].as_str())
        .map(str::to_string)
}

/// The container's `sh -c` script, with the recipe's mount point replaced by `recipe`.
fn script(c: &Value, recipe: &std::path::Path) -> String {
    assert_eq!(c["command"], serde_json::json!(["sh", "-c"]), "{c}");
    c["args"][0]
        .as_str()
        .unwrap()
        .replace("/recipe/recipe.yaml", recipe.to_str().unwrap())
}

/// A stage named like the Job's `STAGE` with many quick parts, and one stage after it.
fn recipe(stage: &str, workdir: &str, parts: usize) -> String {
    format!(
        r#"name: k8s
workdir: {workdir}
stages:
  {stage}:
    kind: command
    with:
      output: csv
      parts: {parts}
      argv: [sh, -c, "echo {{part}} >> \"$OTT3R_TEST_LOG\"; printf 'part,sq\n{{part}},%d\n' $(({{part}}*{{part}})) > {{output}}"]
  after:
    kind: command
    inputs: {{s: {stage}}}
    with:
      output: csv
      argv: [sh, -c, "cp {{input.s:csv}} {{output}}"]
"#
    )
}

#[test]
fn k8s_indexed_job_pods_shard_by_their_index_and_the_commit_job_finishes() {
    let shard_job = job("shard-indexed-job.yaml");
    let spec = &shard_job["spec"];
    assert_eq!(spec["completionMode"], "Indexed");
    let completions = spec["completions"].as_u64().unwrap() as usize;
    let c = container(&shard_job);
    let shards: usize = env_of(c, "SHARDS").unwrap().parse().unwrap();
    assert_eq!(shards, completions, "SHARDS must equal completions");
    let stage = env_of(c, "STAGE").unwrap();

    let d = tempfile::tempdir().unwrap();
    let work = d.path().join("work");
    let parts = 2 * shards + 3;
    let r = d.path().join("recipe.yaml");
    std::fs::write(&r, recipe(&stage, "unused", parts)).unwrap();
    // The image's `ott3r` on PATH.
    let bin_dir = d.path().join("bin");
    std::fs::create_dir(&bin_dir).unwrap();
    std::os::unix::fs::symlink(bin(), bin_dir.join("ott3r")).unwrap();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let log = d.path().join("parts.txt");
    let sh = |script: &str, index: Option<usize>| {
        let mut cmd = std::process::Command::new("sh");
        cmd.args(["-c", script])
            .current_dir(d.path())
            .env("PATH", &path)
            .env("WORKDIR", &work)
            .env("SHARDS", shards.to_string())
            .env("STAGE", &stage)
            .env("OTT3R_TEST_LOG", &log)
            .env_remove("JOB_COMPLETION_INDEX");
        if let Some(i) = index {
            cmd.env("JOB_COMPLETION_INDEX", i.to_string());
        }
        ok(cmd.output().unwrap())
    };
    let pod = script(c, &r);
    for i in 0..completions {
        sh(&pod, Some(i));
    }
    let runs = std::fs::read_to_string(&log).unwrap();
    let mut ran: Vec<usize> = runs.lines().map(|l| l.trim().parse().unwrap()).collect();
    ran.sort();
    assert_eq!(
        ran,
        (0..parts).collect::<Vec<_>>(),
        "every part once over the pods"
    );

    let commit = script(container(&job("commit-job.yaml")), &r);
    std::fs::write(&log, "").unwrap();
    let status = sh(&commit, None);
    assert_eq!(
        std::fs::read_to_string(&log).unwrap(),
        "",
        "the commit Job computes no part"
    );
    assert!(
        status.lines().skip(1).all(|l| l.contains("fresh")),
        "{status}"
    );

    // One unsharded run in another workdir: the same content.
    let other = d.path().join("other");
    let sets = |w: &std::path::Path| format!("workdir={}", w.display());
    let one = |w: &std::path::Path| -> Value {
        serde_json::from_str(&ok(ott3r_env(
            d.path(),
            &["status", r.to_str().unwrap(), "--json", "--set", &sets(w)],
            &[],
        )))
        .unwrap()
    };
    ok(ott3r_env(
        d.path(),
        &["run", r.to_str().unwrap(), "-q", "--set", &sets(&other)],
        &[("OTT3R_TEST_LOG", log.to_str().unwrap())],
    ));
    let (a, b) = (one(&work), one(&other));
    for i in 0..2 {
        assert_eq!(a[i]["content"], b[i]["content"], "stage {i}");
    }
}
