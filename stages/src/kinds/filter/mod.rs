//! The `filter` kind: [`params`] (the threshold and the edge rule), [`stage`] (the stage, one
//! part per teacher part) and [`mask`] (one view's validity mask and its statistics).

pub mod mask;
pub mod params;
pub mod stage;

pub use params::{Edge, FilterParams};
pub use stage::Filter;
