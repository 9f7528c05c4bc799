//! The `train` kind: a student distilled from a training cache ([`stage`]: the part, with its
//! [`params`] and their [`checks`]), trained by [`fit`] on batches from [`data`] and a
//! [`trainer`] set up or resumed from a [`checkpoint`], logging one row per step
//! ([`crate::tables::train_log`]), scored on the held-out samples as it trains
//! ([`heldout`]), its output weights the last step's or the best validation's ([`select`],
//! [`output`]).

pub mod augment;
mod checkpoint;
mod checks;
mod data;
mod fit;
pub mod heldout;
mod output;
pub mod params;
pub mod select;
pub mod stage;
mod trainer;

pub use params::TrainParams;
pub use stage::Train;
