//! File formats the stage kinds read and write: images (PNG, header sizes), depth maps,
//! NumPy `.npy` / `.npz`, PLY, videos (decoded by ffmpeg), COLMAP's text model, the images' preprocessing for a network,
//! the names of a scene's output folder, and typed access to the golden tests' safetensors files. The readers fail with a [`ReadError`] (which kind of
//! problem, the file, the error underneath).

pub mod colmap;
pub mod depth;
pub mod error;
pub mod image;
pub mod names;
pub mod npz;
pub mod ply;
pub mod preprocess;
pub mod resolution;
pub mod safetensors;
pub mod video;

pub use error::{ReadError, ReadErrorKind};
