//! Evaluation metrics (pi3's protocol). The code lives in `ott3r_geom` (its golden tests
//! build without polars, arrow or burn); these paths re-export it for the stages.
//!
//! - [`mod@umeyama`]: Sim3 / rigid alignment of corresponding points.
//! - [`relpose`]: relative-pose errors and RRA / RTA / AUC from world-to-camera extrinsics.
//! - [`depth`]: monocular depth metrics with median or IRLS scale alignment.
//! - [`kdtree`]: an exact 3-D k-d tree (nearest and k-nearest neighbours).
//! - [`mod@icp`]: point-to-point ICP with open3d `registration_icp` semantics.
//! - [`normals`]: 30-NN PCA normals as open3d `estimate_normals`.
//! - [`recon`]: accuracy / completion / normal consistency and the whole
//!   Umeyama -> ICP -> normals -> metrics chain.
//! - [`safetensors`]: typed accessors for golden files over `ott3r_nn`'s reader (the stages'
//!   and the end-to-end tests').

pub mod safetensors;

pub use ott3r_geom::metrics::{depth, recon, relpose};
pub use ott3r_geom::{icp, kdtree, normals};

pub use depth::{
    depth_metrics, frame_depth_metrics, DepthMetrics, DepthOptions, FrameDepthMetrics, ScaleAlign,
};
pub use icp::{icp, IcpCriteria, IcpResult};
pub use kdtree::KdTree;
pub use normals::{estimate_normals, DEFAULT_NORMAL_KNN};
pub use ott3r_geom::umeyama::{self, umeyama, Sim3};
pub use recon::{
    nearest_neighbours, recon_after_alignment, recon_metrics, reconstruction_metrics, ReconChain,
    ReconMetrics,
};
pub use relpose::{relpose_metrics, PairError, RelPoseMetrics};

/// Root of the golden data (layout of `shared/golden/`): `$OTT3R_GOLDEN`, else the repo copy,
/// since users' clones have no `../shared`.
#[cfg(test)]
pub(crate) fn golden_file(rel: &str) -> std::path::PathBuf {
    let root = std::env::var_os("OTT3R_GOLDEN")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/golden").into());
    root.join(rel)
}
