//! The workdir lock: stops two runs from writing the same stages.
//!
//! An unsharded run holds `_locks/run`; a sharded run (`--shard i/n`) holds
//! `_locks/shard-i-of-n`, so the shards of one stage run side by side on many machines while
//! an unsharded run (which commits) excludes them all. Locks are created with a conditional
//! put (atomic on local disks and S3).
//!
//! **The lease.** The holder renews its lock every quarter of the lease (`OTT3R_LOCK_LEASE`
//! seconds, default 120) from a heartbeat thread. Another run takes a lock over, with a
//! warning naming the old holder, when its process is gone (same host: the pid no longer
//! runs) or when it was not renewed for longer than the lease it records (any host: a killed
//! node, a task requeued elsewhere). The takeover is a compare-and-swap on the ETag the
//! stale lock was read with (S3 `If-Match`), or on a local or shared disk a rename of the
//! stale file (only one renamer wins) checked against what was read; two runs never both
//! win. A holder whose renewal finds the lock no longer its own (it stalled past its lease
//! and was taken over) stops before its next part without committing. The guarantee needs
//! the hosts' clocks to agree to well within the lease (NTP does).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::store::{Store, Swap};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LockInfo {
    pub host: String,
    pub pid: u32,
    pub started_unix: f64,
    pub command: String,
    /// The last heartbeat (absent in locks written before leases: their start counts).
    #[serde(default)]
    pub renewed_unix: Option<f64>,
    /// The holder's lease in seconds (absent: the reader's own lease).
    #[serde(default)]
    pub lease_s: Option<f64>,
    /// Unique per acquisition: tells the holder's own lock from a successor's.
    #[serde(default)]
    pub token: String,
}

impl LockInfo {
    /// Seconds since the last heartbeat (or the start).
    fn silent_for(&self, now: f64) -> f64 {
        now - self.renewed_unix.unwrap_or(self.started_unix)
    }

    fn lease(&self) -> f64 {
        self.lease_s.unwrap_or_else(|| lease().as_secs_f64())
    }
}

/// The lease after which an unrenewed lock is taken over (`OTT3R_LOCK_LEASE`, seconds).
pub fn lease() -> Duration {
    std::env::var("OTT3R_LOCK_LEASE")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s > 0.0)
        .map(Duration::from_secs_f64)
        .unwrap_or(Duration::from_secs(120))
}

