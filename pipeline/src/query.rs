//! `ott3r query`: SQL (polars) over committed stage datasets.
//!
//! Every committed output is a table named `<stage>.<output>` and the default output also
//! `<stage>`; in SQL, quote names with a dot: `SELECT * FROM "teacher.views"`. Local workdirs
//! are scanned lazily (only the columns and row groups a query needs are read); other stores
//! are fetched part by part, each checked against its content hash first.

use std::io::Write;

use polars::prelude::*;
use polars::sql::SQLContext;

use crate::dataset::{encode_parquet, read_commit, Dataset, Table};
use crate::error::{Error, Result};
use crate::plan::Plan;
use crate::store::Store;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Table,
    Csv,
    Json,
}

fn qerr(e: impl std::fmt::Display) -> Error {
    Error::Query(e.to_string())
}

fn lazy_frame(ds: &Dataset) -> Result<LazyFrame> {
    if ds.num_parts() == 0 {
        return Ok(DataFrame::empty().lazy());
    }
    // Part paths are not hive partitions (and polars cannot partition in-memory buffers).
    let args = ScanArgsParquet {
        hive_options: HiveOptions::new_disabled(),
        ..Default::default()
    };
    if let Some(files) = ds.local_files() {
        for (f, rec) in files.iter().zip(&ds.record.parts) {
            let len = std::fs::metadata(f).map(|m| m.len()).map_err(|e| {
                Error::Corrupt(format!(
                    "`{}`: {e}; rerun stage `{}`",
                    f.display(),
                    ds.stage
                ))
            })?;
            if len != rec.bytes {
                return Err(Error::Corrupt(format!(
                    "`{}` is {len} bytes, its commit says {} (truncated or replaced); rerun stage `{}`",
                    f.display(),
                    rec.bytes,
                    ds.stage
                )));
            }
        }
        let paths: Vec<PlRefPath> = files
            .iter()
            .map(|f| PlRefPath::try_from_path(f))
            .collect::<PolarsResult<_>>()
            .map_err(qerr)?;
        return LazyFrame::scan_parquet_files(paths.into_iter().collect(), args).map_err(qerr);
    }
    // polars takes owned buffers; its buffer type is not re-exported, so let inference name it.
    let bufs = ds
        .part_bytes()?
        .into_iter()
        .map(|b| b.to_vec().into())
        .collect();
    LazyFrame::scan_parquet_sources(ScanSources::Buffers(bufs), args).map_err(qerr)
}

/// Names of the tables a query may use: `(table name, stage, output)`.
pub fn tables(plan: &Plan, store: &Store) -> Result<Vec<(String, Dataset)>> {
    let mut out = Vec::new();
    for st in &plan.stages {
        let Some(c) = read_commit(store, &st.name)? else {
            continue;
        };
        let default = c.default_output().map(str::to_string);
        for (o, rec) in &c.outputs {
            let ds = Dataset::new(store, &st.name, o, rec.clone());
            if default.as_deref() == Some(o.as_str()) {
                out.push((st.name.clone(), ds.clone()));
            }
            out.push((format!("{}.{o}", st.name), ds));
        }
    }
    Ok(out)
}

/// Runs `sql` and returns the result.
pub fn run_sql(plan: &Plan, store: &Store, sql: &str) -> Result<DataFrame> {
    let mut ctx = SQLContext::new();
    let available = tables(plan, store)?;
    let lower = sql.to_lowercase();
    for (name, ds) in &available {
        // Only tables the query mentions are opened.
        if lower.contains(&name.to_lowercase()) {
            ctx.register(name, lazy_frame(ds)?);
        }
    }
    let lf = ctx.execute(sql).map_err(|e| {
        let names: Vec<_> = available.iter().map(|(n, _)| format!("`{n}`")).collect();
        Error::Query(format!(
            "{e}\ntables: {} (only committed stages have tables; quote names with a dot: \"stage.output\")",
            if names.is_empty() { "none".to_string() } else { names.join(", ") }
        ))
    })?;
    lf.collect().map_err(|e| Error::Query(format!("{e}")))
}

/// Writes `df` to stdout in `format`.
pub fn print(df: &mut DataFrame, format: Format) -> Result<()> {
    check_printable(df, format)?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    match format {
        Format::Table => {
            let text = crate::table_text::render(df, crate::table_text::output_width());
            write!(out, "{}", text.trim_end_matches('\n'))
                .and_then(|()| writeln!(out))
                .map_err(Error::io_source)?;
        }
        Format::Csv => {
            CsvWriter::new(&mut out)
                .include_header(true)
                .finish(df)
                .map_err(qerr)?;
        }
        Format::Json => {
            JsonWriter::new(&mut out)
                .with_json_format(JsonFormat::Json)
                .finish(df)
                .map_err(qerr)?;
            writeln!(out).map_err(Error::io_source)?;
        }
    }
    Ok(())
}

