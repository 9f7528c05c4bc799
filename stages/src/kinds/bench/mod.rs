//! The `bench` kind: a model's latency and peak memory against the number of views. Its
//! params (a network with its own keys) are in [`params`]; the part (the model loaded, the
//! passes timed, the `latency` table) in [`stage`].

pub mod params;
pub mod stage;

pub use params::BenchParams;
pub use stage::Bench;
