//! The `ingest` kind: [`stage`] (params, the stage, one part per CSV), [`csv`] (CSVs and
//! manifest-shaped datasets read into raw rows), [`rows`] (each row parsed and checked, the
//! `rejected` table), [`video`] (rows naming a video, replaced by its frames) and [`across`]
//! (the rules across CSVs, checked once every part is in).

pub mod across;
pub mod csv;
pub mod rows;
pub mod stage;
pub mod video;

pub use rows::Rejected;
pub use stage::{CheckFiles, CheckMode, Ingest, IngestParams};
