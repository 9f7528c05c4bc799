//! The `teacher` kind: dense per-view labels for every sample, from the ground truth
//! ([`ground_truth`]), pi3 or a student ([`crate::models`] loads the networks). Its params, a
//! model with exactly its own keys, are in [`params`]; the part loop in [`stage`].

pub mod ground_truth;
pub mod params;
pub mod stage;

pub use params::TeacherParams;
pub use stage::Teacher;
