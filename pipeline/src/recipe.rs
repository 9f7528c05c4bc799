//! Recipes: the YAML file a user writes per domain, parsed into typed structs.
//!
//! ```yaml
//! name: demo
//! workdir: ../work/demo          # local folder (relative to this file), file:// or s3://
//! seed: 7                        # optional; passed to stages that use randomness
//! stages:
//!   samples:
//!     kind: sample               # a registered stage kind
//!     inputs:                    # slot -> `stage`, `stage.output` or a path
//!       manifest: ingest.manifest
//!     with:                      # the kind's typed params
//!       views: 20
//! ```
//! This module checks the shape of the file; kinds, params and inputs are checked against the
//! registry by [`crate::plan`]. Every error names the file, the line and column, and the key.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use indexmap::IndexMap;
use serde::Deserialize;
use serde_json::Value;
use serde_saphyr::Spanned;

use crate::error::{Error, Pos, RecipeError, RecipeErrors, Result};

/// Where an input slot reads from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InputSource {
    /// Another stage's dataset; `output: None` means its default (first) output.
    Stage {
        stage: String,
        output: Option<String>,
    },
    /// An external file or folder, resolved against the recipe's folder. Its content is
    /// part of the consuming stage's fingerprint.
    Path { written: String, resolved: PathBuf },
}

#[derive(Debug, Clone)]
pub struct InputDecl {
    pub slot: String,
    /// The text as written in the recipe.
    pub raw: String,
    pub source: InputSource,
    pub pos: Option<Pos>,
}

/// One stage as the recipe declares it (before its kind validates the params).
#[derive(Debug, Clone)]
pub struct StageDecl {
    pub name: String,
    pub kind: String,
    pub inputs: IndexMap<String, InputDecl>,
    /// The `with:` map, after `--set` overrides.
    pub params: serde_json::Map<String, Value>,
    pub pos: Option<Pos>,
    pub kind_pos: Option<Pos>,
    pub with_pos: Option<Pos>,
    /// Position of each top-level param key written in the file.
    pub param_pos: HashMap<String, Pos>,
    /// Top-level params set or changed by `--set` (their errors point at `--set`).
    pub overridden: std::collections::BTreeSet<String>,
}

#[derive(Debug, Clone)]
pub struct Recipe {
    /// The recipe file as the user named it; used in messages.
    pub file: String,
    /// Absolute folder of the recipe; relative paths in it resolve against this.
    pub dir: PathBuf,
    pub name: String,
    /// Absolute local path or object-store URL.
    pub workdir: String,
    pub seed: Option<u64>,
    pub stages: IndexMap<String, StageDecl>,
}

