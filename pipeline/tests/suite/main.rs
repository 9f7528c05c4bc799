//! The engine's integration tests, one test binary (fewer links of polars and arrow).

mod cutoff;
mod engine;
mod recipe_errors;
