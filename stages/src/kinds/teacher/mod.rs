//! The `teacher` kind: dense per-view labels for every sample, from the ground truth
//! ([`ground_truth`]), pi3 or a student ([`crate::models`] loads the networks). Its params, a
//! model with exactly its own keys, are in [`params`]; the part loop in [`stage`], how samples
//! become parts in `parts`, what a part writes in `output`.

pub mod ground_truth;
mod output;
pub mod params;
mod parts;
pub mod stage;

pub use params::TeacherParams;
pub use stage::Teacher;
