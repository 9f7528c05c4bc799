//! The ott3r engine: YAML recipes executed as a resumable, fingerprinted DAG whose edges are
//! Parquet datasets on an object store. It knows nothing about 3D; the stages do.
//!
//! - [`recipe`]: the YAML file, parsed with positions for messages.
//! - [`plan`]: a recipe checked against the [`stage::Registry`] and ordered.
//! - [`stage`]: the stage contract ([`stage::TypedStage`]) and the registry.
//! - [`fingerprint`]: what makes a stage stale; [`stale`]: why, typed.
//! - [`filehash`]: content hashes of named files (stat cache); workdir-relative paths.
//! - [`plan_memo`]: keyed stages' planned parts, reused while what they came from is unchanged.
//! - [`dataset`]: Parquet parts, part records and `_stage.json` commits.
//! - [`store`]: object_store access (local folders, `file://`, `s3://`).
//! - [`executor`]: run / resume / shard / status.
//! - [`query`]: polars SQL over committed datasets.
//! - [`command`]: the built-in `command` kind.
//! - [`kind_doc`], [`reference`]: a kind's reference in the terminal, and every reference page
//!   (kinds, CLI, tables) as Markdown, from the code.
//! - [`cli`]: the `ott3r` command line.

pub mod cli;
pub mod command;
pub mod dataset;
pub mod error;
pub mod executor;
pub mod filehash;
pub mod fingerprint;
pub mod kind_doc;
pub mod lock;
pub mod params;
pub mod plan;
pub mod plan_memo;
pub mod progress;
pub mod query;
pub mod recipe;
pub mod reference;
pub mod schema;
pub mod signals;
pub mod stage;
pub mod stale;
pub mod store;
pub mod submit;
pub mod table_text;

pub use arrow;
pub use error::{Error, Result};
pub use stage::{Registry, TypedStage};
pub mod testkit;
