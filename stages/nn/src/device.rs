//! Backend selection by name: `cpu` (burn's `flex`, always built) and, in builds with the
//! `wgpu` cargo feature, `wgpu` adapters (Vulkan, Metal or DX12; on a machine without a GPU,
//! a software Vulkan driver such as Mesa's lavapipe, Debian package `mesa-vulkan-drivers`).
//!
//! Names:
//! - `cpu`: [`Device::flex()`].
//! - `wgpu`: the default adapter (wgpu's pick, a high-performance GPU first; a CPU adapter
//!   such as lavapipe when it is the only one; `CUBECL_WGPU_DEFAULT_DEVICE` overrides).
//! - `wgpu:N`: the N-th discrete GPU (0-based).
//! - `wgpu:integrated:N`: the N-th integrated GPU.
//! - `wgpu:cpu`: the first CPU (software) adapter, e.g. lavapipe.
//!
//! [`device_from_name`] opens a wgpu adapter right away, so a missing driver is an error here
//! and not a panic at the first tensor operation. burn picks the graphics API (on Linux the
//! first of Vulkan, DX12, OpenGL with an adapter, a hardware one preferred): with no Vulkan
//! driver but Mesa's EGL installed, `wgpu` comes up on OpenGL (llvmpipe).

/// burn's device, so callers need not depend on burn.
pub use burn::tensor::Device;

/// The file-to-file forward pass on a chosen device (`lib.rs` re-exports only the CPU
/// [`forward_file`](crate::forward_file)).
pub use crate::forward_file::forward_file_on;

/// Which device a name asks for (parsed; no hardware touched).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceName {
    /// burn's `flex` CPU backend.
    Cpu,
    /// A wgpu adapter (needs the `wgpu` feature to open).
    Wgpu(WgpuAdapter),
}

/// The wgpu adapter a name selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WgpuAdapter {
    /// wgpu's default adapter.
    Default,
    /// The N-th discrete GPU.
    Discrete(usize),
    /// The N-th integrated GPU.
    Integrated(usize),
    /// The first CPU (software) adapter.
    Cpu,
}

/// The backends this build carries, by the name [`device_from_name`] takes: `cpu` always,
/// `wgpu` with the `wgpu` feature.
pub fn built_backends() -> Vec<&'static str> {
    let mut v = vec!["cpu"];
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// The device names this build accepts, for error messages.
pub fn accepted_names() -> &'static str {
    if cfg!(feature = "wgpu") {
        "`cpu`, `wgpu`, `wgpu:N` (N-th discrete GPU), `wgpu:integrated:N`, `wgpu:cpu`"
    } else {
        "`cpu` (this build has no `wgpu` feature: build with `--features wgpu` for GPU devices)"
    }
}

/// Parse a device name without opening anything. Names of backends this build lacks are
/// errors that list what it accepts.
pub fn parse_device_name(name: &str) -> Result<DeviceName, String> {
    let parsed = parse_any(name.trim()).ok_or_else(|| {
        format!(
            "unknown device `{name}`: this build accepts {}",
            accepted_names()
        )
    })?;
    if matches!(parsed, DeviceName::Wgpu(_)) && !cfg!(feature = "wgpu") {
        return Err(format!(
            "device `{name}` needs the `wgpu` cargo feature, which this build lacks (rebuild with `--features wgpu`); this build accepts {}",
            accepted_names()
        ));
    }
    Ok(parsed)
}

/// Every name any build understands; the feature check is [`parse_device_name`]'s.
fn parse_any(s: &str) -> Option<DeviceName> {
    let index = |t: &str| t.parse::<usize>().ok();
    Some(match s {
        "cpu" => DeviceName::Cpu,
        "wgpu" => DeviceName::Wgpu(WgpuAdapter::Default),
        "wgpu:cpu" => DeviceName::Wgpu(WgpuAdapter::Cpu),
        _ => {
            let rest = s.strip_prefix("wgpu:")?;
            match rest.strip_prefix("integrated:") {
                Some(n) => DeviceName::Wgpu(WgpuAdapter::Integrated(index(n)?)),
                None => DeviceName::Wgpu(WgpuAdapter::Discrete(index(rest)?)),
            }
        }
    })
}

/// The burn device for `name` (see the module docs). A wgpu device is opened here (adapter,
/// logical device, queue); opening it again by the same name returns the same device.
pub fn device_from_name(name: &str) -> Result<Device, String> {
    match parse_device_name(name)? {
        DeviceName::Cpu => Ok(Device::flex()),
        DeviceName::Wgpu(adapter) => open_wgpu(name, adapter),
    }
}

