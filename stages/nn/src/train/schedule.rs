//! Learning-rate schedule: linear warmup, then cosine decay to a floor.

use super::TrainConfig;

/// Learning rate of the optimizer step that follows `step` completed steps (0-based).
///
/// With peak `lr`, floor `min_lr`, `W = warmup_steps`, `T = total_steps`:
/// - warmup, `step < W`: `lr · (step + 1) / W` — a linear ramp from `lr / W` at the first step
///   to `lr` at step `W − 1` (the ramp starts above 0 so that no step is a no-op);
/// - cosine, `W ≤ step`: with `p = clamp((step − W) / max(T − W, 1), 0, 1)`,
///   `min_lr + (lr − min_lr) · ½ · (1 + cos(π · p))`, i.e. `lr` at `step = W` and `min_lr` from
///   `step = T` on (steps past `T` stay at the floor).
pub fn lr_at(cfg: &TrainConfig, step: usize) -> f64 {
    let w = cfg.warmup_steps;
    if step < w {
        return cfg.lr * (step + 1) as f64 / w as f64;
    }
    let span = cfg.total_steps.saturating_sub(w).max(1) as f64;
    let p = ((step - w) as f64 / span).clamp(0.0, 1.0);
    cfg.min_lr + (cfg.lr - cfg.min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}
