//! Evaluation metrics (pi3's protocol), golden-tested against `tests/golden/eval/`.
//!
//! - [`depth`]: monocular depth metrics with median or IRLS scale alignment.
//! - [`relpose`]: relative-pose errors and RRA / RTA / AUC from world-to-camera extrinsics.
//! - [`recon`]: accuracy / completion / normal consistency and the whole
//!   Umeyama -> ICP -> normals -> metrics chain.

pub mod depth;
pub mod recon;
pub mod relpose;
