//! What the stage kinds exchange: the rows and columns of the datasets one kind writes and
//! another reads, each with its schema, the meaning of every column beside it (a
//! [`pipeline::stage::TableDoc`], rendered in `docs/reference/`), writer and reader; notes on
//! rules and formats in `schemas/`.

pub mod cache;
pub mod columns;
pub mod eval;
pub mod latency;
pub mod manifest;
pub mod manifest_index;
pub mod masks;
pub mod poses;
pub mod samples;
pub mod train_log;
pub mod views;

#[cfg(test)]
mod tests {
    /// Every column of every table a registered kind declares has a one-line meaning, and
    /// every meaning names a column: a column added to a schema fails here until documented.
    #[test]
    fn every_declared_column_has_a_meaning() {
        let r = crate::registry();
        let mut problems = Vec::new();
        let mut tables = 0;
        for k in r.kinds() {
            assert!(
                !k.outputs().is_empty(),
                "kind `{}` declares no output",
                k.kind()
            );
            for o in k.outputs() {
                for t in o.tables() {
                    tables += 1;
                    for p in t.problems() {
                        problems.push(format!("{}.{}: {p}", k.kind(), o.name));
                    }
                }
            }
        }
        assert!(problems.is_empty(), "{}", problems.join("\n"));
        assert!(tables >= 20, "{tables} tables");
    }
}
