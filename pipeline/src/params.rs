//! Params whose keys depend on a choice, written flat in the recipe.
//!
//! A recipe says `model: pi3` beside `weights:`, or `edge: depth` beside `rtol:`: one map whose
//! allowed keys depend on one of its values (the *tag*). In the code that is a tagged enum
//! (`ModelSpec::Pi3 { weights, config }`), so a stage cannot hold a combination the recipe may
//! not write. serde's internally tagged enums would read it, but lose the key path of errors
//! and cannot combine with the shared, `deny_unknown_fields` parts of the same map. So a kind
//! with a tag implements [`crate::stage::TypedStage::parse_params`] with a [`ParamMap`]: it
//! takes the tag, then each part of the map as its own typed struct, and refuses what is left,
//! naming the key and, for a key another choice takes, that choice (`` `weights` applies to
//! `model: pi3` ``). [`tagged_schema`] gives the matching JSON Schema: one `oneOf` branch per
//! choice, so an editor offers only the keys the chosen model takes.

use schemars::{JsonSchema, Schema, SchemaGenerator};
use serde::de::DeserializeOwned;
use serde_json::{Map, Value};

/// A param problem found by the kind; the engine adds the recipe position of `param`.
#[derive(Debug, Clone)]
pub struct ParamError {
    /// Path of the offending param (`["optimizer", "lr"]`); empty when it is the whole map.
    pub path: Vec<String>,
    pub msg: String,
}

impl ParamError {
    /// A problem with the param `key` (a top-level one; [`ParamError::at_path`] for nested).
    pub fn at(key: &str, msg: impl Into<String>) -> ParamError {
        ParamError {
            path: vec![key.into()],
            msg: msg.into(),
        }
    }
    /// A problem with the nested param at `path` (`["optimizer", "lr"]`).
    pub fn at_path(path: &[&str], msg: impl Into<String>) -> ParamError {
        ParamError {
            path: path.iter().map(|s| s.to_string()).collect(),
            msg: msg.into(),
        }
    }
    /// A problem with the params as a whole (a combination, not one key).
    pub fn whole(msg: impl Into<String>) -> ParamError {
        ParamError {
            path: Vec::new(),
            msg: msg.into(),
        }
    }
}

/// Deserializes `v` as `T`, with the path of the offending key in the error (what the engine
/// does for every kind's params).
pub fn deserialize<T: DeserializeOwned>(v: Value) -> Result<T, ParamError> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let path = e
            .path()
            .iter()
            .filter_map(|seg| match seg {
                serde_path_to_error::Segment::Map { key } => Some(key.clone()),
                serde_path_to_error::Segment::Seq { index } => Some(index.to_string()),
                _ => None,
            })
            .collect();
        ParamError {
            path,
            msg: e.into_inner().to_string(),
        }
    })
}

/// A `Deserialize` for params read by a `parse` function (a [`ParamMap`] reader), for code that
/// reads them outside the engine (`serde_json::from_value`): the error keeps its key path in the
/// text, as `` `key`: message ``.
pub fn deserialize_with<'de, D, T>(
    d: D,
    parse: impl FnOnce(Value) -> Result<T, ParamError>,
) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
{
    let v = <Value as serde::Deserialize>::deserialize(d)?;
    parse(v).map_err(|e| {
        let at = if e.path.is_empty() {
            String::new()
        } else {
            format!("`{}`: ", e.path.join("."))
        };
        serde::de::Error::custom(format!("{at}{}", e.msg))
    })
}

/// A params map being taken apart (see the module doc).
#[derive(Debug, Clone)]
pub struct ParamMap {
    map: Map<String, Value>,
}

impl ParamMap {
    /// The params, which must be a map (an absent `with:` is an empty one).
    pub fn new(v: Value) -> Result<ParamMap, ParamError> {
        match v {
            Value::Object(map) => Ok(ParamMap { map }),
            Value::Null => Ok(ParamMap { map: Map::new() }),
            other => Err(ParamError::whole(format!(
                "params must be a map of `key: value`, not {other}"
            ))),
        }
    }

