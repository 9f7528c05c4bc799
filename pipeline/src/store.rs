//! The dataset store: every read and write of a workdir goes through `object_store`, so a
//! workdir may be a local folder, `file:///...` or `s3://bucket/prefix` alike.
//!
//! The engine is synchronous (stages are CPU/GPU bound and run one part at a time); this
//! wrapper owns a small tokio runtime and blocks on it. Never call it from inside an async
//! context.

use std::path::{Path as FsPath, PathBuf};
use std::sync::{Arc, OnceLock};

use bytes::Bytes;
use futures::TryStreamExt;
use object_store::path::Path as ObjPath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};

use crate::error::{Error, Result};

/// The outcome of [`Store::put_if_match`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Swap {
    Replaced(Option<String>),
    Changed,
    Unsupported,
}

/// Size and version tag of one stored object, as a listing reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectInfo {
    /// Key relative to the workdir root, `/`-separated.
    pub key: String,
    pub size: u64,
    /// ETag (S3: MD5 of the body; local: inode-mtime-size). Used only to notice that an
    /// object changed since it was committed, never as a content hash.
    pub e_tag: Option<String>,
}

/// Requests in flight in [`Store::get_many`] and [`Store::put_many`].
const STORE_CONCURRENCY: usize = 32;

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("failed to start the tokio runtime for object_store")
    })
}

/// A workdir opened on an object store.
#[derive(Clone)]
pub struct Store {
    inner: Arc<dyn ObjectStore>,
    root: ObjPath,
    url: String,
    local_root: Option<PathBuf>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("url", &self.url).finish()
    }
}

impl Store {
    /// Opens `workdir`: an absolute local path, a `file://` URL or an object-store URL
    /// (`s3://bucket/prefix`; credentials and endpoint from the usual `AWS_*` variables,
    /// e.g. `AWS_ENDPOINT=http://127.0.0.1:9000 AWS_ALLOW_HTTP=true` for a local server).
    /// A local workdir is created if missing.
    pub fn open(workdir: &str) -> Result<Store> {
        if let Some(rest) = workdir.strip_prefix("file://") {
            return Self::open_local(FsPath::new(rest));
        }
        if workdir.contains("://") {
            let url = url::Url::parse(workdir).map_err(|e| {
                Error::store_from(format!("workdir `{workdir}` is not a valid URL"), e)
            })?;
            let (inner, root): (Arc<dyn ObjectStore>, ObjPath) = match url.scheme() {
                "s3" | "s3a" => {
                    let bucket = url.host_str().unwrap_or_default();
                    let s3 = object_store::aws::AmazonS3Builder::from_env()
                        .with_bucket_name(bucket)
                        .build()
                        .map_err(|e| Error::store_from(format!("workdir `{workdir}`"), e))?;
                    (Arc::new(s3), ObjPath::from(url.path().trim_matches('/')))
                }
                other => {
                    let (s, p) = object_store::parse_url(&url).map_err(|e| {
                        Error::store_from(
                            format!("workdir `{workdir}`: unsupported scheme `{other}`"),
                            e,
                        )
                    })?;
                    (Arc::from(s), p)
                }
            };
            return Ok(Store {
                inner,
                root,
                url: workdir.trim_end_matches('/').to_string(),
                local_root: None,
            });
        }
        Self::open_local(FsPath::new(workdir))
    }

    fn open_local(dir: &FsPath) -> Result<Store> {
        std::fs::create_dir_all(dir).map_err(|e| {
            Error::store_from(format!("cannot create workdir `{}`", dir.display()), e)
        })?;
        let abs = std::fs::canonicalize(dir)
            .map_err(|e| Error::store_from(format!("workdir `{}`", dir.display()), e))?;
        let fs = object_store::local::LocalFileSystem::new_with_prefix(&abs)
            .map_err(|e| Error::store_from(format!("workdir `{}`", abs.display()), e))?
            .with_automatic_cleanup(true);
        Ok(Store {
            inner: Arc::new(fs),
            root: ObjPath::default(),
            url: abs.display().to_string(),
            local_root: Some(abs),
        })
    }

