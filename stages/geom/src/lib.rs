//! Geometry and evaluation metrics of OTT3R: poses, similarity transforms, intrinsics, the
//! nearest rotation, Umeyama alignment, an exact k-d tree, ICP, normals, pi3's per-view map
//! utilities (edges, resampling) and the depth / relative-pose / reconstruction metrics.
//!
//! Pure math over slices and nalgebra types: no I/O, no tables, no tensors. That keeps the
//! golden tests (`tests/golden/eval/`, `tests/golden/metrics/`, or `$OTT3R_GOLDEN`) buildable
//! without polars, arrow or burn.
//!
//! # Conventions
//! - Camera frame (OpenCV): x right, y down, z forward. Pixel centres at integer coordinates:
//!   `u = fx * x / z + cx`, `v = fy * y / z + cy` ([`Intrinsics`]).
//! - Poses are **camera-to-world** unless a type or a name says otherwise: [`CamToWorld`]
//!   (`x_world = R x_cam + t`), its inverse [`WorldToCam`] (the relative-pose metrics take
//!   world-to-camera poses, as pi3's evaluation does). A table row holds a pose as the
//!   row-major `[R | t]` of [`CamToWorld::to_row`]; a raw 4x4 is only a homogeneous form on the
//!   way to a formula (`to_homogeneous`), or pi3's f32 interface ([`se3_inverse_f32`]).
//! - Units: translations, points and distances keep their input's unit (metres when the
//!   source is metric); angles in the metrics are degrees. Matrices act on column vectors.
//! - One implementation per concept: [`nearest_rotation`], [`se3_inverse`], [`Sim3`] with
//!   [`umeyama`]. Where a golden test needs a reference's exact arithmetic that differs from the
//!   general form (pi3's masked f32-count Sim(3), its quaternion rotation error), that variant
//!   lives in [`reference`], named after the reference function.
//!
//! # Modules
//! - [`pose`]: [`CamToWorld`], [`WorldToCam`], [`se3_inverse`].
//! - [`rotation`]: [`nearest_rotation`], [`rotation_from_9d`] (the camera head's 9-D output).
//! - [`mod@umeyama`]: [`Sim3`], [`umeyama`], [`umeyama_weighted`].
//! - [`camera`]: [`Intrinsics`], [`pose_from_9d`], [`recover_intrinsic_from_rays`].
//! - [`kdtree`], [`mod@icp`], [`normals`]: nearest neighbours, point-to-point ICP (open3d
//!   semantics), PCA normals.
//! - [`photometric`]: direct photometric alignment of views with depth (pose refinement).
//! - [`edges`], [`resample`]: per-view depth / normal edges and point filters; ground truth
//!   resampled to another resolution.
//! - [`metrics`]: depth, relative-pose and reconstruction metrics (pi3's protocol).
//! - [`reference`]: reference-exact variants (see above).

pub mod camera;
pub mod edges;
pub mod error;
pub mod icp;
pub mod kdtree;
pub mod metrics;
pub mod normals;
pub mod photometric;
pub mod pose;
pub mod reference;
pub mod resample;
pub mod rotation;
pub mod umeyama;

#[cfg(test)]
mod golden;

pub use camera::{pose_from_9d, recover_intrinsic_from_rays, se3_inverse_f32, Intrinsics};
pub use error::{GeomError, GeomErrorKind};
pub use pose::{se3_inverse, CamToWorld, WorldToCam};
pub use rotation::{nearest_rotation, rotation_from_9d};
pub use umeyama::{umeyama, umeyama_weighted, Sim3};