pub fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most `len` bytes into the buffer we own.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr() as *mut libc::c_char, buf.len()) };
    if rc != 0 {
        return "unknown".into();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

pub fn now_unix() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// Why the holder of `o` is gone, or `None` while it may be alive.
fn gone(o: &LockInfo) -> Option<String> {
    if o.host == hostname() && !pid_alive(o.pid) {
        return Some(format!("pid {} is no longer running", o.pid));
    }
    let silent = o.silent_for(now_unix());
    if silent > o.lease() {
        return Some(format!(
            "not renewed for {silent:.0} s, longer than its lease of {:.0} s",
            o.lease()
        ));
    }
    None
}

/// What the heartbeat thread and the holder share.
struct Held {
    store: Store,
    key: String,
    info: Mutex<(LockInfo, Option<String>)>,
    /// Set when a renewal found the lock taken over: the message for the run.
    lost: Mutex<Option<String>>,
    done: AtomicBool,
}

/// Every lock this process holds, so that abandoning after SIGTERM releases them all.
static HELD: Mutex<Vec<std::sync::Weak<Held>>> = Mutex::new(Vec::new());

/// A held lock, renewed while held; released when dropped.
pub struct Lock {
    held: Arc<Held>,
    heartbeat: Option<std::thread::JoinHandle<()>>,
}

enum Takeover {
    Taken(Option<String>),
    Lost,
}

impl Lock {
    pub fn acquire(store: &Store, shard: Option<(usize, usize)>) -> Result<Lock> {
        Self::acquire_with(store, shard, lease())
    }

    /// [`Lock::acquire`] with an explicit lease.
    pub fn acquire_with(
        store: &Store,
        shard: Option<(usize, usize)>,
        lease: Duration,
    ) -> Result<Lock> {
        let key = match shard {
            Some((i, n)) => format!("_locks/shard-{i}-of-{n}"),
            None => "_locks/run".to_string(),
        };
        let now = now_unix();
        let me = LockInfo {
            host: hostname(),
            pid: std::process::id(),
            started_unix: now,
            command: std::env::args().collect::<Vec<_>>().join(" "),
            renewed_unix: Some(now),
            lease_s: Some(lease.as_secs_f64()),
            token: format!(
                "{}-{}-{}",
                hostname(),
                std::process::id(),
                blake3::hash(format!("{now}{key}{:?}", Instant::now()).as_bytes()).to_hex()
            ),
        };
        let body = encode(&me);
        for _attempt in 0..5 {
            let e_tag = if store.put_if_absent(&key, body.clone())? {
                store.head(&key)?.and_then(|o| o.e_tag)
            } else {
                let Some((bytes, tag)) = store.get_tagged(&key)? else {
                    continue; // released between our attempt and this read
                };
                let other = parse(store, &key, &bytes)?;
                let Some(why) = gone(&other) else {
                    return Err(Error::Locked(describe(store, &key, &other)));
                };
                tracing::warn!(
                    "taking over the lock `{}` of pid {} on host `{}` (`{}`): {why}",
                    store.display(&key),
                    other.pid,
                    other.host,
                    other.command
                );
                match take_over(store, &key, &bytes, tag.as_deref(), &body)? {
                    Takeover::Taken(t) => t,
                    Takeover::Lost => continue,
                }
            };
            let lock = Lock::hold(store, &key, me.clone(), e_tag, lease);
            // Conflicts between the run lock and shard locks are checked after creating
            // ours, so two racing runs cannot both miss each other.
            return match first_live_conflict(store, &key)? {
                None => Ok(lock),
                Some(msg) => {
                    drop(lock);
                    Err(Error::Locked(msg))
                }
            };
        }
        Err(Error::Locked(format!(
            "could not take the lock `{}`",
            store.display(&key)
        )))
    }

    fn hold(
        store: &Store,
        key: &str,
        me: LockInfo,
        e_tag: Option<String>,
        lease: Duration,
    ) -> Lock {
        let held = Arc::new(Held {
            store: store.clone(),
            key: key.to_string(),
            info: Mutex::new((me, e_tag)),
            lost: Mutex::new(None),
            done: AtomicBool::new(false),
        });
        crate::signals::hold();
        HELD.lock().expect("held locks").push(Arc::downgrade(&held));
        let h = held.clone();
        let heartbeat = std::thread::Builder::new()
            .name("ott3r-lock".into())
            .spawn(move || heartbeat(&h, lease))
            .ok();
        Lock { held, heartbeat }
    }

    /// Set when this run lost its lock to another (it stalled longer than its lease).
    pub fn lost(&self) -> Option<String> {
        self.held.lost.lock().expect("lock state").clone()
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        self.held.done.store(true, Ordering::SeqCst);
        if let Some(t) = self.heartbeat.take() {
            let _ = t.join();
        }
        release_if_mine(&self.held);
        crate::signals::release();
    }
}

/// Deletes the lock unless a successor holds it now.
fn release_if_mine(h: &Held) {
    let token = h.info.lock().expect("lock state").0.token.clone();
    let mine = match h.store.get(&h.key) {
        Ok(Some(b)) => serde_json::from_slice::<LockInfo>(&b)
            .map(|o| o.token == token)
            .unwrap_or(false),
        _ => false,
    };
    if mine {
        let _ = h.store.delete(&h.key);
    }
}

fn heartbeat(h: &Held, lease: Duration) {
    let every = (lease / 4).max(Duration::from_millis(50));
    let tick = Duration::from_millis(100).min(every);
    let mut next = Instant::now() + every;
    while !h.done.load(Ordering::SeqCst) {
        std::thread::sleep(tick);
        if crate::signals::abandon_now() {
            // The part in flight outlived the grace after SIGTERM (or a second one came):
            // leave now, so the scheduler's SIGKILL finds nothing held.
            let all: Vec<Arc<Held>> = HELD
                .lock()
                .map(|v| v.iter().filter_map(|w| w.upgrade()).collect())
                .unwrap_or_default();
            for other in all {
                release_if_mine(&other);
            }
            tracing::warn!(
                "SIGTERM: the part in flight did not finish within {:.0} s; abandoned (it is redone by the next run)",
                crate::signals::grace().as_secs_f64()
            );
            std::process::exit(crate::signals::EXIT_REQUEUE as i32);
        }
        if Instant::now() < next || h.lost.lock().expect("lock state").is_some() {
            continue;
        }
        next = match renew(h) {
            Ok(()) => Instant::now() + every,
            Err(e) => {
                tracing::warn!(
                    "could not renew the lock `{}`: {e}",
                    h.store.display(&h.key)
                );
                Instant::now() + every.min(Duration::from_secs(5))
            }
        };
    }
}

fn renew(h: &Held) -> Result<()> {
    let mut g = h.info.lock().expect("lock state");
    let (info, tag) = &mut *g;
    let mut next = info.clone();
    next.renewed_unix = Some(now_unix());
    let body = encode(&next);
    let swapped = match tag.as_deref() {
        Some(t) => h.store.put_if_match(&h.key, body.clone(), t)?,
        None => Swap::Unsupported,
    };
    let outcome = match swapped {
        Swap::Replaced(t) => Some(t),
        Swap::Changed => None,
        // Local disks: check the holder, then overwrite (the window is one read and one
        // rename; a takeover needs the lease to pass first). No tag is kept: this store
        // refuses `If-Match` every time, so later renewals do not ask again.
        Swap::Unsupported => match h.store.get(&h.key)? {
            Some(b) if parse_quiet(&b).is_some_and(|o| o.token == info.token) => {
                h.store.put(&h.key, body)?;
                Some(None)
            }
            _ => None,
        },
    };
    match outcome {
        Some(t) => {
            *info = next;
            *tag = t;
        }
        None => {
            let now = h.store.get(&h.key)?.and_then(|b| parse_quiet(&b));
            let by = now
                .map(|o| format!("pid {} on host `{}` (`{}`)", o.pid, o.host, o.command))
                .unwrap_or_else(|| "nobody (it was deleted)".into());
            let msg = format!(
                "lost the workdir lock `{}`: it was taken over by {by} after this run did not renew it within its lease of {:.0} s; this run stops without committing",
                h.store.display(&h.key),
                info.lease()
            );
            tracing::error!("{msg}");
            *h.lost.lock().expect("lock state") = Some(msg);
        }
    }
    Ok(())
}

/// Replaces the stale lock `stale` (read with ETag `tag`) by `body`, unless someone else did
/// first.
fn take_over(
    store: &Store,
    key: &str,
    stale: &Bytes,
    tag: Option<&str>,
    body: &Bytes,
) -> Result<Takeover> {
    if let Some(t) = tag {
        match store.put_if_match(key, body.clone(), t)? {
            Swap::Replaced(t) => return Ok(Takeover::Taken(t)),
            Swap::Changed => return Ok(Takeover::Lost),
            Swap::Unsupported => {}
        }
    }
    if let Some(path) = store.local_path(key) {
        // Claim the stale file by renaming it: of several racing takers one rename succeeds.
        let claimed = path.with_extension(format!("stale-{}", std::process::id()));
        match std::fs::rename(&path, &claimed) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Takeover::Lost),
            Err(e) => {
                return Err(Error::store_from(
                    format!("cannot take over the lock `{}`", path.display()),
                    e,
                ))
            }
        }
        let moved = std::fs::read(&claimed).unwrap_or_default();
        if moved != stale.as_ref() {
            // The holder renewed between our read and the rename: give it back.
            let _ = std::fs::hard_link(&claimed, &path);
            let _ = std::fs::remove_file(&claimed);
            return Ok(Takeover::Lost);
        }
        let _ = std::fs::remove_file(&claimed);
    } else {
        tracing::warn!(
            "store `{}` has no conditional update; taking over the lock is best-effort",
            store.url()
        );
        store.delete(key)?;
    }
    if store.put_if_absent(key, body.clone())? {
        Ok(Takeover::Taken(store.head(key)?.and_then(|o| o.e_tag)))
    } else {
        Ok(Takeover::Lost)
    }
}

