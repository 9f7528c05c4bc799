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

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use bytes::Bytes;

use crate::store::Store;

/// Where the stat cache lives in a workdir.
pub const CACHE_KEY: &str = "_cache/file-hashes.tsv";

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
    /// Entries added or changed since the cache was read.
    dirty: bool,
    /// Files hashed (cache misses) and stat hits since the workdir was set, for benchmarks.
    hashed: u64,
    hits: u64,
}

static STATE: Mutex<Option<State>> = Mutex::new(None);

fn with<T>(f: impl FnOnce(&mut State) -> T) -> T {
    let mut g = STATE.lock().unwrap_or_else(|p| p.into_inner());
    f(g.get_or_insert_with(State::default))
}

/// Makes `store` the workdir that relative table paths resolve against, and reads its stat
/// cache (an unreadable cache is ignored: every file is hashed once more).
pub fn set_workdir(store: &Store) {
    let entries = match store.get(CACHE_KEY) {
        Ok(Some(b)) => parse_cache(&b),
        _ => HashMap::new(),
    };
    with(|s| {
        *s = State {
            workdir: Some(store.clone()),
            entries,
            ..State::default()
        };
    });
}

/// Writes the stat cache back when it changed. Failure to write it only costs time later,
/// so it is logged, not raised.
pub fn save(store: &Store) {
    let body = with(|s| {
        if !s.dirty {
            return None;
        }
        s.dirty = false;
        let mut rows: Vec<_> = s.entries.iter().collect();
        rows.sort_by(|a, b| a.0.cmp(b.0));
        let mut out = String::with_capacity(rows.len() * 120);
        out.push_str("path\tsize\tmtime_ns\tino\tblake3\n");
        for (p, (st, h)) in rows {
            out.push_str(&format!(
                "{}\t{}\t{}\t{}\t{h}\n",
                escape(p),
                st.size,
                st.mtime_ns,
                st.ino
            ));
        }
        Some(out)
    });
    if let Some(body) = body {
        if let Err(e) = store.put(CACHE_KEY, Bytes::from(body)) {
            tracing::warn!("could not write the file-hash cache: {e}");
        }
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
    let st = stat(p)?;
    let key = p.display().to_string();
    let hit = with(|s| match s.entries.get(&key) {
        Some((old, h)) if *old == st => {
            s.hits += 1;
            Some(h.clone())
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
            s.entries.insert(key, (st, h.clone()));
            s.dirty = true;
            s.hashed += 1;
        });
    }
    Ok(h)
}

/// Content hash of a local file, or of a folder (relative names and contents, sorted).
pub fn hash_path(p: &Path) -> std::io::Result<String> {
    if std::fs::metadata(p)?.is_file() {
        return hash_file(p);
    }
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

/// Content hash of a file a table names (resolved with [`resolve`]): a local file through the
/// stat cache; an object-store URL by its bytes, cached under its size and ETag (so it is
/// fetched once, and an object and a local copy of it hash alike).
pub fn hash_named(path: &str) -> Result<String, String> {
    let full = resolve(path);
    if let Some((scheme, rest)) = full.split_once("://") {
        if scheme != "file" {
            let (bucket, key) = rest
                .split_once('/')
                .ok_or_else(|| format!("`{full}` names no object"))?;
            let store = Store::open(&format!("{scheme}://{bucket}")).map_err(|e| e.to_string())?;
            let info = store
                .head(key)
                .map_err(|e| e.to_string())?
                .ok_or_else(|| format!("`{full}` does not exist"))?;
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
            let b = store
                .get(key)
                .map_err(|e| e.to_string())?
                .ok_or_else(|| format!("`{full}` does not exist"))?;
            let h = crate::fingerprint::hash_bytes(&b);
            if let Some(st) = st {
                with(|s| {
                    s.entries.insert(full.clone(), (st, h.clone()));
                    s.dirty = true;
                    s.hashed += 1;
                });
            }
            return Ok(h);
        }
        return hash_file(Path::new(rest)).map_err(|e| format!("cannot read `{full}`: {e}"));
    }
    hash_file(Path::new(&full)).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            format!("`{full}` does not exist")
        } else {
            format!("cannot read `{full}`: {e}")
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut text = String::from("path\tsize\tmtime_ns\tino\tblake3\n");
        for (p, (st, h)) in &m {
            text.push_str(&format!(
                "{}\t{}\t{}\t{}\t{h}\n",
                escape(p),
                st.size,
                st.mtime_ns,
                st.ino
            ));
        }
        assert_eq!(parse_cache(text.as_bytes()), m);
    }

    #[test]
    fn folder_hash_covers_names_and_contents() {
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
