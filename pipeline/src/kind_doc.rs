//! `ott3r kinds KIND`: one kind's reference in the terminal, from the same params schema the
//! recipe JSON Schema is generated from (so it cannot drift from the code): its doc, its input
//! slots, and every param with its type, default and meaning.

use schemars::generate::SchemaSettings;
use serde_json::Value;

use crate::stage::StageKind;

/// `#/$defs/Name` resolved against `defs`, any other schema as it is.
fn resolve<'a>(v: &'a Value, defs: &'a serde_json::Map<String, Value>) -> &'a Value {
    v.get("$ref")
        .and_then(Value::as_str)
        .and_then(|r| r.strip_prefix("#/$defs/"))
        .and_then(|name| defs.get(name))
        .unwrap_or(v)
}

/// A short type for a param: `integer`, `string | null`, `one of a, b, c`, `array of number`.
fn type_text(v: &Value, defs: &serde_json::Map<String, Value>, depth: usize) -> String {
    if depth > 4 {
        return "value".into();
    }
    let v = resolve(v, defs);
    if let Some(e) = v.get("enum").and_then(Value::as_array) {
        let items: Vec<String> = e.iter().map(compact).collect();
        return format!("one of {}", items.join(", "));
    }
    if let Some(c) = v.get("const") {
        return compact(c);
    }
    for key in ["anyOf", "oneOf"] {
        if let Some(alts) = v.get(key).and_then(Value::as_array) {
            let items: Vec<String> = alts.iter().map(|a| type_text(a, defs, depth + 1)).collect();
            return items.join(" | ");
        }
    }
    let base = match v.get("type") {
        Some(Value::String(t)) => t.clone(),
        Some(Value::Array(ts)) => ts
            .iter()
            .filter_map(Value::as_str)
            .collect::<Vec<_>>()
            .join(" | "),
        _ => "value".into(),
    };
    match v.get("items") {
        Some(items) if base.contains("array") => base.replace(
            "array",
            &format!("array of {}", type_text(items, defs, depth + 1)),
        ),
        _ => base,
    }
}

fn compact(v: &Value) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// The reference text of one kind.
pub fn describe(k: &dyn StageKind) -> String {
    let mut g = SchemaSettings::draft2020_12().into_generator();
    let schema = k.params_schema(&mut g).to_value();
    let defs: serde_json::Map<String, Value> = g.take_definitions(true).into_iter().collect();
    let params = resolve(&schema, &defs);
    let mut out = format!("{} (version {})\n\n{}\n", k.kind(), k.version(), k.doc());
    let inputs = k.inputs();
    if !inputs.is_empty() {
        out.push_str("\ninputs:\n");
        for s in inputs {
            let req = if s.required { "required" } else { "optional" };
            out.push_str(&format!("  {} ({req}): {}\n", s.name, s.doc));
        }
    }
    let required: Vec<&str> = params
        .get("required")
        .and_then(Value::as_array)
        .map(|r| r.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    let props = params.get("properties").and_then(Value::as_object);
    match props {
        Some(props) if !props.is_empty() => {
            out.push_str("\nparams (`with:`):\n");
            for (name, p) in props {
                let p_res = resolve(p, &defs);
                let ty = type_text(p, &defs, 0);
                let default = p
                    .get("default")
                    .or_else(|| p_res.get("default"))
                    .map(|d| format!(" = {}", compact(d)))
                    .unwrap_or_else(|| {
                        if required.contains(&name.as_str()) {
                            " (required)".into()
                        } else {
                            String::new()
                        }
                    });
                out.push_str(&format!("  {name}: {ty}{default}\n"));
                let doc = p
                    .get("description")
                    .or_else(|| p_res.get("description"))
                    .and_then(Value::as_str)
                    .unwrap_or("");
                for line in doc.lines().filter(|l| !l.trim().is_empty()) {
                    out.push_str(&format!("      {}\n", line.trim()));
                }
            }
        }
        _ => out.push_str("\nparams: none\n"),
    }
    out
}