fn encode(info: &LockInfo) -> Bytes {
    Bytes::from(serde_json::to_vec_pretty(info).expect("lock info serializes"))
}

fn parse_quiet(b: &[u8]) -> Option<LockInfo> {
    serde_json::from_slice(b).ok()
}

/// The lock record in `b`, or an error that says how to clear an unreadable one.
fn parse(store: &Store, key: &str, b: &[u8]) -> Result<LockInfo> {
    serde_json::from_slice::<LockInfo>(b).map_err(|e| {
        // Nobody can tell whether the writer of an unreadable lock is alive: say what is
        // wrong and how to clear it, never remove it silently.
        let what = if b.iter().all(|c| c.is_ascii_whitespace()) {
            "empty".to_string()
        } else {
            format!("not a lock record ({} bytes: {e})", b.len())
        };
        let path = store
            .local_path(key)
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| store.display(key));
        Error::Locked(format!(
            "the lock file `{path}` is {what}, so whether a run holds it is unknown; if no ott3r run uses workdir `{}`, delete it (`rm {path}`) and rerun",
            store.url()
        ))
    })
}

fn describe(store: &Store, key: &str, o: &LockInfo) -> String {
    format!(
        "workdir `{}` is in use: `{}` is held by pid {} on host `{}` (`{}`, renewed {:.0} s ago, lease {:.0} s); wait for that run to finish, or if it is dead remove `{}` (a lock not renewed within its lease is taken over by the next run)",
        store.url(),
        key,
        o.pid,
        o.host,
        o.command,
        o.silent_for(now_unix()).max(0.0),
        o.lease(),
        store.display(key)
    )
}

