//! Checks a recipe against the registry and orders its stages: kinds exist, params type-check,
//! inputs name known slots and outputs, the graph has no cycle. All problems are reported in
//! one go, each with its file:line:column.

use std::collections::{BTreeSet, HashMap};

use indexmap::IndexMap;

use crate::error::{Error, Pos, RecipeError, RecipeErrors, Result};
use crate::recipe::{InputDecl, InputSource, Recipe, StageDecl};
use crate::stage::{OutputDecl, ParamError, Registry, Stage, StageKind};

/// Where a configured stage's input comes from, with the output name resolved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Wire {
    Stage {
        stage: String,
        output: String,
    },
    Path {
        written: String,
        resolved: std::path::PathBuf,
    },
}

impl Wire {
    pub fn describe(&self) -> String {
        match self {
            Wire::Stage { stage, output } => format!("{stage}.{output}"),
            Wire::Path { written, .. } => written.clone(),
        }
    }
}

pub struct PlannedStage<'r> {
    pub name: String,
    pub decl: StageDecl,
    pub kind: &'r dyn StageKind,
    pub stage: Box<dyn Stage>,
    pub params: serde_json::Value,
    pub outputs: Vec<OutputDecl>,
    pub inputs: IndexMap<String, Wire>,
}

impl PlannedStage<'_> {
    /// Stages this one reads from.
    pub fn upstream(&self) -> BTreeSet<String> {
        self.inputs
            .values()
            .filter_map(|w| match w {
                Wire::Stage { stage, .. } => Some(stage.clone()),
                _ => None,
            })
            .collect()
    }
}

/// A validated recipe: stages in topological order (recipe order where the graph allows).
pub struct Plan<'r> {
    pub recipe: Recipe,
    pub stages: Vec<PlannedStage<'r>>,
}

impl<'r> Plan<'r> {
    pub fn index(&self, name: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == name)
    }
    pub fn get(&self, name: &str) -> Option<&PlannedStage<'r>> {
        self.stages.iter().find(|s| s.name == name)
    }
    /// `names` and everything downstream of them.
    pub fn downstream_of(&self, names: &BTreeSet<String>) -> BTreeSet<String> {
        let mut out = names.clone();
        for s in &self.stages {
            if s.upstream().iter().any(|u| out.contains(u)) {
                out.insert(s.name.clone());
            }
        }
        out
    }
}

fn param_error(decl: &StageDecl, kind: &dyn StageKind, file: &str, e: ParamError) -> RecipeError {
    if let Some(top) = e.path.first().filter(|k| decl.overridden.contains(*k)) {
        // The offending value came from the command line, not the file.
        let mut r = param_error_in_file(decl, kind, file, e.clone());
        r.file = "--set".into();
        r.pos = None;
        r.msg = format!(
            "{} (`{}.{top}` was set on the command line)",
            r.msg, decl.name
        );
        return r;
    }
    param_error_in_file(decl, kind, file, e)
}

fn param_error_in_file(
    decl: &StageDecl,
    kind: &dyn StageKind,
    file: &str,
    e: ParamError,
) -> RecipeError {
    let stage = &decl.name;
    let top_pos = |k: &str| decl.param_pos.get(k).copied();
    let fallback = decl.with_pos.or(decl.pos);
    let msg = e.msg.trim().to_string();
    let dotted = e.path.join(".");
    if let Some(rest) = msg.strip_prefix("unknown field `") {
        let field = rest.split('`').next().unwrap_or_default().to_string();
        let expected = rest
            .split_once(", expected ")
            .map(|(_, x)| format!(" (expected {x})"))
            .unwrap_or_else(|| {
                if rest.contains("there are no fields") {
                    format!(" (kind `{}` takes no params)", kind.kind())
                } else {
                    String::new()
                }
            });
        // Path may or may not include the unknown key itself, depending on the deserializer.
        let mut path = e.path.clone();
        if path.last() != Some(&field) {
            path.push(field.clone());
        }
        let pos = if path.len() == 1 {
            top_pos(&field)
        } else {
            top_pos(&path[0])
        };
        return RecipeError {
            file: file.into(),
            pos: pos.or(fallback),
            msg: format!(
                "stage `{stage}`: unknown param `{}`{expected}",
                path.join(".")
            ),
        };
    }
    if let Some(rest) = msg.strip_prefix("missing field `") {
        let field = rest.split('`').next().unwrap_or_default();
        let full = if dotted.is_empty() {
            field.to_string()
        } else {
            format!("{dotted}.{field}")
        };
        let pos = e.path.first().and_then(|k| top_pos(k)).or(fallback);
        return RecipeError {
            file: file.into(),
            pos,
            msg: format!("stage `{stage}`: missing param `{full}`"),
        };
    }
    let pos = e.path.first().and_then(|k| top_pos(k)).or(fallback);
    let msg = if dotted.is_empty() {
        format!("stage `{stage}`: {msg}")
    } else {
        format!("stage `{stage}`: param `{dotted}`: {msg}")
    };
    RecipeError {
        file: file.into(),
        pos,
        msg,
    }
}

