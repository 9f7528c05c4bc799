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
    #[error("{0}")]
    Store(String),
    #[error("{0}")]
    Locked(String),
    /// A stage failed while planning, running a part or finishing.
    #[error("stage `{stage}`: {msg}")]
    Stage { stage: String, msg: String },
    /// A committed dataset or record is unreadable or does not match its hash.
    #[error("{0}")]
    Corrupt(String),
    #[error("{0}")]
    Query(String),
    #[error("{0}")]
    Usage(String),
    #[error("{0}")]
    Io(String),
}

impl Error {
    pub fn recipe(file: &str, pos: Option<Pos>, msg: impl Into<String>) -> Error {
        Error::Recipe(RecipeErrors(vec![RecipeError {
            file: file.to_string(),
            pos,
            msg: msg.into(),
        }]))
    }
    pub fn stage(stage: &str, msg: impl fmt::Display) -> Error {
        Error::Stage {
            stage: stage.to_string(),
            msg: msg.to_string(),
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
