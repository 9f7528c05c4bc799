//! The `export` stage: a teacher's (or student's) predictions as the files the field reads,
//! per scene, under `<workdir>/<stage>/<dataset>/<scene>/`:
//! - `points.ply`: the fused cloud, binary little-endian, `x y z` + `red green blue` +
//!   `confidence`, kept pixels only (filter mask, or sigmoid(conf) > `conf_threshold`);
//! - `sparse/0/{cameras,images,points3D}.txt`: a COLMAP text model at the source images'
//!   resolution (pinhole fitted per view to its local points; world-to-camera quaternions;
//!   `max_points3d` points subsampled from the cloud, each with its one observation), the layout
//!   COLMAP and Gaussian-splatting trainers load;
//! - `depth/<name>.png` (16-bit, millimetres of the model's unit, 0 = no depth),
//!   `depth/<name>.npy` (float32 H x W, 0 = no depth), `confidence/<name>.png` (8-bit,
//!   255 x sigmoid(logit)), at the maps' resolution;
//! - `cameras.json`: per frame the image, intrinsics and camera-to-world pose (OpenCV axes);
//! - `transforms.json`: the same cameras in nerfstudio's format (OpenGL axes, `nerfstudio.rs`);
//! - `preview.png`: the cloud rendered from a few cameras;
//! - `fused.ply` (with `fuse_voxel`): the cloud merged on a voxel grid (`fuse.rs`).
//!
//! Long sequences: `sample` with `strategy: chunks` and `align: chunks` here chain the windows
//! into one world by a Sim3 on their shared frames (`frames.rs`). `gauge: first_camera` puts the
//! first camera at the origin. Output table `frames`: one row per exported frame. One part per
//! scene; within a scene, samples stream through one at a time (`scene.rs`), so memory does
//! not grow with the scene's length.
//!
//! The files: [`stage`] (params, the stage, the `frames` table), [`index`] (the scenes of the
//! teacher table and the parts read for them), [`scene`] (one scene's files, written as its
//! frames are placed), [`files`] (one frame's depth and confidence files, its fitted pinhole,
//! file names), [`frames`] and [`chain`] (placing samples in one world), [`fuse`],
//! [`nerfstudio`] and [`preview`].

pub mod chain;
pub mod files;
pub mod frames;
pub mod fuse;
pub mod index;
pub mod nerfstudio;
pub mod preview;
pub mod scene;
pub mod stage;

pub use files::{depth_to_mm, fit_pinhole};
pub use frames::{Align, Frame, FrameInfo};
pub use stage::{frames_schema, Export, ExportParams, Gauge, DISAGREEING_LINK};
