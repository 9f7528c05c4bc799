//! View sampling rules (placeholder; being written).
