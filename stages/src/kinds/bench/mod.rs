//! The `bench` kind: a model's latency and peak memory against the number of views. Its part
//! is one function (the model loaded, the passes timed, the `latency` table), so it is all in
//! [`stage`].

pub mod stage;

pub use stage::{Bench, BenchParams};
