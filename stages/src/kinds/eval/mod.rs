//! The `eval` kind: [`stage`] (params, the stage, one part per part of the predictions cache)
//! and [`score`] (one sample's depth, relative-pose and reconstruction metrics against the
//! ground truth).

pub mod score;
pub mod stage;

pub use score::eval_sample;
pub use stage::{Eval, EvalParams};
