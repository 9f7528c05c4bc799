//! Backend selection by name: `cpu` (burn's `flex`, always built), in builds with the `wgpu`
//! cargo feature `wgpu` adapters (Vulkan, Metal or DX12; on a machine without a GPU, a
//! software Vulkan driver such as Mesa's lavapipe, Debian package `mesa-vulkan-drivers`), and
//! in builds with the `cuda` feature NVIDIA GPUs through CUDA (the driver's `libcuda.so`,
//! loaded at run time; no CUDA toolkit needed).
//!
//! Names:
//! - `cpu`: [`Device::flex()`].
//! - `wgpu`: the default adapter (wgpu's pick, a high-performance GPU first; a CPU adapter
//!   such as lavapipe when it is the only one; `CUBECL_WGPU_DEFAULT_DEVICE` overrides).
//! - `wgpu:N`: the N-th discrete GPU (0-based).
//! - `wgpu:integrated:N`: the N-th integrated GPU.
//! - `wgpu:cpu`: the first CPU (software) adapter, e.g. lavapipe.
//! - `cuda`: CUDA device 0 ([`Device::cuda`]`(0)`).
//! - `cuda:N`: CUDA device N (0-based, in the driver's order; `CUDA_VISIBLE_DEVICES` applies).
//!
//! [`device_from_name`] opens a wgpu adapter or a CUDA device right away, so a missing driver
//! is an error here and not a panic at the first tensor operation. For wgpu, burn picks the
//! graphics API (on Linux the first of Vulkan, DX12, OpenGL with an adapter, a hardware one
//! preferred): with no Vulkan driver but Mesa's EGL installed, `wgpu` comes up on OpenGL
//! (llvmpipe).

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
    /// The CUDA device with this index (needs the `cuda` feature to open).
    Cuda(usize),
}

/// Why a device name is refused ([`parse_device_name`]) or its device does not open
/// ([`device_from_name`]). Every message names the device as written.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// No build understands the name.
    #[error("unknown device `{name}`: this build accepts {accepted}")]
    Unknown { name: String, accepted: String },
    /// The name asks for a backend this build lacks.
    #[error("device `{name}` needs the `{feature}` cargo feature, which this build lacks (rebuild with `--features {feature}`{setup}); this build accepts {accepted}")]
    MissingFeature {
        name: String,
        feature: &'static str,
        /// What to run before such a build, when anything (` after ...`).
        setup: &'static str,
        accepted: String,
    },
    /// The backend is built but the device does not open: no adapter, no driver, no device
    /// with that index (the reason says what to install or check).
    #[error("device `{name}`: {reason}")]
    Unavailable { name: String, reason: String },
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
/// `wgpu` with the `wgpu` feature, `cuda` with the `cuda` feature.
pub fn built_backends() -> Vec<&'static str> {
    let mut v = vec!["cpu"];
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    v
}

/// The device names this build accepts, for error messages.
pub fn accepted_names() -> String {
    let mut names = vec!["`cpu`"];
    if cfg!(feature = "wgpu") {
        names.push("`wgpu`, `wgpu:N` (N-th discrete GPU), `wgpu:integrated:N`, `wgpu:cpu`");
    }
    if cfg!(feature = "cuda") {
        names.push("`cuda` (CUDA device 0), `cuda:N` (CUDA device N)");
    }
    let missing: Vec<&str> = [
        ("wgpu", cfg!(feature = "wgpu")),
        ("cuda", cfg!(feature = "cuda")),
    ]
    .into_iter()
    .filter(|(_, built)| !built)
    .map(|(f, _)| f)
    .collect();
    let mut s = names.join(", ");
    if !missing.is_empty() {
        let features: Vec<String> = missing.iter().map(|f| format!("`{f}`")).collect();
        let flags: Vec<String> = missing
            .iter()
            .map(|f| format!("`--features {f}`"))
            .collect();
        s += &format!(
            " (this build has no {} feature: build with {} for those GPU devices)",
            features.join(" or "),
            flags.join(" or ")
        );
    }
    s
}

/// The cargo feature a parsed name needs, where this build lacks it.
fn missing_feature(name: &DeviceName) -> Option<&'static str> {
    match name {
        DeviceName::Cpu => None,
        DeviceName::Wgpu(_) => (!cfg!(feature = "wgpu")).then_some("wgpu"),
        DeviceName::Cuda(_) => (!cfg!(feature = "cuda")).then_some("cuda"),
    }
}

