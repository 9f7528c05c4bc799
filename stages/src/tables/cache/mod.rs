//! The training cache `quantize` writes: its per-view codec, its table, the reader `train`,
//! `eval` and `ott3r cache` use, and the reference `.npz` / PLY export of a cached sample.
//! Format: `schemas/cache.md`.

pub mod codec;
pub mod error;
pub mod export;
pub mod reader;
pub mod table;

pub use error::{CacheError, CacheErrorKind};
pub use reader::{CacheReader, CachedSample, CachedView};
