//! The `teacher` kind: dense per-view labels for every sample, from the ground truth, pi3
//! or a student ([`crate::models`] loads the networks). See [`stage`].

pub mod stage;

pub use stage::{Teacher, TeacherParams};
