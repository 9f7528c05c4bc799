//! Peak resident memory of the bench process (Linux `/proc`), shared by the benches.

/// VmHWM (peak resident set) in GiB; NaN where `/proc/self/status` is unavailable.
pub fn peak_rss_gib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / (1024.0 * 1024.0))
}

/// Reset VmHWM to the current resident set (Linux: `5` to `/proc/self/clear_refs`).
pub fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}