// ---- raw serde shapes (spans kept for messages) ----

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRecipe {
    name: Spanned<String>,
    workdir: Spanned<String>,
    #[serde(default)]
    seed: Option<Spanned<u64>>,
    #[serde(default)]
    #[allow(dead_code)]
    description: Option<String>,
    stages: Spanned<Option<IndexMap<Spanned<String>, Spanned<RawStage>>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStage {
    kind: Spanned<String>,
    #[serde(default)]
    inputs: Option<IndexMap<Spanned<String>, Spanned<String>>>,
    #[serde(default, rename = "with")]
    with: Option<Spanned<Option<IndexMap<Spanned<String>, Value>>>>,
    #[serde(default)]
    #[allow(dead_code)]
    description: Option<String>,
}

fn pos_of<T>(s: &Spanned<T>) -> Option<Pos> {
    let l = s.referenced;
    if l.line() == 0 {
        None
    } else {
        Some(Pos {
            line: l.line(),
            col: l.column(),
        })
    }
}

/// Turns a serde-saphyr error into ours: same position, message without its own location
/// suffix, and with serde's "field" said as the recipe's vocabulary.
fn yaml_error(file: &str, e: &serde_saphyr::Error) -> RecipeError {
    let pos = e.location().filter(|l| l.line() > 0).map(|l| Pos {
        line: l.line(),
        col: l.column(),
    });
    let full = e.to_string();
    let mut msg = full.lines().next().unwrap_or("").trim().to_string();
    // serde-saphyr says "error: line L column C: ..."; we print the position first instead.
    if let Some(rest) = msg.strip_prefix("error: ") {
        msg = rest.to_string();
    }
    if msg.starts_with("line ") {
        if let Some(i) = msg.find(": ") {
            msg = msg[i + 2..].to_string();
        }
    }
    if let Some(i) = msg.find(" at line ") {
        msg.truncate(i);
    }
    // The recipe's vocabulary: keys, not serde's fields.
    if let Some(rest) = msg.strip_prefix("duplicate mapping key: ") {
        let key = rest
            .split(", set DuplicateKeyPolicy")
            .next()
            .unwrap_or(rest);
        msg = format!("duplicate key `{key}` (each stage, input and param may appear once)");
    } else if let Some(rest) = msg.strip_prefix("unknown field ") {
        msg = match rest.split_once(", expected ") {
            Some((k, exp)) => format!("unknown key {k} (expected {exp})"),
            None => format!("unknown key {rest}"),
        };
    } else if let Some(rest) = msg.strip_prefix("missing field ") {
        msg = format!("missing key {rest}");
    }
    RecipeError {
        file: file.to_string(),
        pos,
        msg,
    }
}

/// The declaration of stage `name` (at `pos`) from its raw form; problems with its inputs go
/// to `errors` (the declaration keeps the inputs that are fine).
fn stage_decl(
    name: String,
    pos: Option<Pos>,
    st: RawStage,
    names: &[String],
    dir: &Path,
    file: &str,
    errors: &mut Vec<RecipeError>,
) -> StageDecl {
    let inputs = input_decls(
        &name,
        st.inputs.unwrap_or_default(),
        names,
        dir,
        file,
        errors,
    );
    let (with_pos, with_map) = match st.with {
        Some(w) => (pos_of(&w), w.value.unwrap_or_default()),
        None => (None, IndexMap::new()),
    };
    let mut params = serde_json::Map::new();
    let mut param_pos = HashMap::new();
    for (k, v) in with_map {
        if let Some(p) = pos_of(&k) {
            param_pos.insert(k.value.clone(), p);
        }
        params.insert(k.value, v);
    }
    StageDecl {
        name,
        kind: st.kind.value.clone(),
        kind_pos: pos_of(&st.kind),
        inputs,
        params,
        pos,
        with_pos,
        param_pos,
        overridden: Default::default(),
    }
}

/// The inputs of stage `name`, each classified as a stage's output or a path.
fn input_decls(
    name: &str,
    raw: IndexMap<Spanned<String>, Spanned<String>>,
    names: &[String],
    dir: &Path,
    file: &str,
    errors: &mut Vec<RecipeError>,
) -> IndexMap<String, InputDecl> {
    let err = |pos: Option<Pos>, msg: String| RecipeError {
        file: file.to_string(),
        pos,
        msg,
    };
    let mut inputs = IndexMap::new();
    for (slot, v) in raw {
        let ipos = pos_of(&v);
        match classify_input(&v.value, names, dir) {
            Ok(source) => {
                if let InputSource::Stage { stage, .. } = &source {
                    if stage == name {
                        errors.push(err(
                            ipos,
                            format!(
                                "stage `{name}`: input `{}` reads the stage itself",
                                slot.value
                            ),
                        ));
                    }
                }
                inputs.insert(
                    slot.value.clone(),
                    InputDecl {
                        slot: slot.value.clone(),
                        raw: v.value.clone(),
                        source,
                        pos: ipos,
                    },
                );
            }
            Err(m) => errors.push(err(
                ipos,
                format!("stage `{name}`: input `{}`: {m}", slot.value),
            )),
        }
    }
    inputs
}

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

impl Recipe {
    /// Reads and parses a recipe file, then applies `--set` overrides.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Recipe> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::recipe(&file, None, format!("cannot read recipe: {e}")))?;
        let dir = std::fs::canonicalize(path)
            .ok()
            .and_then(|p| p.parent().map(Path::to_path_buf))
            .unwrap_or_else(|| PathBuf::from("."));
        let mut r = Recipe::parse(&text, &file, &dir)?;
        r.apply_overrides(overrides)?;
        Ok(r)
    }

    /// Parses recipe text; `file` names it in messages and `dir` anchors relative paths.
    pub fn parse(text: &str, file: &str, dir: &Path) -> Result<Recipe> {
        let raw: RawRecipe = serde_saphyr::from_str(text)
            .map_err(|e| Error::Recipe(RecipeErrors(vec![yaml_error(file, &e)])))?;
        let mut errors = Vec::new();
        let err = |pos: Option<Pos>, msg: String| RecipeError {
            file: file.to_string(),
            pos,
            msg,
        };

        let workdir = resolve_workdir(&raw.workdir.value, dir);
        let stages_pos = pos_of(&raw.stages);
        let raw_stages = raw.stages.value.unwrap_or_default();
        if raw_stages.is_empty() {
            errors.push(err(
                stages_pos,
                "`stages` is empty: a recipe needs at least one stage".into(),
            ));
        }
        let names: Vec<String> = raw_stages.keys().map(|k| k.value.clone()).collect();
        let mut stages: IndexMap<String, StageDecl> = IndexMap::new();
        for (key, st) in raw_stages {
            let name = key.value.clone();
            let pos = pos_of(&key);
            if !valid_name(&name) {
                errors.push(err(
                    pos,
                    format!("stage name `{name}`: use letters, digits, `_` and `-` only (`.` separates a stage from its output)"),
                ));
                continue;
            }
            if stages.contains_key(&name) {
                errors.push(err(pos, format!("duplicate stage `{name}`")));
                continue;
            }
            let decl = stage_decl(name.clone(), pos, st.value, &names, dir, file, &mut errors);
            stages.insert(name, decl);
        }
        if !valid_name(&raw.name.value) {
            errors.push(err(
                pos_of(&raw.name),
                format!(
                    "recipe name `{}`: use letters, digits, `_` and `-` only",
                    raw.name.value
                ),
            ));
        }
        if !errors.is_empty() {
            return Err(Error::Recipe(RecipeErrors(errors)));
        }
        Ok(Recipe {
            file: file.to_string(),
            dir: dir.to_path_buf(),
            name: raw.name.value,
            workdir,
            seed: raw.seed.map(|s| s.value),
            stages,
        })
    }

    /// Applies `--set` overrides: `stage.param=value` (dots go deeper into nested params),
    /// or `workdir=...` / `seed=...` for the recipe itself. Values are YAML scalars or flow
    /// collections (`0.2`, `abc`, `[1, 2]`).
    pub fn apply_overrides(&mut self, overrides: &[String]) -> Result<()> {
        let mut errors = Vec::new();
        for o in overrides {
            let err = |msg: String| RecipeError {
                file: "--set".into(),
                pos: None,
                msg: format!("`{o}`: {msg}"),
            };
            let Some((key, value)) = o.split_once('=') else {
                errors.push(err("expected `stage.param=value`".into()));
                continue;
            };
            let key = key.trim();
            let value: Value = if value.trim().is_empty() {
                Value::Null
            } else {
                match serde_saphyr::from_str::<Value>(value) {
                    Ok(v) => v,
                    Err(e) => {
                        errors.push(err(format!(
                            "value is not YAML: {}",
                            yaml_error("--set", &e).msg
                        )));
                        continue;
                    }
                }
            };
            match key {
                "workdir" => {
                    match value.as_str() {
                        Some(s) => {
                            self.workdir =
                                resolve_workdir(s, &std::env::current_dir().unwrap_or_default())
                        }
                        None => errors.push(err("workdir must be a string".into())),
                    }
                    continue;
                }
                "seed" => {
                    match value.as_u64() {
                        Some(s) => self.seed = Some(s),
                        None => errors.push(err("seed must be a non-negative integer".into())),
                    }
                    continue;
                }
                _ => {}
            }
            let mut path = key.split('.');
            let stage = path.next().unwrap_or_default();
            let rest: Vec<&str> = path.collect();
            let Some(decl) = self.stages.get_mut(stage) else {
                let known: Vec<_> = self.stages.keys().map(|k| format!("`{k}`")).collect();
                errors.push(err(format!(
                    "unknown stage `{stage}` (stages: {})",
                    known.join(", ")
                )));
                continue;
            };
            if rest.is_empty() || rest.iter().any(|s| s.is_empty()) {
                errors.push(err("expected `stage.param=value`".into()));
                continue;
            }
            decl.overridden.insert(rest[0].to_string());
            let mut map = &mut decl.params;
            for (i, seg) in rest.iter().enumerate() {
                if i + 1 == rest.len() {
                    map.insert(seg.to_string(), value.clone());
                } else {
                    let entry = map
                        .entry(seg.to_string())
                        .or_insert_with(|| Value::Object(Default::default()));
                    if !entry.is_object() {
                        *entry = Value::Object(Default::default());
                    }
                    map = entry.as_object_mut().expect("just made an object");
                }
            }
        }
        if errors.is_empty() {
            Ok(())
        } else {
            Err(Error::Recipe(RecipeErrors(errors)))
        }
    }
}

