//! Content hashes of the files recipes and tables name (images, depth maps, CSVs, weights),
//! with a stat cache, and the rule that makes workdirs relocatable.
//!
//! **Stat cache.** Hashing every image of a 667K-image corpus on every run would take minutes,
//! so, as cargo and DVC do, a file's hash is kept with its `(size, mtime, inode)` in
//! `<workdir>/_cache/file-hashes.tsv`: an unchanged file costs a `stat`, a changed one a
//! hash. A file rewritten within the same second with the same size and inode can fool any
//! stat cache; `--verify` hashes everything afresh.
//!
//! **Workdir-relative paths.** Tables name the files a stage wrote inside its workdir relative
//! to the workdir (`synthetic/scenes/room000/rgb/0000.png`), and files outside it as absolute
//! paths or URLs (as the manifest names them). [`resolve`] turns a table's path into one to
//! open, against the workdir of the running engine ([`set_workdir`]), so a copied, moved or
//! synced workdir reads its own files.
//!
//! The state is per process (the `ott3r` binary runs one engine); [`set_workdir`] switches it.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use bytes::Bytes;

use crate::store::Store;

/// Where the stat cache lives in a workdir.
pub const CACHE_KEY: &str = "_cache/file-hashes.tsv";
/// Entries added or changed since [`CACHE_KEY`] was last written: a run that hashes a few new
/// files writes these, not the whole cache again (rewriting 270K entries cost 0.2 s a save).
/// Folded into the cache once it holds an eighth of the entries.
pub const DELTA_KEY: &str = "_cache/file-hashes.delta.tsv";

#[derive(Debug, Clone, PartialEq, Eq)]
struct Stat {
    size: u64,
    mtime_ns: i128,
    ino: u64,
}

#[derive(Default)]
struct State {
    workdir: Option<Store>,
    /// Absolute path (or URL) -> its stat when hashed, and the hash.
    entries: HashMap<String, (Stat, String)>,
    /// The keys of the entries that are not in [`CACHE_KEY`] as written (they are in
    /// [`DELTA_KEY`] or new in this process).
    delta: HashSet<String>,
    /// Entries added or changed since the cache was read.
    dirty: bool,
    /// Files hashed (cache misses) and stat hits since the workdir was set, for benchmarks.
    hashed: u64,
    hits: u64,
    /// What a planning under [`record`] hashed.
    recording: Option<Recording>,
}

/// The files one planning hashed, for the plan memo (`crate::plan_memo`).
#[derive(Default)]
struct Recording {
    seen: HashMap<String, (Stat, String)>,
    /// Something was hashed that a later `stat` cannot vouch for: an object-store URL (its
    /// ETag needs a request), a folder (a file added to it changes its hash, and no recorded
    /// stat shows that), or a file that changed while it was read.
    unvouched: bool,
}

/// A file as a planning saw it: its stat and content hash (see [`record`], [`unchanged`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Seen {
    /// The path as opened (absolute, or as the table named it).
    pub path: String,
    pub size: u64,
    /// Modification time, nanoseconds since the epoch.
    pub mtime_ns: i64,
    pub ino: u64,
    pub hash: String,
}

static STATE: Mutex<Option<State>> = Mutex::new(None);

fn with<T>(f: impl FnOnce(&mut State) -> T) -> T {
    let mut g = STATE.lock().unwrap_or_else(|p| p.into_inner());
    f(g.get_or_insert_with(State::default))
}

/// Makes `store` the workdir that relative table paths resolve against, and reads its stat
/// cache (an unreadable cache is ignored: every file is hashed once more).
pub fn set_workdir(store: &Store) {
    let read = |key: &str| match store.get(key) {
        Ok(Some(b)) => parse_cache(&b),
        _ => HashMap::new(),
    };
    let mut entries = read(CACHE_KEY);
    let mut delta = HashSet::new();
    for (k, v) in read(DELTA_KEY) {
        delta.insert(k.clone());
        entries.insert(k, v);
    }
    with(|s| {
        *s = State {
            workdir: Some(store.clone()),
            entries,
            delta,
            ..State::default()
        };
    });
}

impl State {
    fn insert(&mut self, key: String, st: Stat, hash: String) {
        self.delta.insert(key.clone());
        self.entries.insert(key, (st, hash));
        self.dirty = true;
        self.hashed += 1;
    }
}

