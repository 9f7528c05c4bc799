//! The nn crate's integration tests, one test binary (each used to link burn on its own).
//! `golden_root_missing` stays a binary of its own: it sets `OTT3R_GOLDEN` for its process.

#[path = "../common/mod.rs"]
mod common;

mod autodiff;
mod bad_weights;
mod equivariance;
mod forward_file;
mod golden_parity;
mod losses;
mod params_and_config;
mod train;
mod translation_norm;
