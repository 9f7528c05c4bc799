//! The `colmap` kind, the classical baseline: [`stage`] (params, the stage, one part per
//! sample, its table), [`run`] (COLMAP's steps on one sample), [`model`] (the text model's
//! images read back) and [`score`] (the registered poses scored as `eval` scores poses).

pub mod model;
pub mod run;
pub mod score;
pub mod stage;

pub use model::{read_images_txt, RegisteredImage};
pub use run::find_binary;
pub use stage::{ColmapBaseline, ColmapParams, Missing};