    /// The workdir as the user should read it (absolute path or URL).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The local folder behind this store, when it is a local filesystem.
    pub fn local_root(&self) -> Option<&FsPath> {
        self.local_root.as_deref()
    }

    /// Where `key` is on the local filesystem, when the store is local.
    pub fn local_path(&self, key: &str) -> Option<PathBuf> {
        self.local_root.as_ref().map(|r| r.join(key))
    }

    /// Human-readable location of a key (for messages).
    pub fn display(&self, key: &str) -> String {
        format!("{}/{}", self.url, key)
    }

    fn path(&self, key: &str) -> ObjPath {
        let mut p = self.root.clone();
        for part in key.split('/').filter(|s| !s.is_empty()) {
            p = p.clone().join(part);
        }
        p
    }

    fn rel(&self, p: &ObjPath) -> String {
        let full = p.as_ref();
        let root = self.root.as_ref();
        if root.is_empty() {
            full.to_string()
        } else {
            full.strip_prefix(root)
                .unwrap_or(full)
                .trim_start_matches('/')
                .to_string()
        }
    }

    fn err(&self, key: &str, what: &str, e: object_store::Error) -> Error {
        Error::store_from(format!("{what} `{}`", self.display(key)), e)
    }

    /// Reads a whole object; `None` when it does not exist.
    pub fn get(&self, key: &str) -> Result<Option<Bytes>> {
        runtime().block_on(self.get_async(key))
    }

    async fn get_async(&self, key: &str) -> Result<Option<Bytes>> {
        match self.inner.get(&self.path(key)).await {
            Ok(r) => r.bytes().await.map(Some),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(e),
        }
        .map_err(|e| self.err(key, "cannot read", e))
    }

    /// Writes a whole object atomically (readers see the old or the new object, never a
    /// partial one) and returns its ETag.
    pub fn put(&self, key: &str, data: Bytes) -> Result<Option<String>> {
        runtime().block_on(self.put_async(key, data))
    }

    async fn put_async(&self, key: &str, data: Bytes) -> Result<Option<String>> {
        self.inner
            .put(&self.path(key), PutPayload::from_bytes(data))
            .await
            .map(|r| r.e_tag)
            .map_err(|e| self.err(key, "cannot write", e))
    }

    /// Reads many small objects, [`STORE_CONCURRENCY`] requests in flight, results in the
    /// order of `keys` (`None`: absent). One request at a time costs a round trip each (a
    /// `spawn_blocking` hop locally, a network round trip on S3): a 3,000-part stage's records
    /// took 0.2 s read one by one.
    pub fn get_many(&self, keys: &[String]) -> Result<Vec<Option<Bytes>>> {
        use futures::StreamExt;
        runtime().block_on(
            futures::stream::iter(keys.iter().map(|key| self.get_async(key)))
                .buffered(STORE_CONCURRENCY)
                .try_collect(),
        )
    }

    /// Writes many objects, each atomically as [`Store::put`], [`STORE_CONCURRENCY`] in
    /// flight; returns their ETags in order. On an error some objects may be written and
    /// others not (each one whole or absent). 3,028 part records written one by one took
    /// 0.6-0.7 s.
    pub fn put_many(&self, items: Vec<(String, Bytes)>) -> Result<Vec<Option<String>>> {
        use futures::StreamExt;
        runtime().block_on(
            futures::stream::iter(
                items
                    .iter()
                    .map(|(key, data)| self.put_async(key, data.clone())),
            )
            .buffered(STORE_CONCURRENCY)
            .try_collect(),
        )
    }

