//! The `train` kind: a student distilled from a training cache ([`stage`]), scored on the
//! held-out samples as it trains ([`heldout`]).

pub mod heldout;
pub mod stage;

pub use stage::{Train, TrainParams};
