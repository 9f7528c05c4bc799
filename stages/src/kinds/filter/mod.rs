//! The `filter` kind: [`stage`] (params, the stage, one part per teacher part) and [`mask`]
//! (one view's validity mask and its statistics).

pub mod mask;
pub mod stage;

pub use stage::{Edge, Filter, FilterParams};
