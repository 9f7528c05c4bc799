//! pi3's geometry utilities, ported from `pi3/utils/geometry.py` and the Pi3X odometry helpers,
//! and golden-tested against `tests/golden/metrics/` (see its README for the exact rules).
//!
//! Conventions: camera frame x right, y down, z forward; images are row-major `(H, W)` flat
//! buffers with explicit `h, w`; point and normal maps are `(H, W, 3)` as `[f32; 3]` per pixel.
//! Functions work on one view; callers loop over views.
//!
//! - [`edges`]: [`depth_edge`], [`points_to_normals`], [`normal_edge`], [`depth_normal_edge`]
//!   and the inference scripts' point filter ([`point_filter_mask`], [`valid_mask`]).
//! - [`camera`]: [`se3_inverse`], the camera head's 9-D rotation to pose ([`pose_from_9d`]),
//!   intrinsics from ray directions ([`recover_intrinsic_from_rays`]) and the masked Sim(3)
//!   Umeyama alignment of chunks ([`sim3_umeyama_masked`]).
//! - [`resample`]: ground-truth depth and intrinsics at another resolution
//!   ([`resample::resample_depth`]).

pub mod camera;
pub mod edges;
pub mod resample;

#[cfg(test)]
mod test_support;

pub use camera::{
    pose_from_9d, recover_intrinsic_from_rays, rotation_from_9d, se3_inverse, se3_inverse_f32,
    sim3_apply_points, sim3_apply_pose, sim3_umeyama_masked, sim3_umeyama_masked_batch,
    SIM3_MIN_PAIRS,
};
pub use edges::{
    depth_edge, depth_normal_edge, normal_edge, point_filter_mask, points_to_normals, valid_mask,
    EdgeRule,
};