/// A one-line description of `device` for logs: the adapter's own name where the backend
/// reports one (`llvmpipe (LLVM 15.0.6, 256 bits)` for lavapipe), else its debug form.
pub fn describe(device: &Device) -> String {
    #[cfg(feature = "wgpu")]
    if let Some(id) = device.identity() {
        return format!("{}, {device:?}", id.name);
    }
    format!("{device:?}")
}

/// Bytes the device's allocator holds now: live tensors plus the pages it keeps for reuse
/// (burn's `bytes_reserved`, the figure comparable with PyTorch's `max_memory_reserved`). The
/// runtime's own context (driver, shader caches) is not in it. `None` on the CPU backend,
/// whose tensors live in the process heap: measure the resident set there.
pub fn reserved_bytes(device: &Device) -> Option<u64> {
    device.memory_pool_usage().map(|u| u.bytes_reserved)
}

/// The peak of [`reserved_bytes`] over a span of work, sampled on a thread every `period`
/// and once more at [`PeakReserved::finish`]. Sampling goes through the device's stream, so a
/// sample lands between operations; pools only grow inside a pass, so a pass's peak is caught
/// at its end at the latest. Start it after `device.memory_cleanup()` to measure the span's own
/// memory rather than what earlier work left cached.
pub struct PeakReserved {
    device: Device,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    sampler: std::thread::JoinHandle<u64>,
}

impl PeakReserved {
    /// `None` where the device reports no allocator state (the CPU backend).
    pub fn start(device: &Device, period: std::time::Duration) -> Option<Self> {
        let first = reserved_bytes(device)?;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (d, s) = (device.clone(), stop.clone());
        let sampler = std::thread::spawn(move || {
            let mut peak = first;
            while !s.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(period);
                peak = peak.max(reserved_bytes(&d).unwrap_or(0));
            }
            peak
        });
        Some(Self {
            device: device.clone(),
            stop,
            sampler,
        })
    }

    /// Stops sampling; the peak in bytes.
    pub fn finish(self) -> u64 {
        let last = reserved_bytes(&self.device).unwrap_or(0);
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.sampler.join().unwrap_or(0).max(last)
    }
}

/// Runs `warmup` untimed passes, then `repeats` timed ones, and returns the median of the
/// timed seconds (each pass reports its own) with the device pool's peak over all of them
/// (`None` on the CPU backend). Cached pool pages are released first, so the peak is the
/// passes' own; the pool is sampled every 5 ms over the untimed passes and read after each
/// timed one, so that sampling, which goes through the device's stream, stays out of the
/// timings. The first error of a pass ends the run.
pub fn time_passes<E>(
    device: &Device,
    warmup: usize,
    repeats: usize,
    mut pass: impl FnMut() -> Result<f64, E>,
) -> Result<(f64, Option<u64>), E> {
    assert!(repeats > 0, "at least one timed pass");
    device.memory_cleanup();
    let sampler = PeakReserved::start(device, std::time::Duration::from_millis(5));
    let untimed = (0..warmup).try_for_each(|_| pass().map(drop));
    let mut peak = sampler.map(PeakReserved::finish);
    untimed?;
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        times.push(pass()?);
        peak = peak.max(reserved_bytes(device));
    }
    times.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], peak))
}

#[cfg(not(feature = "wgpu"))]
fn open_wgpu(name: &str, _adapter: WgpuAdapter) -> Result<Device, String> {
    // parse_device_name refuses wgpu names in this build.
    unreachable!("device `{name}` was accepted without the `wgpu` feature")
}

