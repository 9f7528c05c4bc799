//! OTT3R's stages: everything 3D lives here (synthetic data, ingest, sampling, the teacher,
//! filtering, the training cache, the student, evaluation, export). The engine in `pipeline`
//! knows none of it. Geometry and metrics are the `ott3r_geom` crate's (nalgebra only), seen
//! here through the re-exporting modules [`geometry`] and [`metrics`]; the networks are
//! `ott3r_nn`'s.

pub mod adapters;
pub mod bench;
pub mod cache;
pub mod cli;
pub mod colmap_baseline;
pub mod columns;
pub mod depthio;
pub mod distill;
pub mod eval;
pub mod export;
pub mod filedeps;
pub mod filter;
pub mod geometry;
pub mod heldout;
pub mod imageio;
pub mod infer;
pub mod ingest;
pub mod manifest;
pub mod manifest_index;
pub mod metrics;
pub mod model_rows;
pub mod npz;
pub mod placement;
pub mod plot;
pub mod ply;
pub mod preprocess;
pub mod report;
pub mod rng;
pub mod sample;
pub mod sampling;
pub mod synthetic;
pub mod teacher;
pub mod teacher_pi3;
pub mod train;
pub mod views;

use pipeline::Registry;

/// Every stage kind the `ott3r` binary knows.
pub fn registry() -> Registry {
    let mut r = Registry::with_builtins();
    r.register::<synthetic::Synthetic>()
        .register::<ingest::Ingest>()
        .register::<distill::Distill>()
        .register::<sample::Sample>()
        .register::<teacher::Teacher>()
        .register::<filter::Filter>()
        .register::<cache::Quantize>()
        .register::<eval::Eval>()
        .register::<export::Export>()
        .register::<report::Report>()
        .register::<bench::Bench>()
        .register::<colmap_baseline::ColmapBaseline>()
        .register::<train::Train>()
        .register::<adapters::stage::DatasetAdapter>();
    r
}

/// The command line with [`registry`]; exit code 2 on error.
pub fn main() -> std::process::ExitCode {
    // First: `system` must be applied before anything large is allocated.
    if let Err(e) = ott3r_nn::alloc::configure_from_env() {
        eprintln!("error: {e}");
        return std::process::ExitCode::from(2);
    }
    pipeline::cli::main_with::<cli::Extra>(registry(), cli::dispatch)
}
