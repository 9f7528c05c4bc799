//! Evaluation metrics (pi3's protocol), golden-tested against `tests/golden/eval/`.
//!
//! - [`mod@umeyama`]: Sim3 / rigid alignment of corresponding points.
//! - [`relpose`]: relative-pose errors and RRA / RTA / AUC from world-to-camera extrinsics.
//! - [`depth`]: monocular depth metrics with median or IRLS scale alignment.
//! - [`kdtree`]: an exact 3-D k-d tree (nearest and k-nearest neighbours).
//! - [`mod@icp`]: point-to-point ICP with open3d `registration_icp` semantics.
//! - [`normals`]: 30-NN PCA normals as open3d `estimate_normals`.
//! - [`recon`]: accuracy / completion / normal consistency and the whole
//!   Umeyama -> ICP -> normals -> metrics chain.
//! - [`safetensors`]: a small reader for the golden files.

pub mod depth;
pub mod icp;
pub mod kdtree;
pub mod normals;
pub mod recon;
pub mod relpose;
pub mod safetensors;
pub mod umeyama;

pub use depth::{
    depth_metrics, frame_depth_metrics, DepthMetrics, DepthOptions, FrameDepthMetrics, ScaleAlign,
};
pub use icp::{icp, IcpCriteria, IcpResult};
pub use kdtree::KdTree;
pub use normals::{estimate_normals, DEFAULT_NORMAL_KNN};
pub use recon::{
    nearest_neighbours, recon_after_alignment, recon_metrics, reconstruction_metrics, ReconChain,
    ReconMetrics,
};
pub use relpose::{relpose_metrics, PairError, RelPoseMetrics};
pub use umeyama::{umeyama, Sim3};

/// Root of the golden data (layout of `shared/golden/`): `$OTT3R_GOLDEN`, else the repo copy,
/// since users' clones have no `../shared`.
#[cfg(test)]
pub(crate) fn golden_file(rel: &str) -> std::path::PathBuf {
    let root = std::env::var_os("OTT3R_GOLDEN")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/golden").into());
    root.join(rel)
}

/// Largest absolute elementwise difference (test support).
#[cfg(test)]
pub(crate) fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