fn resolve_workdir(w: &str, dir: &Path) -> String {
    if w.contains("://") {
        return w.to_string();
    }
    let p = Path::new(w);
    let joined = if p.is_absolute() {
        p.to_path_buf()
    } else {
        dir.join(p)
    };
    lexical_clean(&joined).display().to_string()
}

/// `a/b/../c/./d` -> `a/c/d`, without touching the filesystem (the folder may not exist yet).
fn lexical_clean(p: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in p.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                if !out.pop() {
                    out.push("..");
                }
            }
            other => out.push(other.as_os_str()),
        }
    }
    out
}

/// Why a stage input names nothing this recipe can read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
enum InputError {
    #[error("empty input")]
    Empty,
    #[error(
        "`{0}`: URL inputs are not supported; copy the file next to the recipe or into a stage"
    )]
    Url(String),
    /// Not a stage and not a file; `stages` lists the recipe's stages.
    #[error("`{input}` is neither a stage of this recipe ({}) nor an existing path (write `./{input}` for a file)", stages.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", "))]
    Unknown { input: String, stages: Vec<String> },
}

/// `stage`, `stage.output` (when `stage` is in the recipe) or a path (anything with `/`, or
/// a file that exists next to the recipe). `./name` forces a path.
fn classify_input(
    v: &str,
    stages: &[String],
    dir: &Path,
) -> std::result::Result<InputSource, InputError> {
    if v.is_empty() {
        return Err(InputError::Empty);
    }
    if v.contains("://") {
        return Err(InputError::Url(v.to_string()));
    }
    let (head, rest) = match v.split_once('.') {
        Some((h, r)) => (h, Some(r)),
        None => (v, None),
    };
    if !v.contains('/') && stages.iter().any(|s| s == head) {
        return Ok(InputSource::Stage {
            stage: head.to_string(),
            output: rest.map(str::to_string),
        });
    }
    let resolved = if Path::new(v).is_absolute() {
        PathBuf::from(v)
    } else {
        dir.join(v.trim_start_matches("./"))
    };
    if v.contains('/') || resolved.exists() {
        return Ok(InputSource::Path {
            written: v.to_string(),
            resolved,
        });
    }
    Err(InputError::Unknown {
        input: v.to_string(),
        stages: stages.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(t: &str) -> Result<Recipe> {
        Recipe::parse(t, "r.yaml", Path::new("/tmp"))
    }

    #[test]
    fn parses_stages_inputs_and_params_with_positions() {
        let r = parse(
            "name: demo\nworkdir: work\nseed: 3\nstages:\n  a:\n    kind: command\n    with:\n      argv: [echo]\n  b:\n    kind: command\n    inputs:\n      x: a.out\n      y: ./data/file.csv\n",
        )
        .unwrap();
        assert_eq!(r.name, "demo");
        assert_eq!(r.workdir, "/tmp/work");
        assert_eq!(r.seed, Some(3));
        let a = &r.stages["a"];
        assert_eq!(a.kind, "command");
        assert_eq!(a.params["argv"], serde_json::json!(["echo"]));
        assert_eq!(a.param_pos["argv"], Pos { line: 8, col: 7 });
        let b = &r.stages["b"];
        assert_eq!(
            b.inputs["x"].source,
            InputSource::Stage {
                stage: "a".into(),
                output: Some("out".into())
            }
        );
        assert!(matches!(b.inputs["y"].source, InputSource::Path { .. }));
        assert_eq!(b.inputs["x"].pos, Some(Pos { line: 12, col: 10 }));
    }

    #[test]
    fn overrides_set_nested_params_and_report_unknown_stages() {
        let mut r =
            parse("name: d\nworkdir: w\nstages:\n  a:\n    kind: command\n    with: {n: 1}\n")
                .unwrap();
        r.apply_overrides(&["a.n=0.2".into(), "a.deep.x=abc".into(), "seed=9".into()])
            .unwrap();
        assert_eq!(r.stages["a"].params["n"], serde_json::json!(0.2));
        assert_eq!(
            r.stages["a"].params["deep"],
            serde_json::json!({"x": "abc"})
        );
        assert_eq!(r.seed, Some(9));
        let e = r
            .apply_overrides(&["zz.n=1".into()])
            .unwrap_err()
            .to_string();
        assert_eq!(e, "--set: `zz.n=1`: unknown stage `zz` (stages: `a`)");
    }

    #[test]
    fn unknown_input_reference_is_named() {
        let e =
            parse("name: d\nworkdir: w\nstages:\n  a:\n    kind: command\n    inputs: {x: nope}\n")
                .unwrap_err();
        assert_eq!(
            e.to_string(),
            "r.yaml:6:17: stage `a`: input `x`: `nope` is neither a stage of this recipe (`a`) nor an existing path (write `./nope` for a file)"
        );
    }
}
