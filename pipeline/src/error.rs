//! Errors of the engine. Every message names the thing in backticks and where it is.

use std::fmt;

/// A position in a recipe file (1-based line and column).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pos {
    pub line: u64,
    pub col: u64,
}

/// A problem with a recipe: the file, where in it (when known) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecipeError {
    /// The recipe file as the user named it, or `--set` for command-line overrides.
    pub file: String,
    pub pos: Option<Pos>,
    pub msg: String,
}

impl fmt::Display for RecipeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.pos {
            Some(p) if p.line > 0 => write!(f, "{}:{}:{}: {}", self.file, p.line, p.col, self.msg),
            _ => write!(f, "{}: {}", self.file, self.msg),
        }
    }
}

/// Several recipe problems found in one pass, reported together.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecipeErrors(pub Vec<RecipeError>);

impl fmt::Display for RecipeErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{0}")]
    Recipe(RecipeErrors),
    /// The workdir or an object in it cannot be opened, read, listed or written; `source` is
    /// the object_store or I/O error underneath, when there is one.
    #[error("{msg}")]
    Store {
        msg: String,
        #[source]
        source: Option<BoxError>,
    },
    #[error("{0}")]
    Locked(String),
    /// SIGTERM: the run stopped between parts (exit status
    /// [`crate::signals::EXIT_REQUEUE`]); every recorded part stays, a rerun goes on.
    #[error("{0}")]
    Interrupted(String),
    /// A stage failed while planning, running a part or finishing; `source` is the stage's
    /// own error (with its chain) when the stage returned one.
    #[error("stage `{stage}`: {msg}")]
    Stage {
        stage: String,
        msg: String,
        #[source]
        source: Option<Box<StageError>>,
    },
    /// A committed dataset or record is unreadable or does not match its hash.
    #[error("{0}")]
    Corrupt(String),
    #[error("{0}")]
    Query(String),
    #[error("{0}")]
    Usage(String),
    /// A local file or stream outside the store (an export, a query's output, Parquet
    /// encoding); `source` as for [`Error::Store`].
    #[error("{msg}")]
    Io {
        msg: String,
        #[source]
        source: Option<BoxError>,
    },
}

/// Any underlying error kept as a source.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

impl Error {
    pub fn recipe(file: &str, pos: Option<Pos>, msg: impl Into<String>) -> Error {
        Error::Recipe(RecipeErrors(vec![RecipeError {
            file: file.to_string(),
            pos,
            msg: msg.into(),
        }]))
    }
    /// A store failure the engine checks itself (no underlying error).
    pub fn store(msg: impl fmt::Display) -> Error {
        Error::Store {
            msg: msg.to_string(),
            source: None,
        }
    }
    /// `context: source` as a store failure, keeping `source` in the chain.
    pub fn store_from(
        context: impl fmt::Display,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Error {
        Error::Store {
            msg: format!("{context}: {source}"),
            source: Some(Box::new(source)),
        }
    }
    /// An I/O failure with no underlying error to keep.
    pub fn io(msg: impl fmt::Display) -> Error {
        Error::Io {
            msg: msg.to_string(),
            source: None,
        }
    }
    /// `context: source` as an I/O failure, keeping `source` in the chain.
    pub fn io_from(
        context: impl fmt::Display,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Error {
        Error::Io {
            msg: format!("{context}: {source}"),
            source: Some(Box::new(source)),
        }
    }
    /// An I/O failure that says all there is to say (a closed pipe, a CSV writer's error).
    pub fn io_source<E: std::error::Error + Send + Sync + 'static>(source: E) -> Error {
        Error::Io {
            msg: source.to_string(),
            source: Some(Box::new(source)),
        }
    }
    pub fn stage(stage: &str, msg: impl fmt::Display) -> Error {
        Error::Stage {
            stage: stage.to_string(),
            msg: msg.to_string(),
            source: None,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

/// What a stage's failure says, and the error that caused it. The engine prefixes the stage
/// (and part) name and keeps this error as the source of its own, so a caller can walk the
/// chain (`std::error::Error::source`) down to, say, the `std::io::Error` of a missing file
/// instead of matching message text. The message already names the cause in words (what
/// users read is unchanged); the source is for programs.
#[derive(Debug, thiserror::Error)]
#[error("{msg}")]
pub struct StageError {
    msg: String,
    #[source]
    source: Option<Box<dyn std::error::Error + Send + Sync + 'static>>,
}

impl StageError {
    /// A failure with no underlying error (a rule the stage checks itself).
    pub fn new(msg: impl std::fmt::Display) -> Self {
        StageError {
            msg: msg.to_string(),
            source: None,
        }
    }
    /// `context: source`, keeping `source` in the chain.
    pub fn with_source(
        context: impl std::fmt::Display,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        StageError {
            msg: format!("{context}: {source}"),
            source: Some(Box::new(source)),
        }
    }
    /// A failure whose error says all there is to say (a file reader's typed error): its text
    /// is the message, unchanged, and it stays the source.
    pub fn from_source(source: impl std::error::Error + Send + Sync + 'static) -> Self {
        StageError {
            msg: source.to_string(),
            source: Some(Box::new(source)),
        }
    }
    /// The message, as users read it.
    pub fn message(&self) -> &str {
        &self.msg
    }
}

impl From<Error> for StageError {
    fn from(e: Error) -> Self {
        StageError {
            msg: e.to_string(),
            source: Some(Box::new(e)),
        }
    }
}

/// `.context("cannot read `x`")` on any `Result` whose error is a `std::error::Error`: the
/// error becomes a [`StageError`] saying `context: error`, with the error as its source.
pub trait Context<T> {
    fn context(self, context: impl std::fmt::Display) -> StageResult<T>;
    /// [`Context::context`] with the context built only on failure.
    fn with_context<C: std::fmt::Display>(self, context: impl FnOnce() -> C) -> StageResult<T>;
}

impl<T, E: std::error::Error + Send + Sync + 'static> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl std::fmt::Display) -> StageResult<T> {
        self.map_err(|e| StageError::with_source(context, e))
    }
    fn with_context<C: std::fmt::Display>(self, context: impl FnOnce() -> C) -> StageResult<T> {
        self.map_err(|e| StageError::with_source(context(), e))
    }
}

pub type StageResult<T> = std::result::Result<T, StageError>;