/// The cache file's text: a header, then one sorted line per entry.
fn render<'a>(rows: impl Iterator<Item = (&'a String, &'a (Stat, String))>) -> String {
    use std::fmt::Write;
    let mut rows: Vec<_> = rows.collect();
    rows.sort_unstable_by(|a, b| a.0.cmp(b.0));
    let mut out = String::with_capacity(rows.len() * 120 + 40);
    out.push_str("path\tsize\tmtime_ns\tino\tblake3\n");
    for (p, (st, h)) in rows {
        if p.contains(['\\', '\t', '\n']) {
            out.push_str(&escape(p));
        } else {
            out.push_str(p);
        }
        let _ = writeln!(out, "\t{}\t{}\t{}\t{h}", st.size, st.mtime_ns, st.ino);
    }
    out
}

/// Writes the stat cache back when it changed: the entries new since the cache was last
/// written as [`DELTA_KEY`], or, once they are an eighth of all, the whole cache (and the
/// delta removed). Failure to write only costs time later, so it is logged, not raised.
pub fn save(store: &Store) {
    let writes = with(|s| {
        if !s.dirty {
            return None;
        }
        s.dirty = false;
        if s.delta.len() * 8 >= s.entries.len() {
            s.delta.clear();
            Some((render(s.entries.iter()), true))
        } else {
            let delta = s.delta.iter().filter_map(|k| s.entries.get_key_value(k));
            Some((render(delta), false))
        }
    });
    let Some((body, whole)) = writes else {
        return;
    };
    let res = if whole {
        store
            .put(CACHE_KEY, Bytes::from(body))
            .and_then(|_| store.delete(DELTA_KEY))
    } else {
        store.put(DELTA_KEY, Bytes::from(body)).map(|_| ())
    };
    if let Err(e) = res {
        tracing::warn!("could not write the file-hash cache: {e}");
    }
}

/// (files hashed, stat-cache hits) since the workdir was set.
pub fn counters() -> (u64, u64) {
    with(|s| (s.hashed, s.hits))
}

fn escape(p: &str) -> String {
    p.replace('\\', "\\\\")
        .replace('\t', "\\t")
        .replace('\n', "\\n")
}

fn unescape(p: &str) -> String {
    let mut out = String::with_capacity(p.len());
    let mut it = p.chars();
    while let Some(c) = it.next() {
        if c == '\\' {
            match it.next() {
                Some('t') => out.push('\t'),
                Some('n') => out.push('\n'),
                Some(o) => out.push(o),
                None => {}
            }
        } else {
            out.push(c);
        }
    }
    out
}

fn parse_cache(b: &[u8]) -> HashMap<String, (Stat, String)> {
    let text = String::from_utf8_lossy(b);
    // One pass, no per-line vectors; paths are unescaped only when they hold a `\\`
    // (a 269K-entry cache is read at the start of every run).
    let mut out = HashMap::with_capacity(text.len() / 120);
    for line in text.lines().skip(1) {
        let mut f = line.split('\t');
        let (Some(p), Some(size), Some(mtime_ns), Some(ino), Some(h), None) =
            (f.next(), f.next(), f.next(), f.next(), f.next(), f.next())
        else {
            continue;
        };
        let (Ok(size), Ok(mtime_ns), Ok(ino)) = (size.parse(), mtime_ns.parse(), ino.parse())
        else {
            continue;
        };
        let path = if p.contains('\\') {
            unescape(p)
        } else {
            p.to_string()
        };
        out.insert(
            path,
            (
                Stat {
                    size,
                    mtime_ns,
                    ino,
                },
                h.to_string(),
            ),
        );
    }
    out
}

/// A table's path as one to open: URLs and absolute paths as they are; a relative path
/// against the current workdir (a local path, or the workdir's URL for object stores).
pub fn resolve(path: &str) -> String {
    if path.contains("://") || Path::new(path).is_absolute() {
        return path.to_string();
    }
    with(|s| match &s.workdir {
        Some(w) => match w.local_path(path) {
            Some(p) => p.display().to_string(),
            None => w.display(path),
        },
        None => path.to_string(),
    })
}

/// How a stage names a file it wrote at store key `key` in a table: relative to the workdir
/// (see the module doc).
pub fn table_path(key: &str) -> String {
    key.trim_start_matches('/').to_string()
}

