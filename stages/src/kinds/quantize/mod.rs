//! The `quantize` kind: teacher views + filter masks -> the training cache, whose codec,
//! table and reader are [`crate::tables::cache`]. See [`stage`].

pub mod stage;

pub use stage::Quantize;
