//! What the stage kinds exchange: the rows and columns of the datasets one kind writes and
//! another reads, each with its schema, writer and reader (formats in `schemas/`).

pub mod cache;
pub mod columns;
pub mod eval;
pub mod manifest;
pub mod manifest_index;
pub mod masks;
pub mod poses;
pub mod samples;
pub mod views;