/// Validates `recipe` against `registry`.
pub fn plan<'r>(recipe: Recipe, registry: &'r Registry) -> Result<Plan<'r>> {
    let file = recipe.file.clone();
    let mut errors: Vec<RecipeError> = Vec::new();
    let err = |pos: Option<Pos>, msg: String| RecipeError {
        file: file.clone(),
        pos,
        msg,
    };
    let mut configured: IndexMap<String, PlannedStage<'r>> = IndexMap::new();

    for (name, decl) in &recipe.stages {
        let Some(kind) = registry.get(&decl.kind) else {
            let known: Vec<_> = registry.names().iter().map(|k| format!("`{k}`")).collect();
            errors.push(err(
                decl.kind_pos.or(decl.pos),
                format!(
                    "stage `{name}`: unknown kind `{}` (known kinds: {})",
                    decl.kind,
                    known.join(", ")
                ),
            ));
            continue;
        };
        let mut ok = true;
        for (slot, input) in &decl.inputs {
            if !kind
                .inputs()
                .iter()
                .any(|s| s.name == slot || s.name == "*")
            {
                let takes: Vec<_> = kind
                    .inputs()
                    .iter()
                    .map(|s| format!("`{}`", s.name))
                    .collect();
                let takes = if takes.is_empty() {
                    "no inputs".to_string()
                } else {
                    takes.join(", ")
                };
                errors.push(err(
                    input.pos,
                    format!(
                        "stage `{name}`: unknown input `{slot}` (kind `{}` takes {takes})",
                        kind.kind()
                    ),
                ));
                ok = false;
            }
        }
        for slot in kind.inputs().iter().filter(|s| s.required) {
            if !decl.inputs.contains_key(slot.name) {
                errors.push(err(
                    decl.pos,
                    format!(
                        "stage `{name}`: missing input `{}` ({})",
                        slot.name, slot.doc
                    ),
                ));
                ok = false;
            }
        }
        match kind.configure(serde_json::Value::Object(decl.params.clone())) {
            Ok((stage, params)) if ok => {
                let outputs = stage.outputs();
                configured.insert(
                    name.clone(),
                    PlannedStage {
                        name: name.clone(),
                        decl: decl.clone(),
                        kind,
                        stage,
                        params,
                        outputs,
                        inputs: IndexMap::new(),
                    },
                );
            }
            Ok(_) => {}
            Err(e) => errors.push(param_error(decl, kind, &file, e)),
        }
    }

    // Wire inputs now that every stage's outputs are known.
    let outputs_of: HashMap<String, Vec<String>> = configured
        .iter()
        .map(|(n, s)| {
            (
                n.clone(),
                s.outputs.iter().map(|o| o.name.clone()).collect(),
            )
        })
        .collect();
    for (name, st) in configured.iter_mut() {
        for (slot, InputDecl { source, pos, .. }) in &st.decl.inputs {
            let wire = match source {
                InputSource::Path { written, resolved } => {
                    if !resolved.exists() {
                        errors.push(err(
                            *pos,
                            format!("stage `{name}`: input `{slot}`: `{written}` does not exist (looked for `{}`)", resolved.display()),
                        ));
                        continue;
                    }
                    Wire::Path {
                        written: written.clone(),
                        resolved: resolved.clone(),
                    }
                }
                InputSource::Stage { stage, output } => {
                    let Some(outs) = outputs_of.get(stage) else {
                        continue; // the upstream stage itself failed to configure: already reported
                    };
                    let out = match output {
                        None => match outs.first() {
                            Some(o) => o.clone(),
                            None => {
                                errors.push(err(*pos, format!("stage `{name}`: input `{slot}`: stage `{stage}` has no outputs")));
                                continue;
                            }
                        },
                        Some(o) if outs.contains(o) => o.clone(),
                        Some(o) => {
                            let list: Vec<_> = outs.iter().map(|x| format!("`{x}`")).collect();
                            errors.push(err(
                                *pos,
                                format!("stage `{name}`: input `{slot}`: stage `{stage}` has no output `{o}` (outputs: {})", list.join(", ")),
                            ));
                            continue;
                        }
                    };
                    Wire::Stage {
                        stage: stage.clone(),
                        output: out,
                    }
                }
            };
            st.inputs.insert(slot.clone(), wire);
        }
    }

    if let Some(cycle) = find_cycle(&recipe) {
        let first = recipe.stages.get(&cycle[0]).and_then(|d| d.pos);
        errors.push(err(
            first,
            format!(
                "the stages form a cycle: {}",
                cycle
                    .iter()
                    .map(|s| format!("`{s}`"))
                    .collect::<Vec<_>>()
                    .join(" -> ")
            ),
        ));
    }
    if !errors.is_empty() {
        errors.sort_by_key(|e| e.pos.map(|p| (p.line, p.col)).unwrap_or((u64::MAX, 0)));
        return Err(Error::Recipe(RecipeErrors(errors)));
    }

    // Kahn's algorithm, always taking the earliest ready stage in recipe order.
    let names: Vec<String> = configured.keys().cloned().collect();
    let mut done: BTreeSet<String> = BTreeSet::new();
    let mut order = Vec::new();
    while order.len() < names.len() {
        let next = names
            .iter()
            .find(|n| {
                !done.contains(*n) && configured[*n].upstream().iter().all(|u| done.contains(u))
            })
            .expect("acyclic graph always has a ready stage")
            .clone();
        done.insert(next.clone());
        order.push(next);
    }
    let mut stages = Vec::new();
    for n in order {
        stages.push(configured.swap_remove(&n).expect("stage present"));
    }
    Ok(Plan { recipe, stages })
}

