//! Why a stage is stale, typed (cargo's `DirtyReason`): `status` prints each reason's
//! [`Display`](std::fmt::Display) text, `status --json` carries the same text, and code that
//! needs to know *which* component changed matches on the variant instead of parsing it.
//!
//! The text of every variant is an interface: users read it, scripts grep it, tests assert
//! it. Change a wording only where it gets clearly better.

use std::fmt;

use serde::{Serialize, Serializer};
use serde_json::Value;

/// One reason a committed stage no longer matches the recipe.
#[derive(Debug, Clone, PartialEq)]
pub enum StaleReason {
    /// The stage's kind changed (`kind: ` in the recipe).
    KindChanged { old: String, new: String },
    /// The kind's `VERSION` was bumped: its output means something else now.
    VersionChanged { old: u32, new: u32 },
    /// A param (dotted path for nested ones) was added, with its value.
    ParamAdded { key: String, value: Value },
    /// A param's value changed.
    ParamChanged { key: String, old: Value, new: Value },
    /// A param was removed; it had value `old`.
    ParamRemoved { key: String, old: Value },
    /// An input slot or an external file the params name changed.
    DependencyChanged {
        dependency: Dependency,
        /// The input slot, or the param that names the file.
        name: String,
        change: Change,
    },
    /// The recipe seed changed (kinds that draw random numbers).
    SeedChanged { old: Option<u64>, new: Option<u64> },
    /// A kind-specific extra (an environment variable a `command` names) changed.
    ExtraChanged { key: String },
    /// A file of the commit is gone, truncated or changed since it was committed.
    CommittedFile { key: String, problem: FileProblem },
    /// Nothing in the components changed, but some part reads other rows or file contents.
    PartInputsChanged,
    /// How the new part plan of a stage that declares part inputs meets its commit: how many
    /// parts keep their key, and the labels of the new ones.
    Parts { reused: usize, new: Vec<String> },
    /// The stage could not plan its parts; the run reports the error from the stage itself.
    Unplannable { error: String },
    /// The fingerprint differs and no component says why (an older commit's format).
    FingerprintChanged,
    /// The stage holds resumable state of its own (`train` checkpoints), as it words it.
    Resumes { note: String },
}

/// Which kind of dependency changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dependency {
    /// An input slot (a stage's output, or a path in the recipe).
    Input,
    /// A file the params name (weights, a CSV, a script).
    File,
}

/// How a dependency changed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    Added,
    Removed,
    /// Same source, other content.
    Changed,
    /// Another source (`from`, where it was `was`) with other content.
    Rewired {
        from: String,
        was: String,
    },
}

/// What is wrong with a committed file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FileProblem {
    Missing,
    /// Its size is `bytes`, the commit says `committed`.
    Resized {
        bytes: u64,
        committed: u64,
    },
    /// Its content no longer hashes to the committed hash.
    Corrupt,
}

impl fmt::Display for Dependency {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Dependency::Input => "input",
            Dependency::File => "file",
        })
    }
}

impl fmt::Display for StaleReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use StaleReason::*;
        match self {
            KindChanged { old, new } => write!(f, "kind `{old}` -> `{new}`"),
            VersionChanged { old, new } => write!(f, "version {old} -> {new}"),
            ParamAdded { key, value } => write!(f, "param `{key}` added ({})", short(value)),
            ParamChanged { key, old, new } => {
                write!(f, "param `{key}` changed {} -> {}", short(old), short(new))
            }
            ParamRemoved { key, old } => write!(f, "param `{key}` removed (was {})", short(old)),
            DependencyChanged {
                dependency,
                name,
                change,
            } => match change {
                Change::Added => write!(f, "{dependency} `{name}` added"),
                Change::Removed => write!(f, "{dependency} `{name}` removed"),
                Change::Changed => write!(f, "{dependency} `{name}` changed"),
                Change::Rewired { from, was } => {
                    write!(f, "{dependency} `{name}` now reads `{from}` (was `{was}`)")
                }
            },
            SeedChanged { old, new } => write!(f, "seed {} -> {}", opt(*old), opt(*new)),
            ExtraChanged { key } => write!(f, "`{key}` changed"),
            CommittedFile { key, problem } => match problem {
                FileProblem::Missing => write!(f, "`{key}` is missing"),
                FileProblem::Resized { bytes, committed } => write!(
                    f,
                    "`{key}` is {bytes} bytes, committed {committed} (truncated or replaced)"
                ),
                FileProblem::Corrupt => {
                    write!(f, "`{key}`: content hash mismatch (corrupted or modified)")
                }
            },
            PartInputsChanged => {
                f.write_str("what its parts read changed (input rows or file contents)")
            }
            Parts { reused, new } => {
                let plural = if *reused == 1 { "" } else { "s" };
                write!(f, "{reused} part{plural} reused, {} new", new.len())?;
                if !new.is_empty() {
                    let shown: Vec<&str> = new.iter().take(3).map(String::as_str).collect();
                    write!(f, ": {}", shown.join(", "))?;
                    if new.len() > 3 {
                        write!(f, " and {} more", new.len() - 3)?;
                    }
                }
                Ok(())
            }
            Unplannable { error } => write!(f, "cannot plan its parts: {error}"),
            FingerprintChanged => f.write_str("fingerprint changed"),
            Resumes { note } => f.write_str(note),
        }
    }
}

/// As its text: `status --json` has always carried reasons as strings.
impl Serialize for StaleReason {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

fn opt(s: Option<u64>) -> String {
    s.map(|v| v.to_string()).unwrap_or_else(|| "none".into())
}

/// A value as a reason shows it: JSON, cut to 40 characters.
fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 40 {
        format!("{}...", s.chars().take(37).collect::<String>())
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn each_reason_reads_as_status_prints_it() {
        let cases: Vec<(StaleReason, &str)> = vec![
            (
                StaleReason::ParamChanged {
                    key: "scale".into(),
                    old: json!(1.0),
                    new: json!(2.0),
                },
                "param `scale` changed 1.0 -> 2.0",
            ),
            (
                StaleReason::ParamAdded {
                    key: "a.b".into(),
                    value: json!("x".repeat(50)),
                },
                "param `a.b` added (\"xxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxxx...)",
            ),
            (
                StaleReason::DependencyChanged {
                    dependency: Dependency::Input,
                    name: "rows".into(),
                    change: Change::Rewired {
                        from: "b.rows".into(),
                        was: "a.rows".into(),
                    },
                },
                "input `rows` now reads `b.rows` (was `a.rows`)",
            ),
            (
                StaleReason::SeedChanged {
                    old: Some(5),
                    new: None,
                },
                "seed 5 -> none",
            ),
            (
                StaleReason::CommittedFile {
                    key: "g/rows/part-00001.parquet".into(),
                    problem: FileProblem::Resized {
                        bytes: 10,
                        committed: 12,
                    },
                },
                "`g/rows/part-00001.parquet` is 10 bytes, committed 12 (truncated or replaced)",
            ),
            (
                StaleReason::Parts {
                    reused: 1,
                    new: (0..5).map(|i| format!("part {i}")).collect(),
                },
                "1 part reused, 5 new: part 0, part 1, part 2 and 2 more",
            ),
        ];
        for (r, text) in cases {
            assert_eq!(r.to_string(), text);
            assert_eq!(serde_json::to_value(&r).unwrap(), json!(text));
        }
    }
}