    /// Writes an object from a reader, in multipart pieces of 8 MiB, so an object larger than
    /// memory can be written; atomic like [`Store::put`] (local: a staging file renamed at the
    /// end; S3: a multipart upload completed at the end, aborted on error). Returns the ETag,
    /// the blake3 hash of the bytes and their count.
    pub fn put_reader(
        &self,
        key: &str,
        reader: &mut dyn std::io::Read,
    ) -> Result<(Option<String>, String, u64)> {
        const PIECE: usize = 8 << 20;
        let path = self.path(key);
        let io_err =
            |e: std::io::Error| Error::io_from(format!("writing `{}`", self.display(key)), e);
        runtime().block_on(async {
            let upload = self
                .inner
                .put_multipart(&path)
                .await
                .map_err(|e| self.err(key, "cannot write", e))?;
            let mut w = object_store::WriteMultipart::new_with_chunk_size(upload, PIECE);
            let mut hasher = blake3::Hasher::new();
            let mut buf = vec![0u8; 1 << 20];
            let mut len = 0u64;
            loop {
                let n = match reader.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => {
                        let _ = w.abort().await;
                        return Err(io_err(e));
                    }
                };
                hasher.update(&buf[..n]);
                len += n as u64;
                if let Err(e) = w.wait_for_capacity(2).await {
                    return Err(self.err(key, "cannot write", e));
                }
                w.write(&buf[..n]);
            }
            let r = w
                .finish()
                .await
                .map_err(|e| self.err(key, "cannot write", e))?;
            Ok((r.e_tag, hasher.finalize().to_hex().to_string(), len))
        })
    }

    /// Writes an object only if none exists; `Ok(false)` when one already exists.
    pub fn put_if_absent(&self, key: &str, data: Bytes) -> Result<bool> {
        let path = self.path(key);
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        match runtime().block_on(self.inner.put_opts(
            &path,
            PutPayload::from_bytes(data.clone()),
            opts,
        )) {
            Ok(_) => Ok(true),
            Err(object_store::Error::AlreadyExists { .. })
            | Err(object_store::Error::Precondition { .. }) => Ok(false),
            Err(object_store::Error::NotImplemented { .. })
            | Err(object_store::Error::NotSupported { .. }) => {
                // Stores without conditional puts: check-then-write. Racy, so say so once.
                tracing::warn!(
                    "store `{}` has no conditional put; the workdir lock is best-effort",
                    self.url
                );
                if self.head(key)?.is_some() {
                    return Ok(false);
                }
                self.put(key, data)?;
                Ok(true)
            }
            Err(e) => Err(self.err(key, "cannot create", e)),
        }
    }

    /// Reads a whole object with its ETag in one request (so the two belong together);
    /// `None` when absent.
    pub fn get_tagged(&self, key: &str) -> Result<Option<(Bytes, Option<String>)>> {
        runtime()
            .block_on(async {
                match self.inner.get(&self.path(key)).await {
                    Ok(r) => {
                        let tag = r.meta.e_tag.clone();
                        r.bytes().await.map(|b| Some((b, tag)))
                    }
                    Err(object_store::Error::NotFound { .. }) => Ok(None),
                    Err(e) => Err(e),
                }
            })
            .map_err(|e| self.err(key, "cannot read", e))
    }

    /// Replaces an object only while its ETag is still `e_tag` (compare and swap; S3's
    /// `If-Match`). `Replaced(new_etag)`, `Changed` when someone else wrote or deleted it
    /// first, `Unsupported` on stores without conditional updates (local disks).
    pub fn put_if_match(&self, key: &str, data: Bytes, e_tag: &str) -> Result<Swap> {
        let opts = PutOptions {
            mode: PutMode::Update(object_store::UpdateVersion {
                e_tag: Some(e_tag.to_string()),
                version: None,
            }),
            ..Default::default()
        };
        match runtime().block_on(self.inner.put_opts(
            &self.path(key),
            PutPayload::from_bytes(data),
            opts,
        )) {
            Ok(r) => Ok(Swap::Replaced(r.e_tag)),
            Err(object_store::Error::Precondition { .. })
            | Err(object_store::Error::NotFound { .. })
            | Err(object_store::Error::AlreadyExists { .. }) => Ok(Swap::Changed),
            Err(object_store::Error::NotImplemented { .. })
            | Err(object_store::Error::NotSupported { .. }) => Ok(Swap::Unsupported),
            Err(e) => Err(self.err(key, "cannot update", e)),
        }
    }

    /// Size and ETag of one object, `None` when absent.
    pub fn head(&self, key: &str) -> Result<Option<ObjectInfo>> {
        let path = self.path(key);
        match runtime().block_on(self.inner.head(&path)) {
            Ok(m) => Ok(Some(ObjectInfo {
                key: key.to_string(),
                size: m.size,
                e_tag: m.e_tag,
            })),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(self.err(key, "cannot stat", e)),
        }
    }

    /// Deletes one object; deleting a missing object is not an error.
    pub fn delete(&self, key: &str) -> Result<()> {
        let path = self.path(key);
        match runtime().block_on(self.inner.delete(&path)) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.err(key, "cannot delete", e)),
        }
    }

    /// Every object under `prefix` (recursively), sorted by key.
    pub fn list(&self, prefix: &str) -> Result<Vec<ObjectInfo>> {
        let path = self.path(prefix);
        let p = if prefix.is_empty() { None } else { Some(&path) };
        let metas: Vec<object_store::ObjectMeta> = runtime()
            .block_on(self.inner.list(p).try_collect())
            .map_err(|e| self.err(prefix, "cannot list", e))?;
        let mut out: Vec<ObjectInfo> = metas
            .into_iter()
            .map(|m| ObjectInfo {
                key: self.rel(&m.location),
                size: m.size,
                e_tag: m.e_tag,
            })
            .collect();
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// The first-level names under `prefix` (folders and objects).
    pub fn list_children(&self, prefix: &str) -> Result<Vec<String>> {
        let path = self.path(prefix);
        let p = if prefix.is_empty() { None } else { Some(&path) };
        let res = runtime()
            .block_on(self.inner.list_with_delimiter(p))
            .map_err(|e| self.err(prefix, "cannot list", e))?;
        let mut names: Vec<String> = res
            .common_prefixes
            .iter()
            .chain(res.objects.iter().map(|o| &o.location))
            .filter_map(|p| p.filename().map(str::to_string))
            .collect();
        names.sort();
        names.dedup();
        Ok(names)
    }

    /// Removes the staging files that object_store's local writes leave behind when the process
    /// is killed mid-write (`name#<digits>` beside the object). Its listings skip them, so
    /// nothing else would ever delete them. Only for a local workdir, and only while the caller
    /// holds the workdir lock (no write of ours is in flight). Returns how many went.
    pub fn remove_staging_leftovers(&self, prefix: &str) -> Result<usize> {
        fn walk(dir: &FsPath, n: &mut usize) -> std::io::Result<()> {
            for e in std::fs::read_dir(dir)? {
                let e = e?;
                let p = e.path();
                if e.file_type()?.is_dir() {
                    walk(&p, n)?;
                } else if p
                    .file_name()
                    .and_then(|f| f.to_str())
                    .and_then(|f| f.rsplit_once('#'))
                    .is_some_and(|(_, d)| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit()))
                {
                    std::fs::remove_file(&p)?;
                    *n += 1;
                }
            }
            Ok(())
        }
        let Some(dir) = self.local_path(prefix) else {
            return Ok(0);
        };
        if !dir.is_dir() {
            return Ok(0);
        }
        let mut n = 0;
        walk(&dir, &mut n).map_err(|e| {
            Error::store_from(
                format!("removing staging leftovers under `{}`", dir.display()),
                e,
            )
        })?;
        Ok(n)
    }

    /// Deletes everything under `prefix`; returns how many objects went.
    pub fn delete_prefix(&self, prefix: &str) -> Result<usize> {
        let objs = self.list(prefix)?;
        for o in &objs {
            self.delete(&o.key)?;
        }
        if let Some(local) = self.local_path(prefix) {
            // object_store leaves empty folders behind on a local filesystem.
            let _ = std::fs::remove_dir_all(local);
        }
        Ok(objs.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Store and I/O errors say what failed in words (as before) and keep the error beneath
    /// as their source, so a program can tell a permission problem from a missing disk.
    #[test]
    fn a_store_error_keeps_the_io_error_beneath_it() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain-file");
        std::fs::write(&file, b"x").unwrap();
        let Err(e) = Store::open(&file.join("work").display().to_string()) else {
            panic!("a workdir under a file cannot be created");
        };
        let msg = e.to_string();
        assert!(msg.starts_with("cannot create workdir `"), "{msg}");
        assert!(matches!(e, Error::Store { .. }), "{e:?}");
        let source = std::error::Error::source(&e).expect("the I/O error is kept");
        let io = source
            .downcast_ref::<std::io::Error>()
            .expect("an std::io::Error");
        assert_eq!(
            msg,
            format!(
                "cannot create workdir `{}`: {io}",
                file.join("work").display()
            )
        );
        // A store failure the engine finds itself has no source.
        assert!(std::error::Error::source(&Error::store("no such stage")).is_none());
    }

    #[test]
    fn staging_leftovers_of_a_killed_write_are_removed_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path().to_str().unwrap()).unwrap();
        s.put("st/a/points.ply", Bytes::from_static(b"ok")).unwrap();
        s.put("st/notes#draft", Bytes::from_static(b"kept: not digits"))
            .unwrap();
        std::fs::write(dir.path().join("st/a/points.ply#3"), b"half").unwrap();
        std::fs::write(dir.path().join("other#1"), b"outside the prefix").unwrap();
        assert_eq!(
            s.list("st").unwrap().len(),
            2,
            "listings skip the staging file"
        );
        assert_eq!(s.remove_staging_leftovers("st").unwrap(), 1);
        assert!(!dir.path().join("st/a/points.ply#3").exists());
        assert!(dir.path().join("other#1").exists());
        assert_eq!(s.get("st/a/points.ply").unwrap().unwrap().as_ref(), b"ok");
        assert_eq!(s.remove_staging_leftovers("missing").unwrap(), 0);
    }

    #[test]
    fn a_streamed_put_writes_the_bytes_and_hashes_them() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path().to_str().unwrap()).unwrap();
        // Several 8 MiB pieces and a partial last one.
        let data: Vec<u8> = (0..(8usize << 20) * 2 + 12345)
            .map(|i| (i * 31 % 251) as u8)
            .collect();
        let (tag, hash, len) = s
            .put_reader("big/cloud.bin", &mut std::io::Cursor::new(&data))
            .unwrap();
        assert_eq!(len, data.len() as u64);
        assert_eq!(hash, crate::fingerprint::hash_bytes(&data));
        assert_eq!(s.get("big/cloud.bin").unwrap().unwrap().as_ref(), &data[..]);
        assert_eq!(s.head("big/cloud.bin").unwrap().unwrap().e_tag, tag);
        // A reader that fails leaves no object (nor a half-written one).
        struct Failing(usize);
        impl std::io::Read for Failing {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                if self.0 == 0 {
                    return Err(std::io::Error::other("disk gone"));
                }
                self.0 -= 1;
                buf.fill(7);
                Ok(buf.len())
            }
        }
        let e = s
            .put_reader("big/broken.bin", &mut Failing(12))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("big/broken.bin") && e.contains("disk gone"),
            "{e}"
        );
        assert_eq!(s.get("big/broken.bin").unwrap(), None);
        assert_eq!(
            s.list("big").unwrap().len(),
            1,
            "{:?}",
            s.list("big").unwrap()
        );
    }

    #[test]
    fn local_roundtrip_list_and_conditional_put() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path().to_str().unwrap()).unwrap();
        assert_eq!(s.get("a/b.txt").unwrap(), None);
        let tag = s.put("a/b.txt", Bytes::from_static(b"hello")).unwrap();
        assert_eq!(s.get("a/b.txt").unwrap().unwrap().as_ref(), b"hello");
        let listed = s.list("a").unwrap();
        assert_eq!(listed.len(), 1);
        assert_eq!(listed[0].key, "a/b.txt");
        assert_eq!(listed[0].size, 5);
        // The tag a put returns is the tag a later listing shows, so "changed since commit"
        // can be decided from one listing.
        assert_eq!(listed[0].e_tag, tag);
        assert!(s.put_if_absent("lock", Bytes::from_static(b"1")).unwrap());
        assert!(!s.put_if_absent("lock", Bytes::from_static(b"2")).unwrap());
        assert_eq!(s.get("lock").unwrap().unwrap().as_ref(), b"1");
        assert_eq!(
            s.list_children("").unwrap(),
            vec!["a".to_string(), "lock".to_string()]
        );
        assert_eq!(s.delete_prefix("a").unwrap(), 1);
        assert!(s.list("a").unwrap().is_empty());
    }
}
