//! The `train` kind: a student distilled from a training cache ([`stage`]), scored on the
//! held-out samples as it trains ([`heldout`]), its output weights the last step's or the
//! best validation's ([`select`]).

pub mod augment;
pub mod heldout;
pub mod select;
pub mod stage;

pub use stage::{Train, TrainParams};
