//! `ott3r kinds KIND`: one kind's reference in the terminal, from the same params schema the
//! recipe JSON Schema is generated from and the kind's static output slots (so it cannot drift
//! from the code): its doc, its input slots, every param with its type, default and meaning,
//! and every output with its columns. [`crate::reference`] renders the same facts as Markdown.

use arrow::datatypes::DataType;
use schemars::generate::SchemaSettings;
use serde_json::Value;

use crate::stage::{Columns, StageKind, TableDoc};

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

/// One param of a kind, as its params schema documents it.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamDoc {
    pub name: String,
    /// A short type (`integer`, `string | null`, `one of "a", "b"`).
    pub ty: String,
    /// The default as compact JSON, when the schema gives one.
    pub default: Option<String>,
    /// Required (no default, must be written).
    pub required: bool,
    /// The doc comment, one entry per non-empty line, trimmed.
    pub doc: Vec<String>,
    /// For params whose keys depend on a choice (a `oneOf` schema: `model: pi3` takes
    /// `weights`): the choices that take this one, as `model: pi3`; empty when every choice
    /// takes it.
    pub applies: Vec<String>,
}

impl ParamDoc {
    /// ` = default`, ` (required)` or nothing, as the reference and `ott3r kinds` write it.
    pub fn default_text(&self) -> String {
        match (&self.default, self.required) {
            (Some(d), _) => format!(" = {d}"),
            (None, true) => " (required)".into(),
            (None, false) => String::new(),
        }
    }
}

/// Every param of kind `k`, in the schema's order. A tagged params schema (`oneOf` branches,
/// see [`crate::params::tagged_schema`]) gives the union of its branches' params, each with
/// the choices that take it.
pub fn params(k: &dyn StageKind) -> Vec<ParamDoc> {
    let mut g = SchemaSettings::draft2020_12().into_generator();
    let schema = k.params_schema(&mut g).to_value();
    let defs: serde_json::Map<String, Value> = g.take_definitions(true).into_iter().collect();
    let params = resolve(&schema, &defs);
    match params.get("oneOf").and_then(Value::as_array) {
        Some(branches) => tagged_params(branches, &defs),
        None => object_params(params, &defs),
    }
}

/// The params of one object schema.
fn object_params(params: &Value, defs: &serde_json::Map<String, Value>) -> Vec<ParamDoc> {
    let required: Vec<&str> = params
        .get("required")
        .and_then(Value::as_array)
        .map(|r| r.iter().filter_map(Value::as_str).collect())
        .unwrap_or_default();
    let Some(props) = params.get("properties").and_then(Value::as_object) else {
        return Vec::new();
    };
    props
        .iter()
        .map(|(name, p)| {
            let p_res = resolve(p, defs);
            let doc = p
                .get("description")
                .or_else(|| p_res.get("description"))
                .and_then(Value::as_str)
                .unwrap_or("");
            ParamDoc {
                name: name.clone(),
                ty: type_text(p, defs, 0),
                default: p
                    .get("default")
                    .or_else(|| p_res.get("default"))
                    .map(compact),
                required: required.contains(&name.as_str()),
                doc: doc_lines(doc),
                applies: Vec::new(),
            }
        })
        .collect()
}

fn doc_lines(doc: &str) -> Vec<String> {
    doc.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect()
}

/// The union of the branches' params: the tag (the property that is a `const` in every branch)
/// first, as `one of` its values, defaulting to the branch that does not require it; then every
/// other param once, with the branches that take it.
fn tagged_params(branches: &[Value], defs: &serde_json::Map<String, Value>) -> Vec<ParamDoc> {
    let per_branch: Vec<Vec<ParamDoc>> = branches
        .iter()
        .map(|b| object_params(resolve(b, defs), defs))
        .collect();
    let const_of = |b: &Value, name: &str| -> Option<String> {
        resolve(b, defs)["properties"][name]
            .get("const")
            .map(compact)
    };
    let tag = per_branch.first().and_then(|ps| {
        ps.iter()
            .find(|p| branches.iter().all(|b| const_of(b, &p.name).is_some()))
            .map(|p| p.name.clone())
    });
    let Some(tag) = tag else {
        return per_branch.into_iter().flatten().collect();
    };
    let values: Vec<String> = branches.iter().filter_map(|b| const_of(b, &tag)).collect();
    let label = |i: usize| format!("{tag}: {}", values[i].trim_matches('"'));
    let default_branch = per_branch
        .iter()
        .position(|ps| ps.iter().any(|p| p.name == tag && !p.required));
    let mut out = vec![ParamDoc {
        name: tag.clone(),
        ty: format!("one of {}", values.join(", ")),
        default: default_branch.map(|i| values[i].clone()),
        required: default_branch.is_none(),
        doc: per_branch
            .iter()
            .flat_map(|ps| ps.iter().filter(|p| p.name == tag))
            .flat_map(|p| p.doc.clone())
            .collect(),
        applies: Vec::new(),
    }];
    let mut relabelled: Vec<String> = Vec::new();
    for (i, ps) in per_branch.iter().enumerate() {
        for p in ps.iter().filter(|p| p.name != tag) {
            match out.iter_mut().find(|o| o.name == p.name) {
                // One key, two meanings (`config`: pi3's model JSON, a checkpoint's JSON):
                // each meaning after the choice it holds under.
                Some(o) if o.doc != p.doc && !p.doc.is_empty() => {
                    if !relabelled.contains(&o.name) {
                        let first = format!("`{}`: {}", o.applies[0], o.doc.join(" "));
                        o.doc = vec![first];
                        relabelled.push(o.name.clone());
                    }
                    o.doc.push(format!("`{}`: {}", label(i), p.doc.join(" ")));
                    o.applies.push(label(i));
                }
                Some(o) => o.applies.push(label(i)),
                None => {
                    let mut p = p.clone();
                    p.applies = vec![label(i)];
                    out.push(p);
                }
            }
        }
    }
    for p in out.iter_mut().skip(1) {
        if p.applies.len() == branches.len() {
            p.applies.clear();
        }
    }
    out
}

