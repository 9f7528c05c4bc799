//! The `report` kind: the evaluations of several models side by side ([`stage`]), its inputs
//! told apart by their stages' kinds ([`inputs`]), the rows it reads per model
//! ([`model_rows`]), the page it writes ([`page`]) with its learning curves ([`curves`]),
//! depth and confidence grids ([`views`]) and figures ([`plot`]), and its `summary` table
//! ([`summary`]).

mod curves;
mod inputs;
pub mod model_rows;
mod page;
pub mod plot;
pub mod stage;
mod summary;
mod views;

pub use stage::Report;
