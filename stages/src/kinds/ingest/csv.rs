//! What ingest reads into raw rows: a manifest CSV (column aliases, the required columns,
//! malformed lines), a stage's manifest-shaped dataset, the CSVs of a folder; and the field
//! helpers rows are parsed with (lists of numbers, paths relative to their CSV).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::ArrayRef;
use pipeline::dataset::Table;
use pipeline::stage::{Context, StageError, StageResult};

/// A raw row: its fields in the order of `columns` (shared by all rows of one file), plus
/// where it came from and how to resolve its paths.
pub(super) struct RawRow {
    pub(super) source: Arc<str>,
    pub(super) line: u64,
    pub(super) base: Option<Arc<Path>>,
    pub(super) columns: Arc<[String]>,
    pub(super) fields: Vec<String>,
    /// Set when the row has another number of fields than the header.
    pub(super) arity: Option<String>,
}

impl RawRow {
    pub(super) fn get(&self, col: &str) -> Option<&str> {
        let i = self.columns.iter().position(|c| c == col)?;
        self.fields
            .get(i)
            .map(|s| s.trim())
            .filter(|s| !s.is_empty())
    }
}

const KNOWN: &[&str] = &[
    "image", "scene", "dataset", "split", "frame", "width", "height", "fx", "fy", "cx", "cy", "k",
    "depth", "pose",
];

/// Column aliases users write -> our names.
fn canonical(col: &str) -> String {
    let c = col.trim().to_ascii_lowercase();
    match c.as_str() {
        "image_path" | "path" | "file" | "img" => "image".into(),
        "scene_id" | "sequence" | "seq" => "scene".into(),
        "dataset_name" => "dataset".into(),
        "frame_id" | "frame_index" | "index" => "frame".into(),
        "w" => "width".into(),
        "h" => "height".into(),
        "depth_path" => "depth".into(),
        "pose_c2w" | "cam2world" => "pose".into(),
        _ => c,
    }
}

/// `need_dataset`: the file must have a `dataset` column (no `dataset` param to fill it).
pub(super) fn read_csv(
    path: &Path,
    display: &str,
    need_dataset: bool,
    rows: &mut Vec<RawRow>,
    unknown: &mut Vec<String>,
) -> StageResult<()> {
    let mut rdr = csv::ReaderBuilder::new()
        .flexible(true)
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("cannot read `{display}`"))?;
    let headers: Vec<String> = rdr
        .headers()
        .with_context(|| format!("`{display}`: cannot read the header line"))?
        .iter()
        .map(canonical)
        .collect();
    // A missing required column is the file's problem, said once (not once per row), in
    // either `on_error` mode.
    for (col, required) in [("image", true), ("scene", true), ("dataset", need_dataset)] {
        if required && !headers.iter().any(|h| h == col) {
            let hint = if col == "dataset" {
                " (add the column or set the `dataset` param)"
            } else {
                ""
            };
            return Err(StageError::new(format!(
                "`{display}`: no `{col}` column{hint} (header: {})",
                headers.join(",")
            )));
        }
    }
    for h in &headers {
        if !KNOWN.contains(&h.as_str()) && !unknown.contains(h) {
            unknown.push(h.clone());
        }
    }
    let base: Option<Arc<Path>> = path.parent().map(Arc::from);
    let columns: Arc<[String]> = headers.clone().into();
    let source: Arc<str> = display.into();
    for rec in rdr.records() {
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map(|p| p.line()).unwrap_or(0);
                return Err(StageError::new(format!(
                    "{display}:{line}: malformed CSV: {e}"
                )));
            }
        };
        let line = rec.position().map(|p| p.line()).unwrap_or(0);
        if rec.iter().all(|f| f.is_empty()) {
            continue;
        }
        let arity = (rec.len() != headers.len())
            .then(|| format!("{} fields, the header has {}", rec.len(), headers.len()));
        rows.push(RawRow {
            source: source.clone(),
            line,
            base: base.clone(),
            columns: columns.clone(),
            fields: rec.iter().map(str::to_string).collect(),
            arity,
        });
    }
    Ok(())
}