/// A cycle in the declared graph, as `a -> b -> a`, if any.
fn find_cycle(recipe: &Recipe) -> Option<Vec<String>> {
    let deps = |n: &str| -> Vec<String> {
        recipe.stages[n]
            .inputs
            .values()
            .filter_map(|i| match &i.source {
                InputSource::Stage { stage, .. } if recipe.stages.contains_key(stage) => {
                    Some(stage.clone())
                }
                _ => None,
            })
            .collect()
    };
    // 0 = unvisited, 1 = on stack, 2 = done
    let mut state: HashMap<String, u8> = HashMap::new();
    fn dfs(
        n: &str,
        deps: &dyn Fn(&str) -> Vec<String>,
        state: &mut HashMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for d in deps(n) {
            match state.get(&d).copied().unwrap_or(0) {
                1 => {
                    let start = stack.iter().position(|s| *s == d).unwrap_or(0);
                    // Report in data-flow order: producer first.
                    let mut cyc: Vec<String> = stack[start..].iter().rev().cloned().collect();
                    cyc.push(cyc[0].clone());
                    return Some(cyc);
                }
                0 => {
                    if let Some(c) = dfs(&d, deps, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    for n in recipe.stages.keys() {
        if state.get(n).copied().unwrap_or(0) == 0 {
            let mut stack = Vec::new();
            if let Some(c) = dfs(n, &deps, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}
