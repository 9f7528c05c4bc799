//! Dataset adapters: evaluation datasets' own folder layouts -> manifest rows with ground
//! truth (intrinsics, camera-to-world poses, depth), so evaluation runs on them without a
//! hand-written CSV.
//!
//! - [`sevenscenes`]: Microsoft RGB-D 7-Scenes (metres, published intrinsics, depth as given).
//! - [`dtu`]: DTU in the MVSNet evaluation layout (millimetres, MVSNet cam files, GT clouds).
//! - [`stage`]: the `dataset` stage kind wrapping both.
//!
//! The parsers live apart from the stage and depend only on `crate::tables::manifest`'s row types
//! and `crate::io::image::image_size` ([`common`]), so they are testable without the engine.
//! Every adapter collects all problems (`path:LINE: reason`) instead of stopping at the
//! first, never panics on bad input, and returns rows in (dataset, scene, frame) order.

pub mod common;
pub mod dtu;
pub mod sevenscenes;
pub mod stage;
