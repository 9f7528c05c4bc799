//! The `synthetic` stage: procedural multi-view scenes with exact ground truth.

pub mod render;
pub mod scene;
