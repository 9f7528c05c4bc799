//! The run / kill / resume cycle against a real S3-compatible server (moto) on loopback.
//! Needs `pip install "moto[server]"` (`.ci/run` installs it); set `OTT3R_SKIP_S3=1` to skip
//! on a machine without it.

use crate::common;
use common::*;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Moto {
    child: Child,
    port: u16,
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_moto() -> Option<Moto> {
    if std::env::var("OTT3R_SKIP_S3").is_ok() {
        eprintln!("OTT3R_SKIP_S3 is set: skipping the S3 test");
        return None;
    }
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let child = Command::new("python3")
        .args(["-m", "moto.server", "-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("python3 is needed for the S3 test");
    let moto = Moto { child, port };
    let t = Instant::now();
    loop {
        if TcpStream::connect(("127.0.0.1", port)).is_ok() {
            break;
        }
        let mut c = Command::new("python3");
        if t.elapsed() > Duration::from_secs(40) {
            let has = c.args(["-c", "import moto.server"]).status().map(|s| s.success()).unwrap_or(false);
            panic!(
                "the moto S3 server did not start on port {port} (moto installed: {has}); run `pip install \"moto[server]\"` or set OTT3R_SKIP_S3=1"
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Some(moto)
}

/// Creates a bucket with a plain HTTP request (moto does not check signatures).
fn create_bucket(port: u16, bucket: &str) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(s, "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n").unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    assert!(resp.starts_with("HTTP/1.1 200"), "bucket creation failed: {resp}");
}

fn s3_env(port: u16) -> Vec<(String, String)> {
    vec![
        ("AWS_ENDPOINT".into(), format!("http://127.0.0.1:{port}")),
        ("AWS_ALLOW_HTTP".into(), "true".into()),
        ("AWS_ACCESS_KEY_ID".into(), "test".into()),
        ("AWS_SECRET_ACCESS_KEY".into(), "test".into()),
        ("AWS_REGION".into(), "us-east-1".into()),
    ]
}


fn status_json(dir: &std::path::Path, env: &[(&str, &str)], sets: &[&str]) -> serde_json::Value {
    let mut args = vec!["status", "r.yaml", "--json"];
    for s in sets {
        args.extend(["--set", s]);
    }
    serde_json::from_str(&ok(ott3r_env(dir, &args, env))).unwrap()
}

#[test]
fn s3_workdir_run_kill_resume_equals_uninterrupted() {
    let Some(moto) = start_moto() else { return };
    create_bucket(moto.port, "ott3r");
    let (d, _) = recipe_dir(&slow_recipe("s3://ott3r/runs/a", 10));
    let log = d.path().join("log.txt");
    let owned = s3_env(moto.port);
    let mut env: Vec<(&str, &str)> = owned.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    env.push(("OTT3R_TEST_LOG", log.to_str().unwrap()));

    let mut child = spawn(d.path(), &["run", "r.yaml"], &env);
    let t = Instant::now();
    loop {
        let st = status_json(d.path(), &env, &[]);
        if st[0]["state"] == "partial" && st[0]["done"].as_u64().unwrap() >= 3 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "no progress on S3: {st}");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let done = status_json(d.path(), &env, &[])[0]["done"].as_u64().unwrap() as usize;
    assert!(done < 10);

    std::fs::write(&log, "").unwrap();
    let rep = ok(ott3r_env(d.path(), &["run", "r.yaml", "--json"], &env));
    assert_eq!(parts_run(&rep, "slow"), Some(10 - done as u64));
    let resumed_parts = std::fs::read_to_string(&log).unwrap().lines().count();
    assert_eq!(resumed_parts, 10 - done);
    let again = ok(ott3r_env(d.path(), &["run", "r.yaml", "--json"], &env));
    assert!(ran(&again).is_empty());

    // The same recipe, uninterrupted, under another prefix.
    let other = ["workdir=s3://ott3r/runs/b"];
    let mut args = vec!["run", "r.yaml", "--set", other[0]];
    args.push("-q");
    ok(ott3r_env(d.path(), &args, &env));
    let a = status_json(d.path(), &env, &[]);
    let b = status_json(d.path(), &env, &other);
    for i in 0..2 {
        assert_eq!(a[i]["state"], "fresh");
        assert_eq!(a[i]["content"], b[i]["content"], "stage {i}: content hashes equal");
    }
    // Every stored byte matches its commit.
    let v = ok(ott3r_env(d.path(), &["status", "r.yaml", "--verify"], &env));
    assert!(v.lines().skip(1).all(|l| l.contains("fresh")), "{v}");
    // Query reads from S3.
    let q = ok(ott3r_env(d.path(), &["query", "r.yaml", "SELECT sum(sq) AS s FROM after", "--format", "csv"], &env));
    assert_eq!(q, "s\n285\n");
}
