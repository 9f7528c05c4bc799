//! The stage kinds, one room each, named exactly as the kind a recipe names. A kind imports
//! [`crate::tables`], [`crate::io`], [`crate::models`], `ott3r_geom` and `ott3r_nn`, never
//! another kind (`tools/module-graph/cycles.py`
//! checks it).

pub mod bench;
pub mod colmap;
pub mod dataset;
pub mod distill;
pub mod eval;
pub mod export;
pub mod filter;
pub mod ingest;
pub mod quantize;
pub mod report;
pub mod sample;
pub mod synthetic;
pub mod teacher;
pub mod train;
