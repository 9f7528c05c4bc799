//! A kind's [`ParamError`] as a recipe error: the position of the offending param in the
//! file (or `--set` when the command line gave it), and serde's wording made the recipe's.

use crate::error::RecipeError;
use crate::recipe::StageDecl;
use crate::stage::{ParamError, StageKind};

/// The recipe error for `e`, a problem the kind found with the params of `decl`.
pub(super) fn param_error(
    decl: &StageDecl,
    kind: &dyn StageKind,
    file: &str,
    e: ParamError,
) -> RecipeError {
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
