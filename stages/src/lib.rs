//! OTT3R's stages: everything 3D lives here (synthetic data, ingest, sampling, the teacher,
//! filtering, the training cache, the student, evaluation, export). The engine in `pipeline`
//! knows none of it. This file is the registry; the layout:
//!
//! - [`kinds`]: one room per stage kind, named exactly as the kind a recipe names
//!   (`kinds/quantize/`, `kinds/dataset/`, `kinds/colmap/` ...): params, the `TypedStage`,
//!   the part loop and the kind's own logic. A kind never imports another kind
//!   (`tools/module-graph/cycles.py` checks it).
//! - [`tables`]: what kinds exchange: manifest rows and columns, samples, teacher views, filter
//!   masks, eval rows, pose rows, the training cache's codec, table and reader.
//! - [`io`]: file formats: images, depth maps, `.npy` / `.npz`, PLY, COLMAP text, the
//!   network preprocessing of images, output folder names, the golden tests' safetensors.
//! - [`models`]: the networks kinds run (`model:` choice, pi3 on a sample, student loading),
//!   on `ott3r_nn`.
//! - Geometry and metrics are the `ott3r_geom` crate's (nalgebra only), imported from it.
//! - [`rng`], [`placement`] (device and precision), [`filedeps`] (digests of named files):
//!   helpers any kind may use.
//! - [`cli`], [`infer`]: the `ott3r` binary's own commands (`cache`, `infer`) beside the
//!   engine's.

pub mod cli;
pub mod filedeps;
pub mod infer;
pub mod init;
pub mod io;
pub mod kinds;
pub mod models;
pub mod placement;
pub mod rng;
pub mod tables;

use pipeline::Registry;

/// Every stage kind the `ott3r` binary knows.
pub fn registry() -> Registry {
    let mut r = Registry::with_builtins();
    r.register::<kinds::synthetic::Synthetic>()
        .register::<kinds::ingest::Ingest>()
        .register::<kinds::distill::Distill>()
        .register::<kinds::sample::Sample>()
        .register::<kinds::teacher::Teacher>()
        .register::<kinds::filter::Filter>()
        .register::<kinds::quantize::Quantize>()
        .register::<kinds::eval::Eval>()
        .register::<kinds::export::Export>()
        .register::<kinds::report::Report>()
        .register::<kinds::bench::Bench>()
        .register::<kinds::colmap::ColmapBaseline>()
        .register::<kinds::train::Train>()
        .register::<kinds::dataset::stage::DatasetAdapter>();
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
