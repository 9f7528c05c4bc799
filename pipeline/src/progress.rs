//! Progress bars (indicatif, on stderr) and logs (tracing, on stderr) that do not garble
//! each other. Stdout is for data only.

use std::io::{IsTerminal, Write};
use std::sync::OnceLock;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

static BARS: OnceLock<MultiProgress> = OnceLock::new();

/// Where bars go. Hidden when disabled or when stderr is not a terminal.
#[derive(Clone)]
pub struct Progress {
    mp: Option<MultiProgress>,
}

impl Progress {
    pub fn new(enabled: bool) -> Progress {
        if enabled && std::io::stderr().is_terminal() {
            let mp =
                BARS.get_or_init(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr()));
            Progress {
                mp: Some(mp.clone()),
            }
        } else {
            Progress { mp: None }
        }
    }
    pub fn hidden() -> Progress {
        Progress { mp: None }
    }
    /// A bar with rate and ETA: `prefix [=====>    ] 12/40 parts 3.1 parts/s ETA 9s`.
    pub fn bar(&self, prefix: &str, len: u64, unit: &str) -> ProgressBar {
        let Some(mp) = &self.mp else {
            return ProgressBar::hidden();
        };
        let style = ProgressStyle::with_template(&format!(
            "{{prefix}}[{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
        let pb = mp.add(
            ProgressBar::new(len)
                .with_style(style)
                .with_prefix(prefix.to_string()),
        );
        pb.enable_steady_tick(std::time::Duration::from_millis(200));
        pb
    }
}

/// A stderr writer for tracing that lifts the bars out of the way while it writes.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match BARS.get() {
            Some(mp) => mp.suspend(|| std::io::stderr().write_all(buf))?,
            None => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Installs the log subscriber: `-q` warnings only, default info, `-v` debug, `-vv` trace;
/// `RUST_LOG` overrides.
pub fn init_logging(quiet: bool, verbose: u8) {
    let level = match (quiet, verbose) {
        (true, _) => "warn",
        (false, 0) => "info",
        (false, 1) => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(format!("{level},polars=warn")));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .without_time()
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(|| LogWriter)
        .try_init();
}
