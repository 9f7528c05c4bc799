//! `query --format table` for a person: a result that fits the terminal prints as polars'
//! table with every column under its full name; one that does not prints one record per block,
//! `column = value` a line (DuckDB's `.mode line`), instead of polars squeezing 66 columns
//! into three-letter headers.
//!
//! The width is `COLUMNS` when set, else the terminal's (stdout a TTY); written to a pipe or a
//! file there is no width, and the table is printed whole.

use polars::prelude::*;

/// Records shown in line mode before "... N more rows".
const LINE_MODE_ROWS: usize = 20;

/// The width to fit, when there is one.
pub fn output_width() -> Option<usize> {
    if let Some(w) = std::env::var("COLUMNS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|w| *w > 0)
    {
        return Some(w);
    }
    // SAFETY: isatty and ioctl(TIOCGWINSZ) only read into the struct we own.
    unsafe {
        if libc::isatty(libc::STDOUT_FILENO) != 1 {
            return None;
        }
        let mut ws: libc::winsize = std::mem::zeroed();
        if libc::ioctl(libc::STDOUT_FILENO, libc::TIOCGWINSZ, &mut ws) == 0 && ws.ws_col > 0 {
            return Some(ws.ws_col as usize);
        }
    }
    None
}

/// polars' table with every column, never squeezed.
fn full_table(df: &DataFrame) -> String {
    // polars reads its display settings from the environment when it formats; the query
    // has finished, so no polars thread reads them concurrently.
    for (k, v) in [
        ("POLARS_FMT_MAX_COLS", "-1"),
        ("POLARS_TABLE_WIDTH", "65535"),
        ("POLARS_FMT_STR_LEN", "60"),
    ] {
        if std::env::var_os(k).is_none() {
            std::env::set_var(k, v);
        }
    }
    format!("{df}")
}

/// One value as text on one line.
fn value_text(v: &AnyValue) -> String {
    match v {
        AnyValue::Null => "null".into(),
        AnyValue::String(s) => s.to_string(),
        AnyValue::StringOwned(s) => s.to_string(),
        AnyValue::Binary(b) => format!("<{} bytes>", b.len()),
        AnyValue::BinaryOwned(b) => format!("<{} bytes>", b.len()),
        AnyValue::List(s) => {
            let items: Vec<String> = s.iter().map(|x| value_text(&x)).collect();
            format!("[{}]", items.join(", "))
        }
        other => format!("{other}").replace('\n', " "),
    }
}

/// Cuts `s` to `width` characters, marking the cut.
fn fit(s: &str, width: usize) -> String {
    if s.chars().count() <= width {
        return s.to_string();
    }
    let keep = width.saturating_sub(1);
    let mut out: String = s.chars().take(keep).collect();
    out.push('…');
    out
}

/// Each record as a block of `name = value` lines, names right-aligned, values cut to fit.
fn line_mode(df: &DataFrame, width: usize) -> String {
    let names: Vec<&str> = df.get_column_names().iter().map(|n| n.as_str()).collect();
    let w = names.iter().map(|n| n.chars().count()).max().unwrap_or(0);
    let room = width.saturating_sub(w + 3).max(8);
    let rows = df.height().min(LINE_MODE_ROWS);
    let mut out = fit(
        &format!(
            "{} rows x {} columns, one row per block (wider than {width} characters)",
            df.height(),
            df.width()
        ),
        width,
    );
    out.push('\n');
    out.push_str(&fit("(--format csv, or --out FILE for Parquet)", width));
    out.push('\n');
    for r in 0..rows {
        out.push('\n');
        for (c, name) in df.columns().iter().zip(&names) {
            let v = c.get(r).map(|v| value_text(&v)).unwrap_or_default();
            out.push_str(&format!("{name:>w$} = {}\n", fit(&v, room)));
        }
    }
    if df.height() > rows {
        out.push_str(&format!("\n... {} more rows\n", df.height() - rows));
    }
    out
}

/// The text `query` prints for `df` at `width` (`None`: no limit).
pub fn render(df: &DataFrame, width: Option<usize>) -> String {
    let table = full_table(df);
    let widest = table.lines().map(|l| l.chars().count()).max().unwrap_or(0);
    match width {
        Some(w) if widest > w && df.width() > 1 => line_mode(df, w),
        _ => table,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wide(cols: usize, rows: usize) -> DataFrame {
        let columns: Vec<Column> = (0..cols)
            .map(|c| {
                let name = format!("val_conf_loss_component_{c:02}");
                Column::new(
                    name.into(),
                    (0..rows).map(|r| (r * c) as f64).collect::<Vec<_>>(),
                )
            })
            .collect();
        DataFrame::new(rows, columns).unwrap()
    }

    #[test]
    fn a_wide_result_prints_one_row_per_block_with_full_names_within_the_width() {
        let df = wide(30, 25);
        let text = render(&df, Some(80));
        assert!(text.starts_with("25 rows x 30 columns"), "{text}");
        assert!(text.contains("val_conf_loss_component_29 = 58"), "{text}");
        assert!(text.contains("... 5 more rows"), "{text}");
        for l in text.lines() {
            assert!(l.chars().count() <= 80, "{l}");
        }
    }

    #[test]
    fn a_result_that_fits_or_has_no_width_prints_as_a_table_with_every_column() {
        let df = wide(3, 2);
        let text = render(&df, Some(200));
        assert!(
            text.contains("┌") && text.contains("val_conf_loss_component_02"),
            "{text}"
        );
        // A pipe: the whole table, all 30 names in full.
        let text = render(&wide(30, 2), None);
        for c in 0..30 {
            assert!(
                text.contains(&format!("val_conf_loss_component_{c:02}")),
                "{c}: {text}"
            );
        }
    }

    #[test]
    fn long_values_are_cut_and_binary_is_summarised() {
        let s = Column::new("name".into(), ["x".repeat(500)]);
        let b = Column::new("points".into(), [vec![0u8; 1234]]);
        let df = DataFrame::new(1, vec![s, b]).unwrap();
        let text = line_mode(&df, 60);
        assert!(text.contains("points = <1234 bytes>"), "{text}");
        assert!(text.lines().all(|l| l.chars().count() <= 60), "{text}");
        assert!(text.contains('…'));
    }
}