/// The shard locks live now (the `i-of-n` of each), for `status`.
pub fn live_shards(store: &Store) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for o in store.list("_locks")? {
        let Some(name) = o.key.strip_prefix("_locks/shard-") else {
            continue;
        };
        if let Some(info) = store.get(&o.key)?.and_then(|b| parse_quiet(&b)) {
            if gone(&info).is_none() {
                out.push(name.to_string());
            }
        }
    }
    Ok(out)
}

fn first_live_conflict(store: &Store, mine: &str) -> Result<Option<String>> {
    for o in store.list("_locks")? {
        if o.key == mine {
            continue;
        }
        let conflicts = mine == "_locks/run" || o.key == "_locks/run";
        if !conflicts {
            continue;
        }
        let Some(info) = store.get(&o.key)?.and_then(|b| parse_quiet(&b)) else {
            continue;
        };
        if let Some(why) = gone(&info) {
            tracing::warn!(
                "removing the lock `{}` of pid {} on host `{}`: {why}",
                store.display(&o.key),
                info.pid,
                info.host
            );
            store.delete(&o.key)?;
            continue;
        }
        return Ok(Some(describe(store, &o.key, &info)));
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn foreign(host: &str, pid: u32, renewed_ago: f64, lease_s: f64) -> Bytes {
        let now = now_unix();
        encode(&LockInfo {
            host: host.into(),
            pid,
            started_unix: now - renewed_ago - 1.0,
            command: "ott3r run elsewhere".into(),
            renewed_unix: Some(now - renewed_ago),
            lease_s: Some(lease_s),
            token: "theirs".into(),
        })
    }

    #[test]
    fn second_run_lock_refuses_and_stale_lock_is_replaced() {
        let d = tempfile::tempdir().unwrap();
        let s = Store::open(d.path().to_str().unwrap()).unwrap();
        let a = Lock::acquire(&s, None).unwrap();
        let e = Lock::acquire(&s, None).err().unwrap().to_string();
        assert!(
            e.contains("is in use") && e.contains(&format!("pid {}", std::process::id())),
            "{e}"
        );
        // Shards exclude the unsharded run but not each other.
        drop(a);
        let s0 = Lock::acquire(&s, Some((0, 2))).unwrap();
        let s1 = Lock::acquire(&s, Some((1, 2))).unwrap();
        assert!(Lock::acquire(&s, None).is_err());
        drop((s0, s1));
        assert!(s.list("_locks").unwrap().is_empty(), "released on drop");
        // A lock whose process is gone is taken over.
        s.put("_locks/run", foreign(&hostname(), 999_999_999, 0.0, 600.0))
            .unwrap();
        let _c = Lock::acquire(&s, None).unwrap();
    }

    #[test]
    fn another_hosts_lock_is_taken_over_only_after_its_lease() {
        let d = tempfile::tempdir().unwrap();
        let s = Store::open(d.path().to_str().unwrap()).unwrap();
        // Renewed 5 s ago with a 60 s lease: alive, whatever its pid.
        s.put("_locks/run", foreign("node-07", 1, 5.0, 60.0))
            .unwrap();
        let e = Lock::acquire(&s, None).err().unwrap().to_string();
        assert!(
            e.contains("host `node-07`") && e.contains("lease 60 s"),
            "{e}"
        );
        // Silent for 90 s with a 60 s lease: taken over, and the new lock is ours.
        s.put("_locks/run", foreign("node-07", 1, 90.0, 60.0))
            .unwrap();
        let l = Lock::acquire(&s, None).unwrap();
        let now: LockInfo = serde_json::from_slice(&s.get("_locks/run").unwrap().unwrap()).unwrap();
        assert_eq!((now.host, now.pid), (hostname(), std::process::id()));
        assert!(l.lost().is_none());
        // A stale shard lock does not block the run lock either.
        drop(l);
        s.put("_locks/shard-1-of-4", foreign("node-03", 1, 500.0, 120.0))
            .unwrap();
        let _r = Lock::acquire(&s, None).unwrap();
        assert!(s.get("_locks/shard-1-of-4").unwrap().is_none());
    }

    #[test]
    fn the_heartbeat_renews_and_notices_a_takeover() {
        let d = tempfile::tempdir().unwrap();
        let s = Store::open(d.path().to_str().unwrap()).unwrap();
        let lease = Duration::from_millis(400);
        let l = Lock::acquire_with(&s, Some((0, 3)), lease).unwrap();
        let first: LockInfo =
            serde_json::from_slice(&s.get("_locks/shard-0-of-3").unwrap().unwrap()).unwrap();
        // Three leases later the lock is still fresh: it was renewed meanwhile.
        std::thread::sleep(lease * 3);
        let later: LockInfo =
            serde_json::from_slice(&s.get("_locks/shard-0-of-3").unwrap().unwrap()).unwrap();
        assert!(
            later.renewed_unix > first.renewed_unix,
            "{first:?} {later:?}"
        );
        assert!(gone(&later).is_none());
        assert!(Lock::acquire_with(&s, Some((0, 3)), lease).is_err());
        // Someone else's lock in its place (a takeover while this process stalled): the
        // next renewal says so, and dropping ours leaves theirs alone.
        s.put("_locks/shard-0-of-3", foreign("node-09", 7, 0.0, 60.0))
            .unwrap();
        let t = Instant::now();
        while l.lost().is_none() && t.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let msg = l.lost().expect("the takeover is noticed");
        assert!(
            msg.contains("node-09") && msg.contains("stops without committing"),
            "{msg}"
        );
        drop(l);
        let still: LockInfo =
            serde_json::from_slice(&s.get("_locks/shard-0-of-3").unwrap().unwrap()).unwrap();
        assert_eq!(still.host, "node-09");
    }
}
