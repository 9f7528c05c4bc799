//! The `sample` kind: [`stage`] (params, the stage, the samples it writes) and [`sampling`]
//! (the reference's temporal / strided / mixed view selection). Consumers read its table
//! through [`crate::tables::samples`].

pub mod sampling;
pub mod stage;

pub use stage::{Sample, SampleParams};
