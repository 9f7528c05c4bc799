//! The cache reader's one error type ([`CacheError`]): the message the reader always printed
//! (it names the cache stage, the part or sample and what is wrong), which kind of problem it
//! is, and the error underneath (the store's or dataset layer's `pipeline::error::Error`, the
//! Parquet or Arrow decoder's error, the per-view codec's `CodecError`, a cache table's
//! column error) as its `source`, so a caller can tell a sample that is not in the cache from
//! a damaged cache or a bad `select` predicate without matching message text.
//!
//! The kinds are the reader's failure cases as a caller acts on them: [`Missing`] (ask for
//! another sample, or run the `quantize` stage first), [`NotACache`] (the stage named is not a
//! cache: name another), [`Corrupt`] (the committed bytes are damaged or disagree with each
//! other: rerun the stage), [`Query`] (the user's SQL is wrong: fix the predicate) and [`Io`]
//! (the store cannot be read: retry or check the workdir).
//!
//! [`Missing`]: CacheErrorKind::Missing
//! [`NotACache`]: CacheErrorKind::NotACache
//! [`Corrupt`]: CacheErrorKind::Corrupt
//! [`Query`]: CacheErrorKind::Query
//! [`Io`]: CacheErrorKind::Io

use std::fmt;

/// The error underneath a [`CacheError`].
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Which kind of problem a [`CacheError`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CacheErrorKind {
    /// What was asked for is not there: the stage has no commit (it has not run), or the
    /// cache has no sample of that id.
    Missing,
    /// The stage is committed but is not a cache (not a `quantize` stage).
    NotACache,
    /// The committed cache does not read back: its commit record does not parse or lacks an
    /// output, a part file is missing, truncated or fails its content hash, Parquet or Arrow
    /// cannot decode it, a column is missing or of the wrong type, a view's coded maps do not
    /// decode, or the index disagrees with the views (a part or row group that does not hold
    /// what it says, a sample listed twice).
    Corrupt,
    /// A `select` predicate that polars SQL rejects or that is not a true/false condition.
    Query,
    /// The store cannot be read (the object store's or file system's error underneath), or
    /// the reader's part cache was poisoned by a panicking reader thread.
    Io,
}

/// An error of [`crate::tables::cache::CacheReader`] and `decode_part`: its
/// [`kind`](CacheError::kind), its message ([`Display`](fmt::Display)) and the error
/// underneath ([`source`](std::error::Error::source)), when there is one.
#[derive(Debug)]
pub struct CacheError {
    kind: CacheErrorKind,
    msg: String,
    source: Option<BoxError>,
}

impl CacheError {
    /// `msg`, with no underlying error (add one with [`CacheError::with_source`]).
    pub fn new(kind: CacheErrorKind, msg: impl Into<String>) -> Self {
        CacheError {
            kind,
            msg: msg.into(),
            source: None,
        }
    }
    pub fn missing(msg: impl Into<String>) -> Self {
        Self::new(CacheErrorKind::Missing, msg)
    }
    pub fn not_a_cache(msg: impl Into<String>) -> Self {
        Self::new(CacheErrorKind::NotACache, msg)
    }
    pub fn corrupt(msg: impl Into<String>) -> Self {
        Self::new(CacheErrorKind::Corrupt, msg)
    }
    pub fn io(msg: impl Into<String>) -> Self {
        Self::new(CacheErrorKind::Io, msg)
    }
    /// The same error with `source` as the error underneath it. The message is not changed: it
    /// already says what `source` says, in the reader's words.
    pub fn with_source(mut self, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        self.source = Some(Box::new(source));
        self
    }
    /// `source`'s own text as a `kind` error, with `source` underneath.
    pub fn from_source(
        kind: CacheErrorKind,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Self::new(kind, source.to_string()).with_source(source)
    }
    /// `context: source` as a `kind` error, with `source` underneath.
    pub fn context(
        kind: CacheErrorKind,
        context: impl fmt::Display,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Self::new(kind, format!("{context}: {source}")).with_source(source)
    }
    pub fn kind(&self) -> CacheErrorKind {
        self.kind
    }
    /// The message, as users read it.
    pub fn message(&self) -> &str {
        &self.msg
    }
}

/// An error of the store or dataset layer under the reader, its text unchanged: a store or
/// I/O failure is [`Io`](CacheErrorKind::Io), a bad `where` predicate
/// [`Query`](CacheErrorKind::Query), anything else (an unreadable commit or part, a missing or
/// mismatched part file) [`Corrupt`](CacheErrorKind::Corrupt).
impl From<pipeline::error::Error> for CacheError {
    fn from(e: pipeline::error::Error) -> Self {
        use pipeline::error::Error as E;
        let kind = match &e {
            E::Store { .. } | E::Io { .. } | E::Locked(_) => CacheErrorKind::Io,
            E::Query(_) => CacheErrorKind::Query,
            _ => CacheErrorKind::Corrupt,
        };
        CacheError::from_source(kind, e)
    }
}

impl fmt::Display for CacheError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.msg)
    }
}

impl std::error::Error for CacheError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.source
            .as_deref()
            .map(|e| e as &(dyn std::error::Error + 'static))
    }
}

/// A stage's `?` on the reader: the message is unchanged and the `CacheError` (with its own
/// source) becomes the stage error's source.
impl From<CacheError> for pipeline::stage::StageError {
    fn from(e: CacheError) -> Self {
        pipeline::stage::StageError::from_source(e)
    }
}

// The reader's own tests (in `reader.rs`) check which kind each failure is; these check the
// type.
#[cfg(test)]
mod tests {
    use std::error::Error as _;

    use super::*;

    #[test]
    fn display_is_the_message_and_the_chain_is_kept_as_a_stage_error() {
        let low = pipeline::error::Error::Corrupt("`x` is missing".into());
        let e = CacheError::from(low);
        assert_eq!(
            (e.kind(), e.message()),
            (CacheErrorKind::Corrupt, "`x` is missing")
        );
        assert_eq!(e.to_string(), "`x` is missing");
        let s = pipeline::stage::StageError::from(e);
        assert_eq!(s.to_string(), "`x` is missing");
        let c = s.source().and_then(|c| c.downcast_ref::<CacheError>());
        let c = c.expect("the CacheError is the stage error's source");
        assert!(c.source().is_some_and(|p| p.is::<pipeline::error::Error>()));
        let q = CacheError::from(pipeline::error::Error::Query("bad".into()));
        assert_eq!(q.kind(), CacheErrorKind::Query);
        assert_eq!(q.to_string(), "bad");
        let e = CacheError::context(CacheErrorKind::Io, "ctx", std::fmt::Error);
        assert_eq!(e.to_string(), format!("ctx: {}", std::fmt::Error));
        assert!(CacheError::missing("m").source().is_none());
    }
}