/// Parse a device name without opening anything. Names of backends this build lacks are
/// errors that list what it accepts.
pub fn parse_device_name(name: &str) -> Result<DeviceName, DeviceError> {
    let parsed = parse_any(name.trim()).ok_or_else(|| DeviceError::Unknown {
        name: name.to_string(),
        accepted: accepted_names(),
    })?;
    if let Some(feature) = missing_feature(&parsed) {
        // The cuda build links a static LLVM that tools/cuda-llvm/setup.sh installs first.
        let setup = match feature {
            "cuda" => " after `tools/cuda-llvm/setup.sh`",
            _ => "",
        };
        return Err(DeviceError::MissingFeature {
            name: name.to_string(),
            feature,
            setup,
            accepted: accepted_names(),
        });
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
        "cuda" => DeviceName::Cuda(0),
        _ if s.starts_with("cuda:") => DeviceName::Cuda(index(&s["cuda:".len()..])?),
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
/// logical device, queue), and so is a CUDA device (driver, context, streams); opening it
/// again by the same name returns the same device.
pub fn device_from_name(name: &str) -> Result<Device, DeviceError> {
    match parse_device_name(name)? {
        DeviceName::Cpu => Ok(Device::flex()),
        DeviceName::Wgpu(adapter) => open_wgpu(name, adapter),
        DeviceName::Cuda(index) => open_cuda(name, index),
    }
}

/// A one-line description of `device` for logs: the adapter's own name where the backend
/// reports one (`llvmpipe (LLVM 15.0.6, 256 bits)` for lavapipe, the GPU's name on CUDA),
/// else its debug form.
pub fn describe(device: &Device) -> String {
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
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
fn open_wgpu(name: &str, _adapter: WgpuAdapter) -> Result<Device, DeviceError> {
    // parse_device_name refuses wgpu names in this build.
    unreachable!("device `{name}` was accepted without the `wgpu` feature")
}

#[cfg(feature = "wgpu")]
fn open_wgpu(name: &str, adapter: WgpuAdapter) -> Result<Device, DeviceError> {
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
            return Err(DeviceError::Unavailable {
                name: name.to_string(),
                reason: format!("no wgpu adapter: {e}. Install a Vulkan driver: your GPU's, or on a machine without one Mesa's software Vulkan (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`; `vulkaninfo --summary` from `vulkan-tools` lists the adapters)"),
            })
        }
        Err(e) => {
            return Err(DeviceError::Unavailable {
                name: name.to_string(),
                reason: e.to_string(),
            })
        }
    };
    opened.push((adapter, device.clone()));
    Ok(device)
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(name: &str, _index: usize) -> Result<Device, DeviceError> {
    // parse_device_name refuses cuda names in this build.
    unreachable!("device `{name}` was accepted without the `cuda` feature")
}

#[cfg(feature = "cuda")]
fn open_cuda(name: &str, index: usize) -> Result<Device, DeviceError> {
    use burn::tensor::DeviceType;

    // Counting asks the driver without panicking where `libcuda.so` is missing (cubecl-cuda
    // 0.11.3 checks for the library first, and a failing driver counts as no device), whereas
    // the first operation on an unopened `Device::cuda(i)` panics there. (cubecl lists every
    // runtime's devices and burn keeps CUDA's: in a build with `wgpu` too this also lists the
    // wgpu adapters, without opening them.)
    let count = Device::enumerate(DeviceType::Cuda).len();
    if index >= count {
        return Err(DeviceError::Unavailable {
            name: name.to_string(),
            reason: format!("no CUDA device {index} (this machine has {count}). CUDA needs an NVIDIA GPU and its driver (`libcuda.so`, e.g. `nvidia-smi` lists the GPUs); `CUDA_VISIBLE_DEVICES` limits what is visible"),
        });
    }
    let device = Device::cuda(index);
    // Open it now (context, streams, memory pools), so a failure is an error here.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| device.identity())) {
        Ok(_) => Ok(device),
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("the CUDA runtime panicked");
            Err(DeviceError::Unavailable {
                name: name.to_string(),
                reason: format!("CUDA device {index} does not open: {why}"),
            })
        }
    }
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
            "CPU",
            "wgpu:",
            "wgpu:x",
            "wgpu:-1",
            "wgpu:integrated:",
            "flex",
            "CUDA",
            "cuda:",
            "cuda:x",
            "cuda:-1",
            "cuda:0:1",
        ] {
            let e = parse_device_name(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("`{bad}`")), "{bad}: {e}");
            assert!(e.contains("`cpu`"), "{bad}: {e}");
            assert_eq!(e.contains("`wgpu:N`"), cfg!(feature = "wgpu"), "{bad}: {e}");
            assert_eq!(e.contains("`cuda:N`"), cfg!(feature = "cuda"), "{bad}: {e}");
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
            expect_gated(
                name,
                DeviceName::Wgpu(adapter),
                "wgpu",
                cfg!(feature = "wgpu"),
                &[],
            );
        }
    }

    /// `name` parses to `want` in a build with `feature`, and otherwise fails naming the
    /// feature, the flag and every one of `hints`.
    fn expect_gated(name: &str, want: DeviceName, feature: &str, built: bool, hints: &[&str]) {
        match parse_device_name(name) {
            Ok(d) => {
                assert!(built, "{name} accepted without the feature");
                assert_eq!(d, want);
            }
            Err(e) => {
                let e = e.to_string();
                assert!(!built, "{name}: {e}");
                assert!(
                    e.contains(&format!("needs the `{feature}` cargo feature"))
                        && e.contains(&format!("--features {feature}"))
                        && hints.iter().all(|h| e.contains(h)),
                    "{e}"
                );
            }
        }
    }

    #[test]
    // `cfg!` asserts: what the build accepts depends on its features.
    #[allow(clippy::assertions_on_constants)]
    fn cuda_names_parse() {
        for (name, index) in [("cuda", 0), ("cuda:0", 0), ("cuda:3", 3), (" cuda:1 ", 1)] {
            assert_eq!(
                parse_any(name.trim()),
                Some(DeviceName::Cuda(index)),
                "{name}"
            );
            expect_gated(
                name,
                DeviceName::Cuda(index),
                "cuda",
                cfg!(feature = "cuda"),
                &["tools/cuda-llvm/setup.sh"],
            );
        }
    }

    #[test]
    fn built_backends_follow_the_features() {
        let mut want = vec!["cpu"];
        if cfg!(feature = "wgpu") {
            want.push("wgpu");
        }
        if cfg!(feature = "cuda") {
            want.push("cuda");
        }
        assert_eq!(built_backends(), want);
        for b in built_backends() {
            assert!(parse_device_name(b).is_ok(), "{b}");
        }
    }

    #[cfg(not(feature = "wgpu"))]
    #[test]
    fn without_the_feature_wgpu_is_refused() {
        assert!(!built_backends().contains(&"wgpu"));
        let e = device_from_name("wgpu").unwrap_err().to_string();
        assert!(
            e.contains("`wgpu` cargo feature")
                && e.contains("this build accepts `cpu`")
                && e.contains("`--features wgpu`"),
            "{e}"
        );
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn without_the_feature_cuda_is_refused() {
        assert!(!built_backends().contains(&"cuda"));
        for name in ["cuda", "cuda:1"] {
            let e = device_from_name(name).unwrap_err().to_string();
            assert!(
                e.contains(&format!("device `{name}` needs the `cuda` cargo feature"))
                    && e.contains("this build accepts `cpu`")
                    && e.contains("`--features cuda`"),
                "{e}"
            );
        }
    }

    /// Where no CUDA device has that index (any machine: none has 1000 GPUs; on one without
    /// `libcuda.so` every index) opening is an error, not a panic.
    #[cfg(feature = "cuda")]
    #[test]
    fn a_missing_cuda_device_is_an_error() {
        let e = device_from_name("cuda:999").unwrap_err().to_string();
        assert!(
            e.contains("device `cuda:999`: no CUDA device 999") && e.contains("libcuda.so"),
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

    /// A GPU pool reports what a pass allocates.
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    fn a_pool_reports_its_peak(device: Device) {
        use burn::tensor::{Tensor, TensorData};
        device.memory_cleanup();
        let peak = PeakReserved::start(&device, std::time::Duration::from_millis(1))
            .expect("a GPU backend reports its pool");
        let n = 4 << 20; // 16 MiB of f32
        let x = Tensor::<1>::from_data(TensorData::new(vec![1.0f32; n], [n]), &device);
        let y = (x.clone() * 2.0 + x).sum();
        assert_eq!(
            y.into_data().try_to_vec::<f32>().unwrap()[0],
            3.0 * n as f32
        );
        let bytes = peak.finish();
        assert!(
            bytes >= 16 << 20,
            "peak reserved {bytes} B for a 16 MiB tensor"
        );
    }

    /// On lavapipe without a GPU; fails, rather than skips, where no wgpu adapter opens, like
    /// the golden parity test.
    #[cfg(feature = "wgpu")]
    #[test]
    fn a_wgpu_pool_reports_its_peak() {
        a_pool_reports_its_peak(
            device_from_name("wgpu").expect(
                "a wgpu adapter (lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)",
            ),
        );
    }

    /// Needs an NVIDIA GPU: fails, rather than skips, where no CUDA device opens, like the
    /// golden parity test.
    #[cfg(feature = "cuda")]
    #[test]
    fn a_cuda_pool_reports_its_peak() {
        a_pool_reports_its_peak(device_from_name("cuda").expect("a CUDA device"));
    }
}
