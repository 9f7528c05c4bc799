//! The geometry and metric functions' one error type: what went wrong, in words that name the
//! function and the numbers (as the messages always did), and which kind of problem it is, so a
//! caller can tell bad input from input that holds too little to estimate anything.

use std::fmt;

/// Which kind of problem a [`GeomError`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GeomErrorKind {
    /// Inputs whose lengths or shapes do not go together (points against weights, frames
    /// against pixels, predicted against ground-truth sequences).
    Shape,
    /// Numbers a computation cannot take: non-finite coordinates, negative weights, a
    /// non-positive threshold.
    Invalid,
    /// Inputs from which nothing can be estimated: too few points, an empty cloud, no valid
    /// pixel, zero variance, an SVD without singular vectors.
    Degenerate,
}

/// An error of `ott3r_geom`: its [`kind`](GeomError::kind) and its message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GeomError {
    kind: GeomErrorKind,
    msg: String,
}

impl GeomError {
    pub fn shape(msg: impl Into<String>) -> Self {
        GeomError {
            kind: GeomErrorKind::Shape,
            msg: msg.into(),
        }
    }
    pub fn invalid(msg: impl Into<String>) -> Self {
        GeomError {
            kind: GeomErrorKind::Invalid,
            msg: msg.into(),
        }
    }
    pub fn degenerate(msg: impl Into<String>) -> Self {
        GeomError {
            kind: GeomErrorKind::Degenerate,
            msg: msg.into(),
        }
    }
    /// `context: error`, of the same kind (an ICP iteration's failing fit).
    pub fn with_context(context: impl fmt::Display, e: GeomError) -> Self {
        GeomError {
            kind: e.kind,
            msg: format!("{context}: {}", e.msg),
        }
    }
    pub fn kind(&self) -> GeomErrorKind {
        self.kind
    }
    /// The message, as users read it.
    pub fn message(&self) -> &str {
        &self.msg
    }
}

impl fmt::Display for GeomError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.msg)
    }
}

impl std::error::Error for GeomError {}
