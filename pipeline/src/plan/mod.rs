//! Checks a recipe against the registry and orders its stages: kinds exist, params type-check,
//! inputs name known slots and outputs, the graph has no cycle. All problems are reported in
//! one go, each with its file:line:column.

use std::collections::{BTreeSet, HashMap};

use indexmap::IndexMap;

use crate::error::{Error, Pos, RecipeError, RecipeErrors, Result};
use crate::recipe::{InputDecl, InputSource, Recipe, StageDecl};
use crate::stage::{OutputDecl, Registry, Stage, StageKind};

mod param_error;
use param_error::param_error;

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

/// Validates `recipe` against `registry`.
pub fn plan<'r>(recipe: Recipe, registry: &'r Registry) -> Result<Plan<'r>> {
    let mut errors = Errors {
        file: recipe.file.clone(),
        list: Vec::new(),
    };
    let mut configured: IndexMap<String, PlannedStage<'r>> = IndexMap::new();
    for (name, decl) in &recipe.stages {
        if let Some(st) = configure(name, decl, registry, &mut errors) {
            configured.insert(name.clone(), st);
        }
    }
    wire_inputs(&mut configured, &mut errors);
    if let Some(cycle) = find_cycle(&recipe) {
        let first = recipe.stages.get(&cycle[0]).and_then(|d| d.pos);
        let shown: Vec<String> = cycle.iter().map(|s| format!("`{s}`")).collect();
        errors.push(
            first,
            format!("the stages form a cycle: {}", shown.join(" -> ")),
        );
    }
    if !errors.list.is_empty() {
        let mut list = errors.list;
        list.sort_by_key(|e| e.pos.map(|p| (p.line, p.col)).unwrap_or((u64::MAX, 0)));
        return Err(Error::Recipe(RecipeErrors(list)));
    }
    let stages = topological(configured);
    Ok(Plan { recipe, stages })
}

/// The problems found so far, all in one recipe file.
struct Errors {
    file: String,
    list: Vec<RecipeError>,
}

impl Errors {
    fn push(&mut self, pos: Option<Pos>, msg: String) {
        self.list.push(RecipeError {
            file: self.file.clone(),
            pos,
            msg,
        });
    }
}

/// The stage `name` configured from its declaration; `None` (with the problems in `errors`)
/// when its kind, inputs or params are wrong. Its inputs are wired later, once every stage's
/// outputs are known.
fn configure<'r>(
    name: &str,
    decl: &StageDecl,
    registry: &'r Registry,
    errors: &mut Errors,
) -> Option<PlannedStage<'r>> {
    let Some(kind) = registry.get(&decl.kind) else {
        let known: Vec<_> = registry.names().iter().map(|k| format!("`{k}`")).collect();
        errors.push(
            decl.kind_pos.or(decl.pos),
            format!(
                "stage `{name}`: unknown kind `{}` (known kinds: {})",
                decl.kind,
                known.join(", ")
            ),
        );
        return None;
    };
    let slots_ok = check_slots(name, decl, kind, errors);
    match kind.configure(serde_json::Value::Object(decl.params.clone())) {
        Ok((stage, params)) if slots_ok => {
            let outputs = stage.outputs();
            Some(PlannedStage {
                name: name.to_string(),
                decl: decl.clone(),
                kind,
                stage,
                params,
                outputs,
                inputs: IndexMap::new(),
            })
        }
        Ok(_) => None,
        Err(e) => {
            errors.list.push(param_error(decl, kind, &errors.file, e));
            None
        }
    }
}

/// Whether every input `decl` names is a slot of `kind` and every required slot is named.
fn check_slots(name: &str, decl: &StageDecl, kind: &dyn StageKind, errors: &mut Errors) -> bool {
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
            errors.push(
                input.pos,
                format!(
                    "stage `{name}`: unknown input `{slot}` (kind `{}` takes {takes})",
                    kind.kind()
                ),
            );
            ok = false;
        }
    }
    for slot in kind.inputs().iter().filter(|s| s.required) {
        if !decl.inputs.contains_key(slot.name) {
            errors.push(
                decl.pos,
                format!(
                    "stage `{name}`: missing input `{}` ({})",
                    slot.name, slot.doc
                ),
            );
            ok = false;
        }
    }
    ok
}

/// Resolves every declared input of the configured stages to a [`Wire`].
fn wire_inputs(configured: &mut IndexMap<String, PlannedStage>, errors: &mut Errors) {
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
        for (slot, input) in &st.decl.inputs {
            if let Some(wire) = wire(name, slot, input, &outputs_of, errors) {
                st.inputs.insert(slot.clone(), wire);
            }
        }
    }
}

/// The wire of input `slot` of stage `name`; `None` when it cannot be made (reported in
/// `errors`, or, for an upstream stage that failed to configure, already reported).
fn wire(
    name: &str,
    slot: &str,
    input: &InputDecl,
    outputs_of: &HashMap<String, Vec<String>>,
    errors: &mut Errors,
) -> Option<Wire> {
    let pos = input.pos;
    match &input.source {
        InputSource::Path { written, resolved } => {
            if !resolved.exists() {
                errors.push(
                    pos,
                    format!("stage `{name}`: input `{slot}`: `{written}` does not exist (looked for `{}`)", resolved.display()),
                );
                return None;
            }
            Some(Wire::Path {
                written: written.clone(),
                resolved: resolved.clone(),
            })
        }
        InputSource::Stage { stage, output } => {
            let outs = outputs_of.get(stage)?;
            let out = match output {
                None => {
                    match outs.first() {
                        Some(o) => o.clone(),
                        None => {
                            errors.push(pos, format!("stage `{name}`: input `{slot}`: stage `{stage}` has no outputs"));
                            return None;
                        }
                    }
                }
                Some(o) if outs.contains(o) => o.clone(),
                Some(o) => {
                    let list: Vec<_> = outs.iter().map(|x| format!("`{x}`")).collect();
                    errors.push(
                        pos,
                        format!("stage `{name}`: input `{slot}`: stage `{stage}` has no output `{o}` (outputs: {})", list.join(", ")),
                    );
                    return None;
                }
            };
            Some(Wire::Stage {
                stage: stage.clone(),
                output: out,
            })
        }
    }
}

/// The stages in an order where each comes after its inputs: Kahn's algorithm, always taking
/// the earliest ready stage in recipe order. The graph must be acyclic.
fn topological(mut configured: IndexMap<String, PlannedStage>) -> Vec<PlannedStage> {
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
    order
        .into_iter()
        .map(|n| configured.swap_remove(&n).expect("stage present"))
        .collect()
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