/// Refuses, naming the columns, what a text format cannot hold: binary columns (the point
/// maps, confidences and masks of the views tables) in CSV and JSON, and nested ones (lists,
/// arrays, structs) in CSV. polars would panic on the first and give an error without the
/// column's name on the second.
fn check_printable(df: &DataFrame, format: Format) -> Result<()> {
    let (name, unfit): (&str, fn(&DataType) -> bool) = match format {
        Format::Table => return Ok(()),
        Format::Csv => ("CSV", |t| {
            matches!(
                t,
                DataType::Binary
                    | DataType::BinaryOffset
                    | DataType::List(_)
                    | DataType::Array(..)
                    | DataType::Struct(_)
            )
        }),
        Format::Json => ("JSON", |t| {
            matches!(t, DataType::Binary | DataType::BinaryOffset)
        }),
    };
    let bad: Vec<String> = df
        .columns()
        .iter()
        .filter(|c| unfit(c.dtype()))
        .map(|c| format!("`{}` ({})", c.name(), c.dtype()))
        .collect();
    if bad.is_empty() {
        return Ok(());
    }
    Err(Error::Query(format!(
        "--format {}: {} cannot be written as {name}; select the other columns (a list as text: `array_to_string(col, ' ')`), or write Parquet with `--out FILE`",
        name.to_lowercase(),
        bad.join(", ")
    )))
}

/// Writes `df` as a Parquet file.
pub fn write_parquet(df: &mut DataFrame, path: &std::path::Path) -> Result<()> {
    let f = std::fs::File::create(path)
        .map_err(|e| Error::io_from(format!("cannot create `{}`", path.display()), e))?;
    ParquetWriter::new(f).finish(df).map_err(qerr)?;
    Ok(())
}

/// Keeps the rows of `table` for which the SQL `predicate` holds (polars SQL, e.g.
/// `dataset = 'arkit' AND split = 'train'`). Rows where it is NULL are dropped. Stages use this
/// for their `where:` params, so a subset is selected without rewriting upstream data.
pub fn filter_where(table: &Table, predicate: &str) -> Result<Table> {
    use arrow::array::BooleanArray;
    let n = table.num_rows();
    if n == 0 {
        return Ok(table.clone());
    }
    // Hand the rows to polars through an in-memory Parquet file; only the mask comes back.
    let bytes = encode_parquet(
        &Table::new(table.schema.clone(), table.batches.clone()),
        &[],
    )?;
    let df = ParquetReader::new(std::io::Cursor::new(bytes.to_vec()))
        .finish()
        .map_err(qerr)?;
    let mut ctx = SQLContext::new();
    ctx.register("t", df.lazy());
    let mask_df = ctx
        .execute(&format!("SELECT ({predicate}) AS __keep FROM t"))
        .and_then(|lf| lf.collect())
        .map_err(|e| Error::Query(format!("`where: {predicate}`: {e}")))?;
    let col = mask_df.column("__keep").map_err(qerr)?;
    let mask = col.bool().map_err(|_| {
        Error::Query(format!(
            "`where: {predicate}` is not a true/false condition (it gives {})",
            col.dtype()
        ))
    })?;
    let keep: BooleanArray = (0..mask.len())
        .map(|i| Some(mask.get(i).unwrap_or(false)))
        .collect();
    if keep.len() != n {
        return Err(Error::Query(format!(
            "`where: {predicate}` gave {} values for {n} rows",
            keep.len()
        )));
    }
    let all = table.concat()?;
    let out = arrow::compute::filter_record_batch(&all, &keep).map_err(qerr)?;
    Ok(Table::new(table.schema.clone(), vec![out]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Int64Array, RecordBatch, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;

    #[test]
    fn where_keeps_matching_rows_and_names_bad_predicates() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("dataset", DataType::Utf8, false),
            Field::new("n", DataType::Int64, true),
        ]));
        let b = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(StringArray::from(vec!["a", "b", "a", "c"])),
                Arc::new(Int64Array::from(vec![Some(1), Some(2), None, Some(4)])),
            ],
        )
        .unwrap();
        let t = Table::from_batch(b);
        let out = filter_where(&t, "dataset = 'a' OR n > 3")
            .unwrap()
            .concat()
            .unwrap();
        let names = out
            .column(0)
            .as_any()
            .downcast_ref::<StringArray>()
            .unwrap();
        assert_eq!(
            names.iter().flatten().collect::<Vec<_>>(),
            vec!["a", "a", "c"]
        );
        let e = filter_where(&t, "n + 1").unwrap_err().to_string();
        assert!(e.contains("is not a true/false condition"), "{e}");
        let e = filter_where(&t, "nosuch = 1").unwrap_err().to_string();
        assert!(e.contains("`where: nosuch = 1`"), "{e}");
    }
}