fn stat(p: &Path) -> std::io::Result<Stat> {
    let m = std::fs::metadata(p)?;
    let mtime_ns = m
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_nanos() as i128)
        .unwrap_or(0);
    #[cfg(unix)]
    let ino = std::os::unix::fs::MetadataExt::ino(&m);
    #[cfg(not(unix))]
    let ino = 0;
    Ok(Stat {
        size: m.len(),
        mtime_ns,
        ino,
    })
}

/// Content hash (blake3 hex) of one local file, through the stat cache.
pub fn hash_file(p: &Path) -> std::io::Result<String> {
    // A planning that could not read a file must not be memoized: the file may appear.
    hash_file_cached(p).inspect_err(|_| unvouched())
}

fn hash_file_cached(p: &Path) -> std::io::Result<String> {
    let st = stat(p)?;
    let key = p.display().to_string();
    let hit = with(|s| match s.entries.get(&key) {
        Some((old, h)) if *old == st => {
            s.hits += 1;
            let h = h.clone();
            if let Some(r) = &mut s.recording {
                r.seen.insert(key.clone(), (st.clone(), h.clone()));
            }
            Some(h)
        }
        _ => None,
    });
    if let Some(h) = hit {
        return Ok(h);
    }
    let mut h = blake3::Hasher::new();
    h.update_reader(std::fs::File::open(p)?)?;
    let h = h.finalize().to_hex().to_string();
    // Stat again: a file written while it was read is not cached.
    if stat(p)? == st {
        with(|s| {
            if let Some(r) = &mut s.recording {
                r.seen.insert(key.clone(), (st.clone(), h.clone()));
            }
            s.insert(key, st, h.clone())
        });
    } else {
        unvouched();
    }
    Ok(h)
}

/// A stat's mtime as the memo stores it (nanoseconds fit an i64 until the year 2262).
fn mtime_i64(ns: i128) -> i64 {
    ns.clamp(i64::MIN as i128, i64::MAX as i128) as i64
}

fn unvouched() {
    with(|s| {
        if let Some(r) = &mut s.recording {
            r.unvouched = true;
        }
    });
}

/// Runs `f` (a stage planning its part keys) and returns, with its result, every file it
/// hashed through this module with the stat it had; `None` where something it hashed cannot
/// be vouched for by a `stat` later (see `Recording::unvouched`). Plannings are one at a
/// time (the engine plans stages in order); the stage may hash from many threads.
pub fn record<T>(f: impl FnOnce() -> T) -> (T, Option<Vec<Seen>>) {
    with(|s| s.recording = Some(Recording::default()));
    let out = f();
    let rec = with(|s| s.recording.take()).unwrap_or_default();
    if rec.unvouched {
        return (out, None);
    }
    let mut seen: Vec<Seen> = rec
        .seen
        .into_iter()
        .map(|(path, (st, hash))| Seen {
            path,
            size: st.size,
            mtime_ns: mtime_i64(st.mtime_ns),
            ino: st.ino,
            hash,
        })
        .collect();
    seen.sort_unstable_by(|a, b| a.path.cmp(&b.path));
    (out, Some(seen))
}

/// Whether every file still has the stat it had when [`record`] saw it (so, as for the stat
/// cache, the same content). One `stat` per file, spread over the machine's cores: this is
/// the whole cost of a memoized planning.
pub fn unchanged(seen: &[Seen]) -> bool {
    let same = |s: &Seen| {
        stat(Path::new(&s.path)).is_ok_and(|st| {
            st.size == s.size && st.ino == s.ino && mtime_i64(st.mtime_ns) == s.mtime_ns
        })
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if threads < 2 || seen.len() < 4096 {
        return seen.iter().all(same);
    }
    let chunk = seen.len().div_ceil(threads);
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|sc| {
        let handles: Vec<_> = seen
            .chunks(chunk)
            .map(|c| {
                let stop = &stop;
                sc.spawn(move || {
                    for s in c {
                        if stop.load(std::sync::atomic::Ordering::Relaxed) {
                            return false;
                        }
                        if !same(s) {
                            stop.store(true, std::sync::atomic::Ordering::Relaxed);
                            return false;
                        }
                    }
                    true
                })
            })
            .collect();
        handles.into_iter().all(|h| h.join().unwrap_or(false))
    })
}

