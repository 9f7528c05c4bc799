//! Fingerprints: a stable hash of everything that decides a stage's output, plus the record
//! of its parts so `status` can say *why* a stage is stale (cargo's fingerprint idea).
//!
//! fingerprint = blake3(canonical JSON of the components). Canonical JSON sorts object keys
//! and uses serde_json's shortest round-trip float formatting. Never mtimes, never the git
//! revision, never absolute paths: moving a checkout does not rerun anything.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;

use crate::stale::{Change, Dependency, StaleReason};

/// What a consuming stage records of one input.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputComponent {
    /// `stage.output`, or the path as written in the recipe.
    pub from: String,
    /// The upstream stage's fingerprint, or the content hash of the file / folder.
    pub content: String,
}

/// Everything a stage's output depends on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Components {
    pub kind: String,
    pub version: u32,
    /// Resolved params: the typed params serialized back, so defaults are explicit.
    pub params: Value,
    pub inputs: BTreeMap<String, InputComponent>,
    /// External files the params name (weights, CSVs, scripts): label -> content.
    pub files: BTreeMap<String, InputComponent>,
    /// The recipe seed, only for kinds that use randomness.
    pub seed: Option<u64>,
    /// Kind-specific extras (e.g. values of environment variables a `command` names).
    pub extra: Value,
    /// For stages that declare part inputs: the hash of all part keys in order, so a changed
    /// file that one part reads makes the stage stale (older commits have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parts: Option<String>,
}

impl Components {
    pub fn fingerprint(&self) -> String {
        // `from` fields are for messages: the same content under a new name is the same input.
        let inputs: BTreeMap<_, _> = self
            .inputs
            .iter()
            .map(|(k, v)| (k.clone(), v.content.clone()))
            .collect();
        let files: BTreeMap<_, _> = self
            .files
            .iter()
            .map(|(k, v)| (k.clone(), v.content.clone()))
            .collect();
        let mut v = serde_json::json!({
            "kind": self.kind, "version": self.version, "params": self.params,
            "inputs": inputs, "files": files, "seed": self.seed, "extra": self.extra,
        });
        if let Some(p) = &self.parts {
            v["parts"] = Value::String(p.clone());
        }
        hash_str(&canonical_json(&v))
    }

    /// The key of one part of a stage that declares part inputs: kind, VERSION, params (less
    /// `plan_only`), external files, seed, extras and the part's own input digest. The stage's
    /// whole inputs are left out: that is what lets a part be reused when other parts' inputs
    /// change.
    pub fn part_key(&self, plan_only: &[&str], digest: &str) -> String {
        let mut params = self.params.clone();
        if let Value::Object(m) = &mut params {
            for k in plan_only {
                m.remove(*k);
            }
        }
        let files: BTreeMap<_, _> = self
            .files
            .iter()
            .map(|(k, v)| (k.clone(), v.content.clone()))
            .collect();
        let v = serde_json::json!({
            "kind": self.kind, "version": self.version, "params": params, "files": files,
            "seed": self.seed, "extra": self.extra, "part": digest,
        });
        hash_str(&canonical_json(&v))
    }

    /// Why `self` (now) differs from `old` (committed), one reason per changed component.
    pub fn diff(&self, old: &Components) -> Vec<StaleReason> {
        let mut r = Vec::new();
        if self.kind != old.kind {
            r.push(StaleReason::KindChanged {
                old: old.kind.clone(),
                new: self.kind.clone(),
            });
        }
        if self.version != old.version {
            r.push(StaleReason::VersionChanged {
                old: old.version,
                new: self.version,
            });
        }
        diff_params(&old.params, &self.params, &mut r);
        diff_inputs(Dependency::Input, &old.inputs, &self.inputs, &mut r);
        diff_inputs(Dependency::File, &old.files, &self.files, &mut r);
        if self.seed != old.seed {
            r.push(StaleReason::SeedChanged {
                old: old.seed,
                new: self.seed,
            });
        }
        if self.extra != old.extra {
            let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
            flatten("", &old.extra, &mut a);
            flatten("", &self.extra, &mut b);
            let keys: std::collections::BTreeSet<_> = a.keys().chain(b.keys()).cloned().collect();
            for key in keys {
                if a.get(&key) != b.get(&key) {
                    r.push(StaleReason::ExtraChanged { key });
                }
            }
        }
        r
    }
}

/// One reason per param (dotted path) added, changed or removed between `old` and `new`.
fn diff_params(old: &Value, new: &Value, r: &mut Vec<StaleReason>) {
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", old, &mut a);
    flatten("", new, &mut b);
    for (k, v) in &b {
        match a.get(k) {
            None => r.push(StaleReason::ParamAdded {
                key: k.clone(),
                value: v.clone(),
            }),
            Some(o) if !same_value(o, v) => r.push(StaleReason::ParamChanged {
                key: k.clone(),
                old: o.clone(),
                new: v.clone(),
            }),
            _ => {}
        }
    }
    for (k, o) in a {
        if !b.contains_key(&k) {
            r.push(StaleReason::ParamRemoved { key: k, old: o });
        }
    }
}

/// Equal values, where two floats count as equal within 4 units in the last place: a commit's
/// params are read back with serde_json's fast float parser, which can land one ulp off the
/// value that was written (`0.029999999329447746` read as `...743`). Only the explanation uses
/// this; freshness compares fingerprints computed from the typed params, which are exact.
fn same_value(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) if a.is_f64() || b.is_f64() => {
            x == y
                || (x.is_finite()
                    && y.is_finite()
                    && x.signum() == y.signum()
                    && x.to_bits().abs_diff(y.to_bits()) <= 4)
        }
        _ => a == b,
    }
}

