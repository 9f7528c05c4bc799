//! Wall time per phase of the fused block ([`super::fused_block`]) and of a training step
//! ([`crate::train::Trainer::step`]), for the per-op profile of a training step (`OTT3R_PROFILE_BLOCKS=1 cargo bench -p ott3r-nn --bench train_step`).
//!
//! Off unless the variable is set: then each phase costs two clock reads. The phases run one
//! after another (each parallel inside), so their times add up to the blocks' wall time.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::Instant;

/// The timed phases, forward then backward.
#[derive(Clone, Copy, Debug)]
pub enum Phase {
    Norm,
    Qkv,
    QkTransform,
    Attention,
    Proj,
    Mlp,
    Gelu,
    Residual,
    NormBack,
    QkvBack,
    QkTransformBack,
    AttentionBack,
    ProjBack,
    MlpBack,
    GeluBack,
    ResidualBack,
    /// The whole model's forward and the loss (the fwd phases above are inside it).
    StepForward,
    /// autodiff's backward over the graph (the bwd phases above are inside it).
    StepBackward,
    /// Gradients to host vectors.
    StepReadBack,
    /// Norms, clipping and AdamW on the host.
    StepOptimizer,
    /// The updated values back into the model's tensors.
    StepWriteBack,
}

/// Phases.
const COUNT: usize = 21;

const NAMES: [&str; COUNT] = [
    "fwd layer norms",
    "fwd qkv linear",
    "fwd q/k norm + rope",
    "fwd attention core",
    "fwd proj linear",
    "fwd mlp linears",
    "fwd gelu",
    "fwd residual + layerscale",
    "bwd layer norms",
    "bwd qkv linear",
    "bwd q/k norm + rope",
    "bwd attention core",
    "bwd proj linear",
    "bwd mlp linears",
    "bwd gelu",
    "bwd residual + layerscale",
    "step: forward + loss",
    "step: backward",
    "step: gradient read-back",
    "step: norms, clip, AdamW",
    "step: parameter write-back",
];

static NANOS: [AtomicU64; COUNT] = [const { AtomicU64::new(0) }; COUNT];

fn on() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("OTT3R_PROFILE_BLOCKS").is_some_and(|v| v != "0"))
}

/// Run `f`, adding its wall time to `phase` when profiling is on.
#[inline]
pub fn time<R>(phase: Phase, f: impl FnOnce() -> R) -> R {
    if !on() {
        return f();
    }
    let t = Instant::now();
    let r = f();
    NANOS[phase as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    r
}

/// A lap timer's start: `None` when profiling is off (then [`lap`] costs nothing).
#[inline]
pub fn start() -> Option<Instant> {
    on().then(Instant::now)
}

/// Add the time since `since` to `phase`; returns the next lap's start.
#[inline]
pub fn lap(phase: Phase, since: Option<Instant>) -> Option<Instant> {
    let t = since?;
    let now = Instant::now();
    NANOS[phase as usize].fetch_add((now - t).as_nanos() as u64, Ordering::Relaxed);
    Some(now)
}

/// Seconds per phase since the last [`reset`] (all zero when profiling is off).
pub fn report() -> Vec<(&'static str, f64)> {
    NAMES
        .iter()
        .zip(&NANOS)
        .map(|(n, a)| (*n, a.load(Ordering::Relaxed) as f64 * 1e-9))
        .collect()
}

/// Zero every phase.
pub fn reset() {
    NANOS.iter().for_each(|a| a.store(0, Ordering::Relaxed));
}

/// Whether profiling is on.
pub fn enabled() -> bool {
    on()
}
