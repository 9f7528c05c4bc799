//! The workdir lock: stops two runs from writing the same stages.
//!
//! An unsharded run holds `_locks/run`; a sharded run (`--shard i/n`) holds
//! `_locks/shard-i-of-n`, so the shards of one stage run side by side on many machines while
//! an unsharded run (which commits) excludes them all. Locks are created with a conditional
//! put (atomic on local disks and S3). A lock left by a killed process on this host is
//! noticed (its pid is gone) and replaced; a lock from another host is only ever removed by
//! hand, since we cannot tell whether that run is alive.

use bytes::Bytes;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::store::Store;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LockInfo {
    pub host: String,
    pub pid: u32,
    pub started_unix: f64,
    pub command: String,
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

/// A held lock; released when dropped.
pub struct Lock {
    store: Store,
    key: String,
}

impl Lock {
    pub fn acquire(store: &Store, shard: Option<(usize, usize)>) -> Result<Lock> {
        let key = match shard {
            Some((i, n)) => format!("_locks/shard-{i}-of-{n}"),
            None => "_locks/run".to_string(),
        };
        let me = LockInfo {
            host: hostname(),
            pid: std::process::id(),
            started_unix: now_unix(),
            command: std::env::args().collect::<Vec<_>>().join(" "),
        };
        let body = Bytes::from(serde_json::to_vec_pretty(&me).expect("lock info serializes"));
        for _attempt in 0..3 {
            if store.put_if_absent(&key, body.clone())? {
                let lock = Lock {
                    store: store.clone(),
                    key: key.clone(),
                };
                // Conflicts between the run lock and shard locks are checked after creating
                // ours, so two racing runs cannot both miss each other.
                match first_live_conflict(store, &key)? {
                    None => return Ok(lock),
                    Some(msg) => {
                        drop(lock);
                        return Err(Error::Locked(msg));
                    }
                }
            }
            let other = match store.get(&key)? {
                None => continue, // released between our attempt and this read
                Some(b) => match serde_json::from_slice::<LockInfo>(&b) {
                    Ok(o) => o,
                    // Nobody can tell whether the writer of an unreadable lock is alive:
                    // say what is wrong and how to clear it, never remove it silently.
                    Err(e) => {
                        let what = if b.iter().all(|c| c.is_ascii_whitespace()) {
                            "empty".to_string()
                        } else {
                            format!("not a lock record ({} bytes: {e})", b.len())
                        };
                        let path = store
                            .local_path(&key)
                            .map(|p| p.display().to_string())
                            .unwrap_or_else(|| store.display(&key));
                        return Err(Error::Locked(format!(
                            "the lock file `{path}` is {what}, so whether a run holds it is unknown; if no ott3r run uses workdir `{}`, delete it (`rm {path}`) and rerun",
                            store.url()
                        )));
                    }
                },
            };
            if other.host == me.host && !pid_alive(other.pid) {
                tracing::warn!(
                    "removing stale lock `{}` left by pid {} (no longer running)",
                    store.display(&key),
                    other.pid
                );
                store.delete(&key)?;
                continue;
            }
            return Err(Error::Locked(describe(store, &key, &other)));
        }
        Err(Error::Locked(format!(
            "could not take the lock `{}`",
            store.display(&key)
        )))
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = self.store.delete(&self.key);
    }
}

fn read_lock(store: &Store, key: &str) -> Result<Option<LockInfo>> {
    Ok(store
        .get(key)?
        .and_then(|b| serde_json::from_slice(&b).ok()))
}

fn describe(store: &Store, key: &str, o: &LockInfo) -> String {
    format!(
        "workdir `{}` is in use: `{}` is held by pid {} on host `{}` (`{}`); wait for that run to finish, or if it is dead remove `{}`",
        store.url(),
        key,
        o.pid,
        o.host,
        o.command,
        store.display(key)
    )
}

fn first_live_conflict(store: &Store, mine: &str) -> Result<Option<String>> {
    let host = hostname();
    for o in store.list("_locks")? {
        if o.key == mine {
            continue;
        }
        let conflicts = mine == "_locks/run" || o.key == "_locks/run";
        if !conflicts {
            continue;
        }
        let Some(info) = read_lock(store, &o.key)? else {
            continue;
        };
        if info.host == host && !pid_alive(info.pid) {
            tracing::warn!(
                "removing stale lock `{}` left by pid {}",
                store.display(&o.key),
                info.pid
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
        // A lock whose process is gone is taken over.
        let dead = LockInfo {
            host: hostname(),
            pid: 999_999_999,
            started_unix: 0.0,
            command: "x".into(),
        };
        s.put(
            "_locks/run",
            Bytes::from(serde_json::to_vec(&dead).unwrap()),
        )
        .unwrap();
        let _c = Lock::acquire(&s, None).unwrap();
    }
}