#[cfg(feature = "wgpu")]
fn open_wgpu(name: &str, adapter: WgpuAdapter) -> Result<Device, String> {
    use std::sync::Mutex;

    use burn::tensor::wgpu::WgpuInitError;
    use burn::tensor::DeviceKind;

    // One runtime per selector and process: burn refuses to initialise a selector twice.
    static OPENED: Mutex<Vec<(WgpuAdapter, Device)>> = Mutex::new(Vec::new());
    let mut opened = OPENED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, d)) = opened.iter().find(|(a, _)| *a == adapter) {
        return Ok(d.clone());
    }
    let kind = match adapter {
        WgpuAdapter::Default => DeviceKind::DefaultDevice,
        WgpuAdapter::Discrete(i) => DeviceKind::DiscreteGpu(i),
        WgpuAdapter::Integrated(i) => DeviceKind::IntegratedGpu(i),
        WgpuAdapter::Cpu => DeviceKind::Cpu,
    };
    let device = match Device::wgpu_options().device_kind(kind.clone()).init() {
        Ok(d) => d,
        // Something else in this process (a tensor made on `Device::wgpu(kind)`) initialised
        // the selector first: that runtime is up, use it.
        Err(WgpuInitError::Registration { .. }) => Device::wgpu(kind),
        Err(e @ WgpuInitError::AdapterUnavailable { .. }) => {
            return Err(format!(
                "device `{name}`: no wgpu adapter: {e}. Install a Vulkan driver: your GPU's, or on a machine without one Mesa's software Vulkan (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`; `vulkaninfo --summary` from `vulkan-tools` lists the adapters)"
            ))
        }
        Err(e) => return Err(format!("device `{name}`: {e}")),
    };
    opened.push((adapter, device.clone()));
    Ok(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_is_always_built_and_accepted() {
        assert_eq!(built_backends()[0], "cpu");
        assert_eq!(parse_device_name("cpu"), Ok(DeviceName::Cpu));
        assert_eq!(parse_device_name(" cpu "), Ok(DeviceName::Cpu));
        assert_eq!(device_from_name("cpu").unwrap(), Device::flex());
    }

    #[test]
    fn unknown_names_list_what_this_build_accepts() {
        for bad in [
            "gpu",
            "cuda",
            "CPU",
            "wgpu:",
            "wgpu:x",
            "wgpu:-1",
            "wgpu:integrated:",
            "flex",
        ] {
            let e = parse_device_name(bad).unwrap_err();
            assert!(e.contains(&format!("`{bad}`")), "{bad}: {e}");
            assert!(e.contains("`cpu`"), "{bad}: {e}");
            assert_eq!(e.contains("`wgpu:N`"), cfg!(feature = "wgpu"), "{bad}: {e}");
            assert!(device_from_name(bad).is_err());
        }
    }

    #[test]
    // `cfg!` asserts: what the build accepts depends on its features.
    #[allow(clippy::assertions_on_constants)]
    fn wgpu_names_parse() {
        for (name, adapter) in [
            ("wgpu", WgpuAdapter::Default),
            ("wgpu:0", WgpuAdapter::Discrete(0)),
            ("wgpu:3", WgpuAdapter::Discrete(3)),
            ("wgpu:integrated:1", WgpuAdapter::Integrated(1)),
            ("wgpu:cpu", WgpuAdapter::Cpu),
        ] {
            assert_eq!(parse_any(name), Some(DeviceName::Wgpu(adapter)), "{name}");
            match parse_device_name(name) {
                Ok(d) => {
                    assert!(
                        cfg!(feature = "wgpu"),
                        "{name} accepted without the feature"
                    );
                    assert_eq!(d, DeviceName::Wgpu(adapter));
                }
                Err(e) => {
                    assert!(!cfg!(feature = "wgpu"), "{name}: {e}");
                    assert!(
                        e.contains("needs the `wgpu` cargo feature")
                            && e.contains("--features wgpu"),
                        "{e}"
                    );
                }
            }
        }
    }

    #[cfg(not(feature = "wgpu"))]
    #[test]
    fn without_the_feature_only_cpu_is_built() {
        assert_eq!(built_backends(), vec!["cpu"]);
        let e = device_from_name("wgpu").unwrap_err();
        assert!(
            e.contains("`wgpu` cargo feature") && e.contains("this build accepts `cpu`"),
            "{e}"
        );
    }

    #[test]
    fn the_cpu_backend_reports_no_device_pool() {
        // Its tensors are process heap: benchmarks read the resident set there instead.
        assert_eq!(reserved_bytes(&Device::flex()), None);
        assert!(
            PeakReserved::start(&Device::flex(), std::time::Duration::from_millis(1)).is_none()
        );
    }

    /// A GPU pool reports what a pass allocates (on lavapipe without a GPU; fails, rather than
    /// skips, where no wgpu adapter opens, like the golden parity test).
    #[cfg(feature = "wgpu")]
    #[test]
    fn a_wgpu_pool_reports_its_peak() {
        use burn::tensor::{Tensor, TensorData};
        let device = device_from_name("wgpu")
            .expect("a wgpu adapter (lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)");
        device.memory_cleanup();
        let peak = PeakReserved::start(&device, std::time::Duration::from_millis(1))
            .expect("wgpu reports its pool");
        let n = 4 << 20; // 16 MiB of f32
        let x = Tensor::<1>::from_data(TensorData::new(vec![1.0f32; n], [n]), &device);
        let y = (x.clone() * 2.0 + x).sum();
        assert_eq!(y.into_data().to_vec::<f32>().unwrap()[0], 3.0 * n as f32);
        let bytes = peak.finish();
        assert!(
            bytes >= 16 << 20,
            "peak reserved {bytes} B for a 16 MiB tensor"
        );
    }

    #[cfg(feature = "wgpu")]
    #[test]
    fn with_the_feature_wgpu_is_built() {
        assert_eq!(built_backends(), vec!["cpu", "wgpu"]);
    }
}
