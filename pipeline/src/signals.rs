//! SIGTERM while a run holds the workdir: stop taking parts, leave cleanly, exit requeue-able.
//!
//! Schedulers end a job with SIGTERM and, some seconds later (SLURM's `KillWait`, 30 s by
//! default; Kubernetes' `terminationGracePeriodSeconds`), SIGKILL. The handler only records
//! the signal; the executor looks between parts ([`stop_requested`]) and returns
//! [`crate::error::Error::Interrupted`], so the part in flight is finished and recorded and
//! the lock released on the way out. If the part in flight takes longer than the grace
//! ([`grace`], `OTT3R_TERM_GRACE` seconds, default 20) or a second SIGTERM arrives, the lock's
//! heartbeat thread abandons it: it releases the locks and exits at once ([`EXIT_REQUEUE`]),
//! and the unrecorded part is redone by whoever runs next.
//!
//! The handler is installed only while a lock is held ([`crate::lock::Lock`]): a `query` or
//! `status` keeps the default action and dies at once, as any command-line tool does.

use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

/// The exit status after SIGTERM: EX_TEMPFAIL, "try again later". SLURM requeues a job that
/// exits with it when `RequeueExit=75` is in slurm.conf (`deploy/slurm/local-cluster.sh`).
pub const EXIT_REQUEUE: u8 = 75;

/// SIGTERMs received so far.
static TERMS: AtomicU32 = AtomicU32::new(0);
/// Wall time (ms since the epoch) of the first SIGTERM; 0 before.
static FIRST_TERM_MS: AtomicU64 = AtomicU64::new(0);
/// Locks held: the handler stays installed while this is above 0.
static HOLDERS: AtomicU32 = AtomicU32::new(0);

extern "C" fn on_term(_sig: libc::c_int) {
    // Only atomics here: nothing else is async-signal-safe.
    if TERMS.fetch_add(1, Ordering::SeqCst) == 0 {
        FIRST_TERM_MS.store(now_ms(), Ordering::SeqCst);
    }
}

fn now_ms() -> u64 {
    // clock_gettime is async-signal-safe; SystemTime::now is a thin wrapper over it.
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(1)
}

/// Installs the SIGTERM handler (first holder) for as long as a lock is held.
pub(crate) fn hold() {
    if HOLDERS.fetch_add(1, Ordering::SeqCst) == 0 {
        // SAFETY: `on_term` only touches atomics.
        unsafe {
            libc::signal(
                libc::SIGTERM,
                on_term as extern "C" fn(libc::c_int) as libc::sighandler_t,
            );
        }
    }
}

/// Restores the default action when the last lock is released.
pub(crate) fn release() {
    if HOLDERS.fetch_sub(1, Ordering::SeqCst) == 1 {
        // SAFETY: restoring the default disposition.
        unsafe {
            libc::signal(libc::SIGTERM, libc::SIG_DFL);
        }
    }
}

/// True once SIGTERM arrived: take no further part.
pub fn stop_requested() -> bool {
    TERMS.load(Ordering::SeqCst) > 0
}

/// True when the run should not wait for the part in flight: a second SIGTERM, or the grace
/// since the first one is over.
pub(crate) fn abandon_now() -> bool {
    let n = TERMS.load(Ordering::SeqCst);
    if n == 0 {
        return false;
    }
    if n > 1 {
        return true;
    }
    let since = now_ms().saturating_sub(FIRST_TERM_MS.load(Ordering::SeqCst));
    Duration::from_millis(since) >= grace()
}

/// How long the part in flight may run on after SIGTERM (`OTT3R_TERM_GRACE`, seconds).
pub fn grace() -> Duration {
    std::env::var("OTT3R_TERM_GRACE")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map(Duration::from_secs_f64)
        .unwrap_or(Duration::from_secs(20))
}
