//! The file readers' one error type ([`ReadError`]): the message the readers always printed (it
//! names the file and what is wrong), the file it is about, which kind of problem it is (a file
//! that is not there, one that cannot be read, bytes that do not decode, or an array that decodes
//! to the wrong shape or dtype) and the error underneath (the `std::io::Error`, the PNG, JPEG or
//! inflate decoder's error, the object store's) as its `source`, so a caller can tell a missing
//! file from a corrupt one without matching message text.

use std::fmt;

/// The error underneath a [`ReadError`].
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Which kind of problem a [`ReadError`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadErrorKind {
    /// The file or object does not exist.
    NotFound,
    /// The file may exist but cannot be read: permissions, a failing object store, a URL that
    /// names no object.
    Io,
    /// The bytes do not decode: neither of the formats the reader takes (wrong magic), a bad or
    /// truncated header, truncated or corrupt data, a CRC mismatch.
    Corrupt,
    /// The file decodes but is not what the reader takes: an array that is not H x W, a dtype,
    /// colour type, bit depth, channel count or memory order it does not read, an image whose
    /// header says it is empty or too large to hold.
    Shape,
}

/// An error of the readers in `crate::io`: its [`kind`](ReadError::kind), the file it is about
/// ([`path`](ReadError::path)), its message ([`Display`](fmt::Display)) and the error underneath
/// ([`source`](std::error::Error::source)), when there is one.
#[derive(Debug)]
pub struct ReadError {
    kind: ReadErrorKind,
    path: String,
    msg: String,
    source: Option<BoxError>,
}

impl ReadError {
    /// `msg` about `path`, with no underlying error (add one with [`ReadError::with_source`]).
    pub fn new(kind: ReadErrorKind, path: impl Into<String>, msg: impl Into<String>) -> Self {
        ReadError {
            kind,
            path: path.into(),
            msg: msg.into(),
            source: None,
        }
    }
    pub fn not_found(path: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::new(ReadErrorKind::NotFound, path, msg)
    }
    pub fn io(path: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::new(ReadErrorKind::Io, path, msg)
    }
    pub fn corrupt(path: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::new(ReadErrorKind::Corrupt, path, msg)
    }
    pub fn shape(path: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::new(ReadErrorKind::Shape, path, msg)
    }
    /// The same error with `source` as the error underneath it. The message is not changed: it
    /// already says what `source` says, in the reader's words.
    pub fn with_source(mut self, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        self.source = Some(Box::new(source));
        self
    }
    /// The same error about `path` (a parser's error, made without a name, once its caller
    /// knows the file); message, kind and source kept.
    pub(crate) fn at(mut self, path: impl Into<String>) -> Self {
        self.path = path.into();
        self
    }
    /// The same error with its message rewritten by `f` (a caller's prefix); kind, path and
    /// source kept.
    pub(crate) fn map_message(mut self, f: impl FnOnce(&str) -> String) -> Self {
        self.msg = f(&self.msg);
        self
    }
    pub fn kind(&self) -> ReadErrorKind {
        self.kind
    }
    /// The file (local path or object-store URL) as the message names it; empty where the
    /// reader was handed bytes and no name (`crate::io::npz::read_npz`).
    pub fn path(&self) -> &str {
        &self.path
    }
    /// The message, as users read it.
    pub fn message(&self) -> &str {
        &self.msg
    }
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.msg)
    }
}

impl std::error::Error for ReadError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.source
            .as_deref()
            .map(|e| e as &(dyn std::error::Error + 'static))
    }
}

/// A stage's `?` on a reader: the message is unchanged and the `ReadError` (with its own source)
/// becomes the stage error's source.
impl From<ReadError> for pipeline::stage::StageError {
    fn from(e: ReadError) -> Self {
        pipeline::stage::StageError::from_source(e)
    }
}

// The readers' own tests (beside each reader: a test here naming them would be a module cycle)
// check which kind each failure is; these check the type.
#[cfg(test)]
mod tests {
    use std::error::Error as _;

    use super::*;

    fn missing() -> ReadError {
        let io = std::fs::read("/no/such/dir/ott3r.npy").unwrap_err();
        ReadError::not_found(
            "/no/such/dir/ott3r.npy",
            "depth map `/no/such/dir/ott3r.npy` does not exist",
        )
        .with_source(io)
    }

    #[test]
    fn display_is_the_message_and_source_the_error_underneath() {
        let e = missing();
        assert_eq!(e.kind(), ReadErrorKind::NotFound);
        assert_eq!(e.path(), "/no/such/dir/ott3r.npy");
        assert_eq!(
            e.to_string(),
            "depth map `/no/such/dir/ott3r.npy` does not exist"
        );
        assert_eq!(e.message(), e.to_string());
        assert_eq!(
            e.source()
                .and_then(|s| s.downcast_ref::<std::io::Error>())
                .map(|s| s.kind()),
            Some(std::io::ErrorKind::NotFound)
        );
        assert_eq!(
            missing().message(),
            "depth map `/no/such/dir/ott3r.npy` does not exist"
        );
        let e = ReadError::corrupt("", "bad")
            .at("x.npy")
            .map_message(|m| format!("`x.npy`: {m}"));
        assert_eq!((e.kind(), e.path()), (ReadErrorKind::Corrupt, "x.npy"));
        assert_eq!(e.to_string(), "`x.npy`: bad");
        assert!(e.source().is_none());
    }

    #[test]
    fn as_a_stage_error_the_text_is_unchanged_and_the_chain_kept() {
        let s = pipeline::stage::StageError::from(missing());
        assert_eq!(
            s.to_string(),
            "depth map `/no/such/dir/ott3r.npy` does not exist"
        );
        let r = s.source().and_then(|r| r.downcast_ref::<ReadError>());
        let r = r.expect("the ReadError is the stage error's source");
        assert_eq!(r.kind(), ReadErrorKind::NotFound);
        assert!(r.source().is_some_and(|io| io.is::<std::io::Error>()));
        // What the engine prints for a stage's `?` on a reader.
        let run = || -> pipeline::stage::StageResult<()> { Err(missing())? };
        assert_eq!(
            run().unwrap_err().message(),
            "depth map `/no/such/dir/ott3r.npy` does not exist"
        );
    }
}
