//! The `report` kind: the evaluations of several models side by side ([`stage`]), the rows it
//! reads per model ([`model_rows`]) and its figures ([`plot`]).

pub mod model_rows;
pub mod plot;
pub mod stage;

pub use stage::Report;