    /// Whether `key` is still there.
    pub fn has(&self, key: &str) -> bool {
        self.map.contains_key(key)
    }

    /// The value of `key` as `T`, removed from the map; `None` when absent.
    pub fn take<T: DeserializeOwned>(&mut self, key: &str) -> Result<Option<T>, ParamError> {
        let Some(v) = self.map.remove(key) else {
            return Ok(None);
        };
        deserialize(v).map(Some).map_err(|mut e| {
            e.path.insert(0, key.to_string());
            e
        })
    }

    /// The keys `T` declares (its schema's properties), removed and read together as one `T`:
    /// a struct of the map's shared part, with its own defaults.
    pub fn take_part<T: DeserializeOwned + JsonSchema>(&mut self) -> Result<T, ParamError> {
        let mut part = Map::new();
        for k in property_names::<T>() {
            if let Some(v) = self.map.remove(&k) {
                part.insert(k, v);
            }
        }
        deserialize(Value::Object(part))
    }

    /// Refuses, before anything is read, a key that choice `chosen` does not take (the keys in
    /// `expected`), so a misspelt key is named as such rather than reported as the key it
    /// should have been, missing. `other` and the message as in [`ParamMap::deny_rest`].
    pub fn check_keys(
        &self,
        chosen: &str,
        other: impl Fn(&str) -> Option<String>,
        expected: &[String],
    ) -> Result<(), ParamError> {
        let rest: Map<String, Value> = self
            .map
            .iter()
            .filter(|(k, _)| !expected.contains(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        ParamMap { map: rest }.deny_rest(chosen, other, expected)
    }

    /// Refuses the keys left. `chosen` is the choice made (`model: ground_truth`); `other`
    /// names the choices that take a key, for a key this choice does not take; `expected`
    /// lists what this choice does take.
    pub fn deny_rest(
        self,
        chosen: &str,
        other: impl Fn(&str) -> Option<String>,
        expected: &[String],
    ) -> Result<(), ParamError> {
        let Some(key) = self.map.keys().next() else {
            return Ok(());
        };
        let msg = match other(key) {
            Some(takers) => format!("applies to {takers}, not `{chosen}`"),
            // serde's wording, which the engine turns into "unknown param `k` (expected ...)".
            None => format!(
                "unknown field `{key}`, expected one of {}",
                expected
                    .iter()
                    .map(|k| format!("`{k}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
        Err(ParamError::at(key, msg))
    }
}

/// The top-level keys of `T`'s schema, in order.
pub fn property_names<T: JsonSchema>() -> Vec<String> {
    let s = schemars::SchemaGenerator::default().into_root_schema_for::<T>();
    s.get("properties")
        .and_then(Value::as_object)
        .map(|p| p.keys().cloned().collect())
        .unwrap_or_default()
}

/// One choice of a tagged params map, for [`tagged_schema`].
pub struct Branch {
    /// The tag's value (`pi3`).
    pub tag: &'static str,
    /// One line: what this choice is.
    pub doc: &'static str,
    /// The parts it takes besides the shared ones (each a struct's schema, from
    /// [`part_schema`]).
    pub parts: Vec<Schema>,
}

/// The inline schema of a struct part, its field schemas registered in `generator`.
pub fn part_schema<T: JsonSchema>(generator: &mut SchemaGenerator) -> Schema {
    T::json_schema(generator)
}

/// The JSON Schema of a tagged params map: one `oneOf` branch per choice, each with the tag as
/// a `const`, the shared parts' and its own properties, and no others. The branch of
/// `default_tag` does not require the tag.
pub fn tagged_schema(
    tag: &str,
    default_tag: Option<&str>,
    shared: &[Schema],
    branches: &[Branch],
) -> Schema {
    let mut one_of = Vec::new();
    for b in branches {
        let mut props = Map::new();
        props.insert(
            tag.to_string(),
            serde_json::json!({"const": b.tag, "description": format!("`{}`: {}.", b.tag, b.doc)}),
        );
        let mut required: Vec<Value> = Vec::new();
        if default_tag != Some(b.tag) {
            required.push(Value::String(tag.to_string()));
        }
        for part in shared.iter().chain(&b.parts) {
            let v = part.as_value();
            if let Some(p) = v.get("properties").and_then(Value::as_object) {
                for (k, s) in p {
                    props.insert(k.clone(), s.clone());
                }
            }
            if let Some(r) = v.get("required").and_then(Value::as_array) {
                required.extend(r.iter().cloned());
            }
        }
        let mut branch = serde_json::json!({
            "type": "object",
            "title": format!("{tag}: {}", b.tag),
            "properties": props,
            "additionalProperties": false,
        });
        if !required.is_empty() {
            branch["required"] = Value::Array(required);
        }
        one_of.push(branch);
    }
    let v = serde_json::json!({ "oneOf": one_of });
    Schema::try_from(v).expect("an object is a schema")
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use serde_json::json;

    #[derive(Debug, Deserialize, JsonSchema, PartialEq)]
    #[serde(deny_unknown_fields, default)]
    struct Shared {
        /// How many.
        n: u32,
        name: Option<String>,
    }
    impl Default for Shared {
        fn default() -> Self {
            Shared { n: 3, name: None }
        }
    }

    #[test]
    fn parts_are_taken_with_their_defaults_and_key_paths() {
        let mut m = ParamMap::new(json!({"model": "a", "n": 5, "w": "x"})).unwrap();
        assert_eq!(m.take::<String>("model").unwrap().as_deref(), Some("a"));
        assert_eq!(
            m.take_part::<Shared>().unwrap(),
            Shared { n: 5, name: None }
        );
        let e = m
            .clone()
            .deny_rest("model: a", |k| (k == "w").then(|| "`model: b`".into()), &[])
            .unwrap_err();
        assert_eq!(e.path, ["w"]);
        assert_eq!(e.msg, "applies to `model: b`, not `model: a`");
        let e = m
            .deny_rest("model: a", |_| None, &["n".into(), "name".into()])
            .unwrap_err();
        assert_eq!(e.msg, "unknown field `w`, expected one of `n`, `name`");

        let m = ParamMap::new(json!({"n": 1, "nmae": "x"})).unwrap();
        let e = m
            .check_keys("model: a", |_| None, &["n".into(), "name".into()])
            .unwrap_err();
        assert_eq!(e.path, ["nmae"]);
        assert!(m
            .check_keys("model: a", |_| None, &["n".into(), "nmae".into()])
            .is_ok());

        let mut m = ParamMap::new(json!({"n": "many"})).unwrap();
        let e = m.take_part::<Shared>().unwrap_err();
        assert_eq!(e.path, ["n"]);
        let mut m = ParamMap::new(json!({"inner": {"n": "x"}})).unwrap();
        let e = m.take::<Shared>("inner").unwrap_err();
        assert_eq!(e.path, ["inner", "n"], "{}", e.msg);
        assert!(ParamMap::new(json!([1])).is_err());
        assert!(ParamMap::new(Value::Null)
            .unwrap()
            .deny_rest("x", |_| None, &[])
            .is_ok());
    }

    #[test]
    fn the_schema_has_one_branch_per_choice() {
        let mut g = SchemaGenerator::default();
        let shared = part_schema::<Shared>(&mut g);
        let s = tagged_schema(
            "model",
            Some("a"),
            &[shared],
            &[
                Branch {
                    tag: "a",
                    doc: "first",
                    parts: vec![],
                },
                Branch {
                    tag: "b",
                    doc: "second",
                    parts: vec![],
                },
            ],
        );
        let v = s.as_value();
        let branches = v["oneOf"].as_array().unwrap();
        assert_eq!(branches.len(), 2);
        assert_eq!(branches[0]["properties"]["model"]["const"], "a");
        assert!(branches[0].get("required").is_none());
        assert_eq!(branches[1]["required"], json!(["model"]));
        assert_eq!(branches[1]["additionalProperties"], false);
        assert!(branches[1]["properties"].get("n").is_some());
    }
}