pub(super) fn dataset_rows(t: &Table, name: &str, rows: &mut Vec<RawRow>) -> StageResult<()> {
    // A manifest-shaped dataset (e.g. `synthetic.frames`): same columns as the CSV.
    let all = t.concat()?;
    let cols: Vec<(String, ArrayRef)> = all
        .schema()
        .fields()
        .iter()
        .zip(all.columns())
        .map(|(f, c)| (canonical(f.name()), c.clone()))
        .collect();
    let mut texts: Vec<(String, Vec<Option<String>>)> = Vec::new();
    for (n, c) in &cols {
        if !KNOWN.contains(&n.as_str()) {
            continue;
        }
        let opts = arrow::util::display::FormatOptions::default();
        let f = arrow::util::display::ArrayFormatter::try_new(c.as_ref(), &opts)
            .with_context(|| format!("dataset `{name}`: column `{n}`"))?;
        let v = (0..all.num_rows())
            .map(|i| {
                if c.is_null(i) {
                    None
                } else {
                    Some(f.value(i).to_string())
                }
            })
            .collect();
        texts.push((n.clone(), v));
    }
    let columns: Arc<[String]> = texts
        .iter()
        .map(|(n, _)| n.clone())
        .collect::<Vec<_>>()
        .into();
    let source: Arc<str> = name.into();
    for i in 0..all.num_rows() {
        // Lists print as `[a, b, ...]`; the CSV form is space-separated numbers.
        let fields = texts
            .iter()
            .map(|(_, v)| {
                v[i].as_deref()
                    .map(|s| {
                        s.trim_start_matches('[')
                            .trim_end_matches(']')
                            .replace(',', " ")
                    })
                    .unwrap_or_default()
            })
            .collect();
        rows.push(RawRow {
            source: source.clone(),
            line: i as u64 + 1,
            base: None,
            columns: columns.clone(),
            fields,
            arity: None,
        });
    }
    Ok(())
}

pub(super) fn resolve(p: &str, base: &Option<Arc<Path>>) -> String {
    if p.contains("://") || Path::new(p).is_absolute() {
        return p.to_string();
    }
    match base {
        Some(b) => b.join(p.trim_start_matches("./")).display().to_string(),
        None => p.to_string(),
    }
}

pub(super) fn csvs_in(dir: &Path) -> StageResult<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| StageError::new(format!("cannot list `{}`: {e}", dir.display())))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|x| x.to_str())
                .map(|x| x.eq_ignore_ascii_case("csv"))
                .unwrap_or(false)
        })
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(StageError::new(format!(
            "`{}` holds no .csv file",
            dir.display()
        )));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_csv_keeps_the_io_error_in_the_chain_and_the_message_as_it_was() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("nope.csv");
        let (mut rows, mut unknown) = (Vec::new(), Vec::new());
        let e = read_csv(&p, "nope.csv", true, &mut rows, &mut unknown).unwrap_err();
        assert!(e.to_string().starts_with("cannot read `nope.csv`: "), "{e}");
        // StageError -> csv::Error -> io::Error (NotFound), by type, not by text.
        let mut cause: Option<&(dyn std::error::Error + 'static)> = std::error::Error::source(&e);
        let mut found = None;
        while let Some(c) = cause {
            if let Some(io) = c.downcast_ref::<std::io::Error>() {
                found = Some(io.kind());
            }
            if let Some(csv) = c.downcast_ref::<csv::Error>() {
                if let csv::ErrorKind::Io(io) = csv.kind() {
                    found = Some(io.kind());
                }
            }
            cause = c.source();
        }
        assert_eq!(found, Some(std::io::ErrorKind::NotFound));
    }
}
