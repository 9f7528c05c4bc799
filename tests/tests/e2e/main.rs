//! End-to-end tests of the ott3r CLI, one test binary: every module used to be its own binary,
//! and each linked polars, arrow and burn again (a gigabyte apiece with debug info), which filled
//! CI's disk. Modules are independent; tests share nothing but `common`.

mod common;

mod cache;
mod cli;
mod colmap;
mod data;
mod docs;
mod guide;
mod incremental;
mod infer;
mod k8s;
mod model;
mod recipes;
mod reference;
mod resume;
mod s3;
mod slurm;
mod train;
mod video;
