//! What the engine tells its callers: each stage's state (`status`) and what a run did with
//! each stage (`run --json`). The serialized shapes are a public interface: scripts read them.

use std::collections::BTreeMap;

use serde::{Serialize, Serializer};

use crate::stale::StaleReason;

/// The state of one stage relative to the recipe.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum State {
    Fresh,
    Stale {
        reasons: Vec<StaleReason>,
    },
    Partial {
        done: usize,
        of: usize,
    },
    /// Not committed, but the stage holds resumable state of its own (`train` checkpoints).
    Resumes {
        note: String,
    },
    Missing,
    /// An upstream stage is not fresh; this one is decided after it runs.
    Pending {
        upstream: String,
    },
}

impl State {
    pub fn label(&self) -> &'static str {
        match self {
            State::Fresh => "fresh",
            State::Stale { .. } => "stale",
            State::Partial { .. } | State::Resumes { .. } => "partial",
            State::Missing => "missing",
            State::Pending { .. } => "pending",
        }
    }
    pub fn detail(&self) -> String {
        match self {
            State::Fresh => String::new(),
            State::Stale { reasons } => {
                let texts: Vec<String> = reasons.iter().map(|r| r.to_string()).collect();
                texts.join("; ")
            }
            State::Partial { done, of } => format!("{done} of {of} parts recorded"),
            State::Resumes { note } => note.clone(),
            State::Missing => "never run".into(),
            State::Pending { upstream } => format!("upstream `{upstream}` is not fresh"),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageStatus {
    pub stage: String,
    pub kind: String,
    #[serde(flatten)]
    pub state: State,
    /// Rows per output of the commit, when one exists.
    pub rows: BTreeMap<String, u64>,
    pub parts: usize,
    /// Content hash per output of the commit (equal hashes = identical datasets).
    pub content: BTreeMap<String, String>,
    pub fingerprint: Option<String>,
    /// Shard runs holding a live lock on the workdir (shown for partial or missing stages).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards_running: Option<usize>,
}

/// What happened to one stage in a run.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum Action {
    /// Ran (or would run, in a dry run) because of `reason`: `parts_run` computed,
    /// `parts_reused` taken from earlier parts with the same key.
    Ran {
        reason: RunReason,
        parts_run: usize,
        #[serde(default)]
        parts_reused: usize,
        parts: usize,
        seconds: f64,
    },
    Fresh,
    /// Not selected by `--only` / `--from`.
    NotSelected,
    /// Sharded run: this shard's parts are done; the commit waits for an unsharded run.
    ShardDone {
        parts_run: usize,
        committed: usize,
        parts: usize,
    },
    /// Could not run: an input is not committed.
    Waiting {
        on: String,
    },
}

impl Action {
    /// What a dry run reports for a stage it would run: nothing computed yet.
    pub(super) fn would_run(reason: RunReason) -> Action {
        Action::Ran {
            reason,
            parts_run: 0,
            parts_reused: 0,
            parts: 0,
            seconds: 0.0,
        }
    }
}

/// Why a run ran a stage (or would, in a dry run).
#[derive(Debug, Clone, PartialEq)]
pub enum RunReason {
    /// The stage is not fresh (stale, partial, missing): its state says why.
    NotFresh(State),
    /// `--force` on a fresh stage.
    Forced,
    /// A dry run: an upstream stage would run first, so this one would be decided after it.
    UpstreamReruns { upstream: String },
}

impl std::fmt::Display for RunReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunReason::NotFresh(s) => write!(f, "{}: {}", s.label(), s.detail()),
            RunReason::Forced => f.write_str("forced"),
            RunReason::UpstreamReruns { upstream } => {
                write!(f, "upstream `{upstream}` reruns first")
            }
        }
    }
}

/// As its text: `run --json` has always carried the reason as a string.
impl Serialize for RunReason {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StageReport {
    pub stage: String,
    #[serde(flatten)]
    pub action: Action,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub dry_run: bool,
    pub stages: Vec<StageReport>,
    pub seconds: f64,
}

impl RunReport {
    pub fn ran(&self) -> Vec<&str> {
        self.stages
            .iter()
            .filter(|s| matches!(s.action, Action::Ran { .. } | Action::ShardDone { .. }))
            .map(|s| s.stage.as_str())
            .collect()
    }

    fn count(&self, f: impl Fn(&Action) -> bool) -> usize {
        self.stages.iter().filter(|s| f(&s.action)).count()
    }

    /// The run's last line on stderr: what ran, what was fresh.
    pub(super) fn log_summary(&self) {
        let ran = self.ran().len();
        let fresh = self.count(|a| matches!(a, Action::Fresh));
        if self.dry_run {
            if ran == 0 {
                eprintln!("nothing would run: all selected stages are fresh");
            }
        } else if ran == 0 {
            tracing::info!(
                "nothing to do: {fresh} stages fresh ({:.3} s)",
                self.seconds
            );
        } else {
            let sharded = self.count(|a| matches!(a, Action::ShardDone { .. }));
            let note = if sharded > 0 {
                format!(" ({sharded} sharded: not committed yet)")
            } else {
                String::new()
            };
            tracing::info!(
                "done: {ran} stages ran{note}, {fresh} fresh ({:.2} s)",
                self.seconds
            );
        }
    }
}