/// A hash of what one part reads (rows as canonical fields, file content hashes), for
/// [`crate::stage::Stage::part_inputs`]. The fields are gathered in one buffer and hashed once in [`Digest::finish`]: the same hash
/// as feeding them one by one, without blake3's per-update cost on tiny fields (a teacher's
/// keys add ten fields for each of hundreds of thousands of views).
pub struct Digest(Vec<u8>);

impl Default for Digest {
    fn default() -> Self {
        Digest::new()
    }
}

impl Digest {
    pub fn new() -> Digest {
        Digest(Vec::with_capacity(256))
    }
    /// Adds one labelled field; labels and values are length-prefixed, so no two sequences of
    /// fields hash alike.
    pub fn field(&mut self, label: &str, value: &str) -> &mut Self {
        for s in [label, value] {
            self.0.extend_from_slice(&(s.len() as u64).to_le_bytes());
            self.0.extend_from_slice(s.as_bytes());
        }
        self
    }
    /// Adds one labelled field of raw bytes (numbers as their bits), length-prefixed as
    /// [`Digest::field`].
    pub fn bytes(&mut self, label: &str, value: &[u8]) -> &mut Self {
        for s in [label.as_bytes(), value] {
            self.0.extend_from_slice(&(s.len() as u64).to_le_bytes());
            self.0.extend_from_slice(s);
        }
        self
    }
    pub fn finish(&self) -> String {
        blake3::hash(&self.0).to_hex().to_string()
    }
}

fn diff_inputs(
    dependency: Dependency,
    old: &BTreeMap<String, InputComponent>,
    new: &BTreeMap<String, InputComponent>,
    r: &mut Vec<StaleReason>,
) {
    let mut push = |name: &str, change: Change| {
        r.push(StaleReason::DependencyChanged {
            dependency,
            name: name.to_string(),
            change,
        })
    };
    for (k, v) in new {
        match old.get(k) {
            None => push(k, Change::Added),
            Some(o) if o.from != v.from && o.content != v.content => push(
                k,
                Change::Rewired {
                    from: v.from.clone(),
                    was: o.from.clone(),
                },
            ),
            Some(o) if o.content != v.content => push(k, Change::Changed),
            _ => {}
        }
    }
    for k in old.keys() {
        if !new.contains_key(k) {
            push(k, Change::Removed);
        }
    }
}

fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, Value>) {
    match v {
        Value::Object(m) if !m.is_empty() => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, v, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.clone());
        }
    }
}

/// JSON with object keys sorted at every level, no whitespace.
pub fn canonical_json(v: &Value) -> String {
    fn sort(v: &Value) -> Value {
        match v {
            Value::Object(m) => {
                let sorted: BTreeMap<&String, Value> =
                    m.iter().map(|(k, v)| (k, sort(v))).collect();
                let mut out = serde_json::Map::new();
                for (k, v) in sorted {
                    out.insert(k.clone(), v);
                }
                Value::Object(out)
            }
            Value::Array(a) => Value::Array(a.iter().map(sort).collect()),
            other => other.clone(),
        }
    }
    serde_json::to_string(&sort(v)).expect("JSON values always serialize")
}

pub fn hash_bytes(b: &[u8]) -> String {
    blake3::hash(b).to_hex().to_string()
}

pub fn hash_str(s: &str) -> String {
    hash_bytes(s.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn comps(params: Value) -> Components {
        Components {
            kind: "k".into(),
            version: 2,
            params,
            inputs: BTreeMap::from([(
                "samples".into(),
                InputComponent {
                    from: "s".into(),
                    content: "aa".into(),
                },
            )]),
            files: BTreeMap::new(),
            seed: None,
            extra: Value::Null,
            parts: None,
        }
    }

    fn texts(r: &[StaleReason]) -> Vec<String> {
        r.iter().map(|r| r.to_string()).collect()
    }

    #[test]
    fn canonical_json_ignores_key_order() {
        let a = json!({"b": 1, "a": {"y": [1, 2], "x": 0.1}});
        let b: Value = serde_json::from_str(r#"{"a": {"x": 0.1, "y": [1, 2]}, "b": 1}"#).unwrap();
        assert_eq!(canonical_json(&a), canonical_json(&b));
        assert_eq!(canonical_json(&a), r#"{"a":{"x":0.1,"y":[1,2]},"b":1}"#);
    }

    #[test]
    fn fingerprint_changes_with_each_component_and_diff_names_it() {
        let a = comps(json!({"conf_threshold": 0.1, "nested": {"k": 1}}));
        let mut b = a.clone();
        assert_eq!(a.fingerprint(), b.fingerprint());
        b.params = json!({"conf_threshold": 0.2, "nested": {"k": 1}});
        assert_ne!(a.fingerprint(), b.fingerprint());
        assert_eq!(
            texts(&b.diff(&a)),
            vec!["param `conf_threshold` changed 0.1 -> 0.2".to_string()]
        );
        let mut c = a.clone();
        c.version = 3;
        c.inputs.get_mut("samples").unwrap().content = "bb".into();
        assert_eq!(
            texts(&c.diff(&a)),
            vec![
                "version 2 -> 3".to_string(),
                "input `samples` changed".to_string()
            ]
        );
        // Renaming where an input comes from without changing its content is not a change.
        let mut d = a.clone();
        d.inputs.get_mut("samples").unwrap().from = "other".into();
        assert_eq!(d.fingerprint(), a.fingerprint());
    }
}
