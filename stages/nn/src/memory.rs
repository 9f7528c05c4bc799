//! The process's resident memory from Linux `/proc/self`, as the benchmarks report it (the
//! `bench` stage and the nn benches): the peak resident set (`VmHWM`) over a span of work,
//! reset at its start, so it includes the weights and the runtime, as a user's process has them.

/// Which figure of `/proc/self/status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resident {
    /// `VmHWM`: the peak resident set since the process started or [`reset_peak`].
    Peak,
    /// `VmRSS`: the resident set now.
    Now,
}

/// That figure in MiB; NaN where `/proc/self/status` is unavailable (not Linux).
pub fn resident_mib(which: Resident) -> f64 {
    let key = match which {
        Resident::Peak => "VmHWM:",
        Resident::Now => "VmRSS:",
    };
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// [`resident_mib`] in GiB.
pub fn resident_gib(which: Resident) -> f64 {
    resident_mib(which) / 1024.0
}

/// Resets the peak to the current resident set (Linux: `5` to `/proc/self/clear_refs`); a
/// no-op where that file does not exist.
pub fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    #[test]
    fn the_peak_follows_a_touched_buffer_and_resets() {
        reset_peak();
        let before = resident_mib(Resident::Peak);
        assert!(before > 0.0 && before.is_finite(), "VmHWM {before}");
        let mut v = vec![0u8; 64 << 20];
        // Touch every page, so the buffer is resident (untouched pages are not).
        for i in (0..v.len()).step_by(4096) {
            v[i] = 1;
        }
        std::hint::black_box(&v);
        let during = resident_mib(Resident::Peak);
        assert!(
            during >= before + 60.0,
            "peak {during} MiB after touching 64 MiB (from {before})"
        );
        assert!(resident_mib(Resident::Now) <= during + 1.0);
        drop(v);
        reset_peak();
        // Tests run in parallel threads: another test may hold memory, but not 64 MiB less.
        assert!(resident_mib(Resident::Peak) < during + 64.0);
    }
}
