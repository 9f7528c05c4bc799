//! Deterministic random numbers (placeholder; being written).
