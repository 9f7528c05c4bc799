//! The training cache: the `quantize` stage, its per-view codec and the reader training and
//! evaluation use. Format: `schemas/cache.md`.

pub mod codec;
pub mod export;
pub mod reader;
pub mod stage;
pub mod table;

pub use reader::{CacheReader, CachedSample, CachedView};
pub use stage::Quantize;
