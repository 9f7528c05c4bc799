//! The training cache: the `quantize` stage, its per-view codec and the reader training and
//! evaluation use. Format: `schemas/cache.md`.

pub mod codec;
