//! The `synthetic` stage: procedural multi-view scenes with exact ground truth, the embedded
//! default data (the demo and the tests need no download).
//!
//! Per scene (one part each): RGB PNGs, metric depth as float32 `.npy` (camera-frame z, 0 =
//! no surface), and rows of the `frames` dataset carrying the manifest columns (image path,
//! scene, dataset, split, frame, size, intrinsics, depth path, camera-to-world pose in the
//! OpenCV convention). A per-scene manifest CSV (`manifests/<scene>.csv`, paths relative to
//! it) is written too, so `ingest` can read the folder like any user's CSVs.

pub mod render;
pub mod scene;
mod stage;
pub use stage::{Synthetic, SyntheticParams};