/// The Arrow type as the tables' docs write it: `Utf8`, `List<UInt32>`,
/// `FixedSizeList<Float64, 12>`.
pub fn type_name(t: &DataType) -> String {
    match t {
        DataType::List(f) => format!("List<{}>", type_name(f.data_type())),
        DataType::LargeList(f) => format!("LargeList<{}>", type_name(f.data_type())),
        DataType::FixedSizeList(f, n) => {
            format!("FixedSizeList<{}, {n}>", type_name(f.data_type()))
        }
        other => other.to_string(),
    }
}

/// Consecutive columns of one type and nullability that share a meaning entry, shown as one
/// row (`fx`, `fy`, `cx`, `cy`), as the hand-written tables grouped them.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnRow {
    pub names: Vec<String>,
    pub ty: String,
    pub nullable: bool,
    /// Empty when the doc lacks one ([`TableDoc::problems`] reports it).
    pub meaning: &'static str,
}

/// The rows of `t`'s columns table, in schema order.
pub fn column_rows(t: &TableDoc) -> Vec<ColumnRow> {
    let schema = (t.schema)();
    let mut rows: Vec<(Option<usize>, ColumnRow)> = Vec::new();
    for f in schema.fields() {
        let m = t.meaning(f.name());
        let row = ColumnRow {
            names: vec![f.name().clone()],
            ty: type_name(f.data_type()),
            nullable: f.is_nullable(),
            meaning: m.map(|m| m.1).unwrap_or(""),
        };
        let entry = m.map(|m| m.0);
        match rows.last_mut() {
            Some((e, last))
                if entry.is_some()
                    && *e == entry
                    && last.ty == row.ty
                    && last.nullable == row.nullable =>
            {
                last.names.push(f.name().clone())
            }
            _ => rows.push((entry, row)),
        }
    }
    rows.into_iter().map(|(_, r)| r).collect()
}

/// Terminal lines of a columns table, indented by `indent`.
fn columns_text(t: &TableDoc, indent: &str, out: &mut String) {
    for r in column_rows(t) {
        let null = if r.nullable { ", nullable" } else { "" };
        out.push_str(&format!(
            "{indent}{} ({}{null}): {}\n",
            r.names.join(", "),
            r.ty,
            r.meaning
        ));
    }
    if let Some(n) = t.notes {
        out.push_str(&format!("{indent}(more in {n})\n"));
    }
}

/// The reference text of one kind.
pub fn describe(k: &dyn StageKind) -> String {
    let mut out = format!("{} (version {})\n\n{}\n", k.kind(), k.version(), k.doc());
    let inputs = k.inputs();
    if !inputs.is_empty() {
        out.push_str("\ninputs:\n");
        for s in inputs {
            let req = if s.required { "required" } else { "optional" };
            out.push_str(&format!("  {} ({req}): {}\n", s.name, s.doc));
        }
    }
    let params = params(k);
    if params.is_empty() {
        out.push_str("\nparams: none\n");
    } else {
        out.push_str("\nparams (`with:`):\n");
        for p in &params {
            out.push_str(&format!("  {}: {}{}\n", p.name, p.ty, p.default_text()));
            if !p.applies.is_empty() {
                out.push_str(&format!("      (with {})\n", p.applies.join(" or ")));
            }
            for line in &p.doc {
                out.push_str(&format!("      {line}\n"));
            }
        }
    }
    out.push_str("\noutputs (the first is the default):\n");
    for o in k.outputs() {
        out.push_str(&format!("  {}: {}\n", o.name, o.doc));
        match &o.columns {
            Columns::Fixed(t) => columns_text(t, "      ", &mut out),
            Columns::Open(t, more) => {
                columns_text(t, "      ", &mut out);
                out.push_str(&format!("      and: {more}\n"));
            }
            Columns::Varies(text, cases) => {
                out.push_str(&format!("      columns: {text}\n"));
                for (when, t) in cases.iter() {
                    out.push_str(&format!("      {when}:\n"));
                    columns_text(t, "        ", &mut out);
                }
            }
        }
    }
    out
}
