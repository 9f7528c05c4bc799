//! Ray-cast renderer (placeholder; being written).