/// Content hash of a local file, or of a folder (relative names and contents, sorted).
pub fn hash_path(p: &Path) -> std::io::Result<String> {
    if std::fs::metadata(p)?.is_file() {
        return hash_file(p);
    }
    unvouched();
    let mut files = Vec::new();
    fn walk(root: &Path, d: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
        for e in std::fs::read_dir(d)? {
            let e = e?;
            let path = e.path();
            if e.file_type()?.is_dir() {
                walk(root, &path, out)?;
            } else {
                out.push(path.strip_prefix(root).unwrap_or(&path).to_path_buf());
            }
        }
        Ok(())
    }
    walk(p, p, &mut files)?;
    files.sort();
    let mut h = blake3::Hasher::new();
    for f in files {
        h.update(f.to_string_lossy().as_bytes());
        h.update(&[0]);
        h.update(hash_file(&p.join(&f))?.as_bytes());
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Why a file a table names cannot be hashed.
#[derive(Debug, thiserror::Error)]
pub enum HashError {
    /// An object-store URL with a bucket and no key.
    #[error("`{0}` names no object")]
    NoObject(String),
    /// The file or object is not there (`source`: the local file's `NotFound`).
    #[error("`{path}` does not exist")]
    Missing {
        path: String,
        #[source]
        source: Option<std::io::Error>,
    },
    #[error("cannot read `{path}`: {source}")]
    Unreadable {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The object store does not open or answer.
    #[error(transparent)]
    Store(#[from] crate::error::Error),
}

/// Content hash of a file a table names (resolved with [`resolve`]): a local file through the
/// stat cache; an object-store URL by its bytes, cached under its size and ETag (so it is
/// fetched once, and an object and a local copy of it hash alike).
pub fn hash_named(path: &str) -> Result<String, HashError> {
    hash_named_cached(path).inspect_err(|_| unvouched())
}

fn hash_named_cached(path: &str) -> Result<String, HashError> {
    let full = resolve(path);
    let missing = |source| HashError::Missing {
        path: full.clone(),
        source,
    };
    if let Some((scheme, rest)) = full.split_once("://") {
        if scheme != "file" {
            let (bucket, key) = rest
                .split_once('/')
                .ok_or_else(|| HashError::NoObject(full.clone()))?;
            unvouched();
            let store = Store::open(&format!("{scheme}://{bucket}"))?;
            let info = store.head(key)?.ok_or_else(|| missing(None))?;
            let st = info.e_tag.as_ref().map(|tag| {
                let t = blake3::hash(tag.as_bytes());
                Stat {
                    size: info.size,
                    mtime_ns: 0,
                    ino: u64::from_le_bytes(t.as_bytes()[..8].try_into().expect("8 bytes")),
                }
            });
            if let Some(st) = &st {
                let hit = with(|s| match s.entries.get(&full) {
                    Some((old, h)) if old == st => {
                        s.hits += 1;
                        Some(h.clone())
                    }
                    _ => None,
                });
                if let Some(h) = hit {
                    return Ok(h);
                }
            }
            let b = store.get(key)?.ok_or_else(|| missing(None))?;
            let h = crate::fingerprint::hash_bytes(&b);
            if let Some(st) = st {
                with(|s| s.insert(full.clone(), st, h.clone()));
            }
            return Ok(h);
        }
        return hash_file(Path::new(rest)).map_err(|source| HashError::Unreadable {
            path: full.clone(),
            source,
        });
    }
    hash_file(Path::new(&full)).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            missing(Some(e))
        } else {
            HashError::Unreadable {
                path: full.clone(),
                source: e,
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stat cache is per process: tests that hash files take turns, so one test's
    /// counters and workdir are its own.
    static SERIAL: Mutex<()> = Mutex::new(());

    fn serial() -> std::sync::MutexGuard<'static, ()> {
        SERIAL.lock().unwrap_or_else(|p| p.into_inner())
    }

    #[test]
    fn cache_round_trips_odd_paths() {
        let mut m = HashMap::new();
        m.insert(
            "/a\tb\\c\nd.png".to_string(),
            (
                Stat {
                    size: 3,
                    mtime_ns: -5,
                    ino: 9,
                },
                "ff".to_string(),
            ),
        );
        m.insert(
            "/plain/x.png".to_string(),
            (
                Stat {
                    size: 1,
                    mtime_ns: 2,
                    ino: 3,
                },
                "aa".to_string(),
            ),
        );
        assert_eq!(parse_cache(render(m.iter()).as_bytes()), m);
    }

    #[test]
    fn a_recording_lists_the_files_hashed_and_refuses_what_a_stat_cannot_vouch_for() {
        let _g = serial();
        let d = tempfile::tempdir().unwrap();
        let (a, b) = (d.path().join("a.npy"), d.path().join("b.npy"));
        std::fs::write(&a, b"one").unwrap();
        std::fs::write(&b, b"two").unwrap();
        let (h, seen) = record(|| {
            // Twice, from two threads: one entry.
            std::thread::scope(|sc| {
                sc.spawn(|| hash_file(&a).unwrap());
                sc.spawn(|| hash_file(&a).unwrap());
            });
            hash_named(&b.display().to_string()).unwrap()
        });
        let seen = seen.expect("local files are vouched for by their stat");
        assert_eq!(h, crate::fingerprint::hash_bytes(b"two"));
        let paths: Vec<&str> = seen.iter().map(|s| s.path.as_str()).collect();
        assert_eq!(paths, [a.display().to_string(), b.display().to_string()]);
        assert_eq!(seen[0].hash, crate::fingerprint::hash_bytes(b"one"));
        assert!(unchanged(&seen));
        // Rewritten with another size: no longer the file the planning saw.
        std::fs::write(&a, b"other").unwrap();
        assert!(!unchanged(&seen));
        // A file that could not be read (it may appear later) and a folder (a file may be
        // added to it) make the planning unmemoizable.
        let (_, seen) = record(|| hash_named(&d.path().join("missing.npy").display().to_string()));
        assert!(seen.is_none());
        let (_, seen) = record(|| hash_path(d.path()).unwrap());
        assert!(seen.is_none());
        // Outside a recording nothing is kept.
        hash_file(&b).unwrap();
        assert!(with(|s| s.recording.is_none()));
    }

    /// The only test here that sets the process's workdir.
    #[test]
    fn a_few_new_hashes_go_to_the_delta_and_many_rewrite_the_cache() {
        let _turn = serial();
        let d = tempfile::tempdir().unwrap();
        let store = Store::open(&d.path().join("work").display().to_string()).unwrap();
        let files = d.path().join("files");
        std::fs::create_dir_all(&files).unwrap();
        let write = |i: usize| {
            let p = files.join(format!("{i}.txt"));
            std::fs::write(&p, format!("{i}")).unwrap();
            p
        };
        // 20 files: the first save writes the whole cache (everything is new).
        set_workdir(&store);
        for i in 0..20 {
            hash_file(&write(i)).unwrap();
        }
        save(&store);
        assert!(store.get(CACHE_KEY).unwrap().is_some());
        assert!(store.get(DELTA_KEY).unwrap().is_none());
        // Two more: under an eighth, so only the delta is written; a new process sees all 22.
        set_workdir(&store);
        for i in 20..22 {
            hash_file(&write(i)).unwrap();
        }
        save(&store);
        let delta = parse_cache(&store.get(DELTA_KEY).unwrap().unwrap());
        assert_eq!(delta.len(), 2);
        assert_eq!(
            parse_cache(&store.get(CACHE_KEY).unwrap().unwrap()).len(),
            20
        );
        set_workdir(&store);
        for i in 0..22 {
            hash_file(&files.join(format!("{i}.txt"))).unwrap();
        }
        assert_eq!(counters(), (0, 22), "every file a stat-cache hit");
        // Enough new entries: the cache is rewritten whole and the delta removed.
        for i in 22..30 {
            hash_file(&write(i)).unwrap();
        }
        save(&store);
        assert_eq!(
            parse_cache(&store.get(CACHE_KEY).unwrap().unwrap()).len(),
            30
        );
        assert!(store.get(DELTA_KEY).unwrap().is_none());
    }

    #[test]
    fn folder_hash_covers_names_and_contents() {
        let _turn = serial();
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("a.txt"), "1").unwrap();
        let h1 = hash_path(d.path()).unwrap();
        std::fs::write(d.path().join("a.txt"), "2").unwrap();
        let h2 = hash_path(d.path()).unwrap();
        std::fs::rename(d.path().join("a.txt"), d.path().join("b.txt")).unwrap();
        let h3 = hash_path(d.path()).unwrap();
        assert!(h1 != h2 && h2 != h3 && h1 != h3);
    }
}
