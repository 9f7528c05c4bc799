//! Evaluation metrics (pi3 protocol), golden-tested (being written).
