//! `ott3r dag`: the stage graph as a text tree or as graphviz.

use std::collections::BTreeSet;

use crate::plan::{Plan, Wire};

/// Stages from their roots down; a stage with several parents is shown once, then referred to.
pub fn dag_text(plan: &Plan) -> String {
    let mut out = format!(
        "{} ({} stages, workdir {})\n",
        plan.recipe.name,
        plan.stages.len(),
        plan.recipe.workdir
    );
    let children = |n: &str| -> Vec<&str> {
        plan.stages
            .iter()
            .filter(|s| s.upstream().contains(n))
            .map(|s| s.name.as_str())
            .collect()
    };
    let label = |n: &str| -> String {
        let st = plan.get(n).expect("stage");
        let ins: Vec<String> = st
            .inputs
            .iter()
            .map(|(slot, w)| format!("{slot} <- {}", w.describe()))
            .collect();
        if ins.is_empty() {
            format!("{n} [{}]", st.kind.kind())
        } else {
            format!("{n} [{}] ({})", st.kind.kind(), ins.join(", "))
        }
    };
    fn walk(
        n: &str,
        prefix: &str,
        last: bool,
        root: bool,
        seen: &mut BTreeSet<String>,
        out: &mut String,
        children: &dyn Fn(&str) -> Vec<String>,
        label: &dyn Fn(&str) -> String,
    ) {
        let branch = if root {
            ""
        } else if last {
            "└── "
        } else {
            "├── "
        };
        if !seen.insert(n.to_string()) {
            out.push_str(&format!("{prefix}{branch}{n} (shown above)\n"));
            return;
        }
        out.push_str(&format!("{prefix}{branch}{}\n", label(n)));
        let kids = children(n);
        let next = if root {
            String::new()
        } else {
            format!("{prefix}{}", if last { "    " } else { "│   " })
        };
        for (i, k) in kids.iter().enumerate() {
            walk(
                k,
                &next,
                i + 1 == kids.len(),
                false,
                seen,
                out,
                children,
                label,
            );
        }
    }
    let owned_children = |n: &str| {
        children(n)
            .into_iter()
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    let mut seen = BTreeSet::new();
    for st in &plan.stages {
        if st.upstream().is_empty() {
            walk(
                &st.name,
                "",
                true,
                true,
                &mut seen,
                &mut out,
                &owned_children,
                &label,
            );
        }
    }
    out
}

pub fn dag_dot(plan: &Plan) -> String {
    let mut s = format!(
        "digraph \"{}\" {{\n  rankdir=LR;\n  node [shape=box];\n",
        plan.recipe.name
    );
    for st in &plan.stages {
        s.push_str(&format!(
            "  \"{}\" [label=\"{}\\n[{}]\"];\n",
            st.name,
            st.name,
            st.kind.kind()
        ));
        for (slot, w) in &st.inputs {
            match w {
                Wire::Stage { stage, output } => {
                    s.push_str(&format!("  \"{stage}\" -> \"{}\" [label=\"{output} -> {slot}\"];\n", st.name))
                }
                Wire::Path { written, .. } => {
                    s.push_str(&format!("  \"{written}\" [shape=note];\n  \"{written}\" -> \"{}\" [label=\"{slot}\"];\n", st.name))
                }
            }
        }
    }
    s.push_str("}\n");
    s
}
