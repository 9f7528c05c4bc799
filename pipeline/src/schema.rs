//! `schemas/recipe.schema.json`: JSON Schema of recipes, generated from the recipe types and
//! every registered kind's params type, so editors validate recipes and complete params.

use std::collections::BTreeMap;

use schemars::{JsonSchema, Schema};
use serde_json::{json, Value};

use crate::stage::Registry;

/// An ott3r recipe: the stages of one domain's pipeline, executed as a DAG.
#[allow(dead_code)]
#[derive(JsonSchema)]
#[schemars(deny_unknown_fields)]
struct RecipeDoc {
    /// Recipe name (letters, digits, `_`, `-`).
    name: String,
    /// Where datasets go: a folder (relative to the recipe file), `file:///abs/path` or an
    /// object-store URL such as `s3://bucket/prefix`.
    workdir: String,
    /// Seed for stages that draw random numbers (part of their fingerprint).
    seed: Option<u64>,
    /// Free text.
    description: Option<String>,
    /// Stage name -> stage. Names: letters, digits, `_`, `-`.
    stages: BTreeMap<String, StageDoc>,
}

/// A stage: a kind, its inputs and its params.
#[allow(dead_code)]
#[derive(JsonSchema)]
#[schemars(deny_unknown_fields)]
struct StageDoc {
    /// The registered kind (see `ott3r kinds`).
    kind: String,
    /// Slot -> `stage`, `stage.output`, or a path relative to the recipe (`./file` forces a path).
    inputs: Option<BTreeMap<String, String>>,
    /// The kind's params.
    with: Option<BTreeMap<String, Value>>,
    /// Free text.
    description: Option<String>,
}

/// The schema for the kinds in `registry`.
pub fn recipe_schema(registry: &Registry) -> Value {
    let mut generator = schemars::generate::SchemaSettings::draft2020_12().into_generator();
    let root: Schema = generator.root_schema_for::<RecipeDoc>();
    let mut root = root.to_value();
    let mut variants = Vec::new();
    for k in registry.kinds() {
        let params = k.params_schema(&mut generator).to_value();
        let mut input_props = serde_json::Map::new();
        let mut any_slot = false;
        for s in k.inputs() {
            if s.name == "*" {
                any_slot = true;
                continue;
            }
            input_props.insert(
                s.name.to_string(),
                json!({"type": "string", "description": s.doc}),
            );
        }
        let required: Vec<&str> = k
            .inputs()
            .iter()
            .filter(|s| s.required)
            .map(|s| s.name)
            .collect();
        let mut inputs = json!({"type": "object", "properties": input_props});
        if !any_slot {
            inputs["additionalProperties"] = json!(false);
        } else {
            inputs["additionalProperties"] = json!({"type": "string"});
        }
        if !required.is_empty() {
            inputs["required"] = json!(required);
        }
        variants.push(json!({
            "if": {"properties": {"kind": {"const": k.kind()}}, "required": ["kind"]},
            "then": {
                "description": format!("{} (version {})", k.doc(), k.version()),
                "properties": {"inputs": inputs, "with": params},
                "required": if required.is_empty() { json!(["kind"]) } else { json!(["kind", "inputs"]) },
            }
        }));
    }
    let kinds: Vec<&str> = registry.names();
    let defs: serde_json::Map<String, Value> =
        generator.take_definitions(true).into_iter().collect();
    let obj = root.as_object_mut().expect("root schema is an object");
    let stage_def = obj
        .get_mut("$defs")
        .and_then(|d| d.get_mut("StageDoc"))
        .expect("StageDoc definition");
    stage_def["properties"]["kind"]["enum"] = json!(kinds);
    stage_def["allOf"] = Value::Array(variants);
    // `with` is described by the kind's params schema; the generic map stays as a fallback.
    let all_defs = obj
        .get_mut("$defs")
        .and_then(Value::as_object_mut)
        .expect("$defs");
    for (k, v) in defs {
        all_defs.entry(k).or_insert(v);
    }
    obj.insert("title".into(), json!("ott3r recipe"));
    root
}

/// The schema as the committed file holds it (pretty JSON, trailing newline).
pub fn recipe_schema_text(registry: &Registry) -> String {
    let mut s = serde_json::to_string_pretty(&recipe_schema(registry)).expect("schema serializes");
    s.push('\n');
    s
}
