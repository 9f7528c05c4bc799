//! Procedural scenes (placeholder; being written).
