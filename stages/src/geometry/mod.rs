//! pi3's geometry utilities (ported from `pi3/utils/geometry.py` and the Pi3X odometry
//! helpers). The code and its golden tests live in `ott3r_geom`; these paths re-export it for
//! the stages.
//!
//! - [`edges`]: [`depth_edge`], [`points_to_normals`], [`normal_edge`], [`depth_normal_edge`]
//!   and the inference scripts' point filter ([`point_filter_mask`], [`valid_mask`]).
//! - [`camera`]: the camera head's 9-D rotation to pose ([`pose_from_9d`]) and intrinsics from
//!   ray directions ([`recover_intrinsic_from_rays`]); [`se3_inverse`] is `ott3r_geom`'s one.
//! - [`reference`]: the masked Sim(3) Umeyama of the Pi3X chunks ([`sim3_umeyama_masked`]).
//! - [`resample`]: ground-truth depth and intrinsics at another resolution
//!   ([`resample::resample_depth`]).

pub use ott3r_geom::{camera, edges, reference, resample};

pub use camera::{pose_from_9d, recover_intrinsic_from_rays, se3_inverse_f32};
pub use edges::{
    depth_edge, depth_normal_edge, normal_edge, point_filter_mask, points_to_normals, valid_mask,
    EdgeRule,
};
pub use ott3r_geom::{rotation_from_9d, se3_inverse};
pub use reference::{
    sim3_apply_points, sim3_apply_pose, sim3_umeyama_masked, sim3_umeyama_masked_batch,
    SIM3_MIN_PAIRS,
};
