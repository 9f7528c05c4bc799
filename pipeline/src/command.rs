//! The built-in `command` kind: puts a user's own program into the DAG.
//!
//! ```yaml
//! stages:
//!   depth_stats:
//!     kind: command
//!     inputs: {views: teacher.views, script: ./tools/stats.py}
//!     with:
//!       argv: [python3, tools/stats.py, "{input.views}", "{output}"]
//!       output: parquet
//!       env: [CUDA_VISIBLE_DEVICES]
//! ```
//! The program runs in the recipe's folder, once per part, and sees the whole environment.
//! Its stdout goes to our stderr (stdout is for data). The fingerprint covers argv, the
//! values of the variables named in `env`, the content of every input, of the `files`
//! listed, and of every argv entry that names an existing file.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use bytes::Bytes;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::dataset::{decode_parquet, Table};
use crate::fingerprint::hash_bytes;
use crate::stage::{
    ColumnDocs, Columns, ExternalFile, Input, InputSlot, OutputDecl, OutputSlot, ParamError,
    PartOutput, Registry, Stage, StageContext, StageError, StageResult, TableDoc, TypedStage,
};

/// What the program leaves at `{output}`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum CommandOutput {
    /// One Parquet file.
    #[default]
    Parquet,
    /// One CSV file with a header row; column types are inferred.
    Csv,
    /// A folder; its files become artifacts of the stage and the dataset lists them
    /// (part, path, bytes, blake3).
    Dir,
}

fn one() -> usize {
    1
}

/// Params of the `command` kind.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CommandParams {
    /// Program and arguments (no shell; use `[sh, -c, "..."]` for one). Placeholders:
    /// `{input.<slot>}` (local path of an input: a folder of Parquet parts for a stage's
    /// dataset, the file or folder for a path), `{input.<slot>:csv}` (a stage's dataset as
    /// one CSV file with a header, for tools that cannot read Parquet), `{output}` (where
    /// the program writes),
    /// `{part}`, `{n_parts}`, `{seed}` (empty when the recipe has none), `{stage}`.
    pub argv: Vec<String>,
    /// What the program writes at `{output}`: `parquet`, `csv` or `dir`. Default `parquet`.
    #[serde(default)]
    pub output: CommandOutput,
    /// Number of parts; the program runs once per part with `{part}` set. Default 1.
    #[serde(default = "one")]
    pub parts: usize,
    /// Environment variables whose values are part of the fingerprint. Default none.
    #[serde(default)]
    pub env: Vec<String>,
    /// Files (scripts, configs) whose content is part of the fingerprint, relative to the
    /// recipe's folder. argv entries naming existing files are included automatically.
    /// Default none.
    #[serde(default)]
    pub files: Vec<String>,
}

pub struct CommandStage {
    p: CommandParams,
}

impl TypedStage for CommandStage {
    const KIND: &'static str = "command";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Runs an external program once per part; its Parquet, CSV or folder output becomes the stage's `out` dataset.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "*",
        false,
        "any slot name; `{input.<slot>}` in argv is its local path",
    )];
    const OUTPUTS: &'static [OutputSlot] = &[OutputSlot {
        name: "out",
        doc: "what the program wrote (for `dir`: one row per file)",
        columns: Columns::Varies(
            "with `output: parquet`, the program's own table as written; with `output: csv`, its CSV's columns with inferred types",
            &[(
                "with `output: dir`",
                TableDoc {
                    schema: dir_schema,
                    columns: &[DIR_COLUMNS],
                    notes: Some("schemas/stage-commit.md"),
                },
            )],
        ),
    }];
    const USES_SEED: bool = true;
    type Params = CommandParams;

    fn new(p: CommandParams) -> Result<Self, ParamError> {
        if p.argv.is_empty() {
            return Err(ParamError::at("argv", "must name a program"));
        }
        if p.parts == 0 {
            return Err(ParamError::at("parts", "must be at least 1"));
        }
        Ok(CommandStage { p })
    }
}

/// The `out` table of `output: dir`: one row per file the program wrote.
pub fn dir_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("part", DataType::UInt64, false),
        Field::new("path", DataType::Utf8, false),
        Field::new("bytes", DataType::UInt64, false),
        Field::new("blake3", DataType::Utf8, false),
    ]))
}

/// What each column of [`dir_schema`] means.
pub const DIR_COLUMNS: ColumnDocs = &[
    (&["part"], "the part that wrote the file"),
    (&["path"], "its artifact key, relative to the stage folder (`files/<path>`, or `files/part-NNNNN/<path>` when `parts` > 1)"),
    (&["bytes"], "its size"),
    (&["blake3"], "its content hash (hex)"),
];

fn temp_dir(stage: &str, part: usize) -> StageResult<PathBuf> {
    let d = std::env::temp_dir().join(format!("ott3r-{}-{stage}-{part}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d)
        .map_err(|e| StageError::new(format!("cannot create `{}`: {e}", d.display())))?;
    Ok(d)
}

fn walk(root: &Path, d: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(d)? {
        let e = e?;
        if e.file_type()?.is_dir() {
            walk(root, &e.path(), out)?;
        } else {
            out.push(
                e.path()
                    .strip_prefix(root)
                    .unwrap_or(&e.path())
                    .to_path_buf(),
            );
        }
    }
    Ok(())
}

impl CommandStage {
    /// Local path for each input: local workdirs use the dataset folder as it is; other
    /// stores are copied to a temporary folder first.
    fn input_paths(&self, ctx: &StageContext, tmp: &Path) -> StageResult<Vec<(String, PathBuf)>> {
        let mut out = Vec::new();
        for (slot, input) in ctx.inputs {
            let path = match input {
                Input::Path(p) => p.clone(),
                Input::Dataset(d) => {
                    let dir = tmp.join(format!("input-{slot}"));
                    std::fs::create_dir_all(&dir).map_err(|e| StageError::new(e.to_string()))?;
                    match d.local_files() {
                        Some(files) => {
                            for f in files {
                                let name = f.file_name().map(PathBuf::from).unwrap_or_default();
                                // Symlinks keep big inputs where they are; the folder holds
                                // only this dataset's committed parts.
                                std::os::unix::fs::symlink(&f, dir.join(name)).map_err(|e| {
                                    StageError::new(format!("cannot link `{}`: {e}", f.display()))
                                })?;
                            }
                        }
                        None => {
                            for (i, b) in d.part_bytes()?.into_iter().enumerate() {
                                std::fs::write(dir.join(format!("part-{i:05}.parquet")), b)
                                    .map_err(|e| StageError::new(e.to_string()))?;
                            }
                        }
                    }
                    dir
                }
            };
            out.push((slot.clone(), path));
        }
        Ok(out)
    }
}

impl Stage for CommandStage {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }

    fn external_files(&self) -> Vec<ExternalFile> {
        let mut v: Vec<ExternalFile> = self
            .p
            .files
            .iter()
            .map(|f| ExternalFile {
                label: f.clone(),
                path: f.clone(),
                optional: false,
            })
            .collect();
        for a in self.p.argv.iter() {
            let looks_like_path =
                (a.contains('/') || a.contains('.')) && !a.contains('{') && !a.starts_with('-');
            if looks_like_path && !self.p.files.contains(a) {
                v.push(ExternalFile {
                    label: a.clone(),
                    path: a.clone(),
                    optional: true,
                });
            }
        }
        v
    }

    fn extra_fingerprint(&self, _recipe_dir: &std::path::Path) -> Value {
        let env: serde_json::Map<String, Value> = self
            .p
            .env
            .iter()
            .map(|k| {
                (
                    format!("env {k}"),
                    std::env::var(k).map(Value::String).unwrap_or(Value::Null),
                )
            })
            .collect();
        Value::Object(env)
    }

    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(self.p.parts)
    }

    fn run_part(&self, ctx: &StageContext, part: usize, n_parts: usize) -> StageResult<PartOutput> {
        let tmp = temp_dir(ctx.stage, part)?;
        let result = self.run_in(ctx, part, n_parts, &tmp);
        let _ = std::fs::remove_dir_all(&tmp);
        result
    }
}

impl CommandStage {
    fn run_in(
        &self,
        ctx: &StageContext,
        part: usize,
        n_parts: usize,
        tmp: &Path,
    ) -> StageResult<PartOutput> {
        let inputs = self.input_paths(ctx, tmp)?;
        let output = match self.p.output {
            CommandOutput::Parquet => tmp.join("out.parquet"),
            CommandOutput::Csv => tmp.join("out.csv"),
            CommandOutput::Dir => {
                let d = tmp.join("out");
                std::fs::create_dir_all(&d).map_err(|e| StageError::new(e.to_string()))?;
                d
            }
        };
        let subst = |a: &str| -> StageResult<String> {
            let mut s = a.replace("{output}", &output.display().to_string());
            s = s.replace("{part}", &part.to_string());
            s = s.replace("{n_parts}", &n_parts.to_string());
            s = s.replace("{stage}", ctx.stage);
            s = s.replace(
                "{seed}",
                &ctx.seed.map(|v| v.to_string()).unwrap_or_default(),
            );
            for (slot, p) in &inputs {
                if s.contains(&format!("{{input.{slot}:csv}}")) {
                    let csv = tmp.join(format!("input-{slot}.csv"));
                    if !csv.exists() {
                        let Some(Input::Dataset(d)) = ctx.inputs.get(slot) else {
                            return Err(StageError::new(format!(
                                "argv `{a}`: `:csv` needs a stage's dataset in `{slot}`"
                            )));
                        };
                        write_csv(&d.read_all()?, &csv)?;
                    }
                    s = s.replace(&format!("{{input.{slot}:csv}}"), &csv.display().to_string());
                }
                s = s.replace(&format!("{{input.{slot}}}"), &p.display().to_string());
            }
            if let Some(i) = s.find("{input.") {
                let slot: String = s[i + 7..].chars().take_while(|c| *c != '}').collect();
                return Err(StageError::new(format!(
                    "argv `{a}`: `{{input.{slot}}}` names no connected input"
                )));
            }
            Ok(s)
        };
        let argv: Vec<String> = self
            .p
            .argv
            .iter()
            .map(|a| subst(a))
            .collect::<StageResult<_>>()?;
        // The child's stdout joins our stderr: our stdout carries data only.
        let stdout: Stdio = std::io::stderr()
            .as_fd_owned()
            .map(Stdio::from)
            .unwrap_or_else(|_| Stdio::inherit());
        let status = Command::new(&argv[0])
            .args(&argv[1..])
            .current_dir(ctx.recipe_dir)
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(Stdio::inherit())
            .status()
            .map_err(|e| StageError::new(format!("cannot start `{}`: {e}", argv[0])))?;
        if !status.success() {
            return Err(StageError::new(format!(
                "`{}` failed ({status}); its messages are above. argv: {:?}",
                argv[0], argv
            )));
        }
        if !output.exists() {
            return Err(StageError::new(format!(
                "`{}` exited 0 but wrote nothing at `{{output}}`",
                argv[0]
            )));
        }
        let mut out = PartOutput::default();
        let table = match self.p.output {
            CommandOutput::Parquet => {
                let b = std::fs::read(&output).map_err(|e| StageError::new(e.to_string()))?;
                decode_parquet(Bytes::from(b), "the program's Parquet output")?
            }
            CommandOutput::Csv => read_csv(&output)?,
            CommandOutput::Dir => {
                let mut files = Vec::new();
                walk(&output, &output, &mut files).map_err(|e| StageError::new(e.to_string()))?;
                files.sort();
                let (mut paths, mut sizes, mut hashes) = (Vec::new(), Vec::new(), Vec::new());
                for f in files {
                    let b = std::fs::read(output.join(&f))
                        .map_err(|e| StageError::new(e.to_string()))?;
                    let rel = if n_parts == 1 {
                        format!("files/{}", f.display())
                    } else {
                        format!("files/part-{part:05}/{}", f.display())
                    };
                    paths.push(rel.clone());
                    sizes.push(b.len() as u64);
                    hashes.push(hash_bytes(&b));
                    out.artifacts.push((rel, Bytes::from(b)));
                }
                let n = paths.len();
                let schema = dir_schema();
                let cols: Vec<ArrayRef> = vec![
                    Arc::new(UInt64Array::from(vec![part as u64; n])),
                    Arc::new(StringArray::from(paths)),
                    Arc::new(UInt64Array::from(sizes)),
                    Arc::new(StringArray::from(hashes)),
                ];
                Table::from_batch(
                    RecordBatch::try_new(schema, cols)
                        .map_err(|e| StageError::new(e.to_string()))?,
                )
            }
        };
        out.tables.insert("out".into(), table);
        Ok(out)
    }
}

/// `as_fd` + `try_clone_to_owned` as one fallible step.
trait AsFdOwned {
    fn as_fd_owned(&self) -> std::io::Result<std::os::fd::OwnedFd>;
}
impl AsFdOwned for std::io::Stderr {
    fn as_fd_owned(&self) -> std::io::Result<std::os::fd::OwnedFd> {
        use std::os::fd::AsFd;
        self.as_fd().try_clone_to_owned()
    }
}

fn write_csv(t: &Table, path: &Path) -> StageResult<()> {
    let f = std::fs::File::create(path)
        .map_err(|e| StageError::new(format!("cannot create `{}`: {e}", path.display())))?;
    let mut w = arrow::csv::WriterBuilder::new().with_header(true).build(f);
    for b in &t.batches {
        let b = flatten_nested(b)
            .map_err(|e| StageError::new(format!("cannot write `{}`: {e}", path.display())))?;
        w.write(&b)
            .map_err(|e| StageError::new(format!("cannot write `{}`: {e}", path.display())))?;
    }
    Ok(())
}

/// CSV has no lists or structs: such columns are written as their display text
/// (`[1, 2, 3]`), which scripts can still split.
fn flatten_nested(b: &RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
    use arrow::datatypes::DataType as T;
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for (f, c) in b.schema().fields().iter().zip(b.columns()) {
        if matches!(
            f.data_type(),
            T::List(_) | T::LargeList(_) | T::FixedSizeList(..) | T::Struct(_) | T::Map(..)
        ) {
            let opts = arrow::util::display::FormatOptions::default();
            let fmt = arrow::util::display::ArrayFormatter::try_new(c.as_ref(), &opts)?;
            let s: StringArray = (0..c.len())
                .map(|i| (!c.is_null(i)).then(|| fmt.value(i).to_string()))
                .collect();
            fields.push(Field::new(f.name(), DataType::Utf8, true));
            cols.push(Arc::new(s));
        } else {
            fields.push(f.as_ref().clone());
            cols.push(c.clone());
        }
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
}

fn read_csv(path: &Path) -> StageResult<Table> {
    use arrow::csv::reader::Format;
    let what = || format!("the program's CSV output `{}`", path.display());
    let fmt = Format::default().with_header(true);
    let f = std::fs::File::open(path).map_err(|e| StageError::new(format!("{}: {e}", what())))?;
    let (schema, _) = fmt
        .infer_schema(f, None)
        .map_err(|e| StageError::new(format!("{}: {e}", what())))?;
    let schema = Arc::new(schema);
    let f = std::fs::File::open(path).map_err(|e| StageError::new(format!("{}: {e}", what())))?;
    let reader = arrow::csv::ReaderBuilder::new(schema.clone())
        .with_format(fmt)
        .build(f)
        .map_err(|e| StageError::new(format!("{}: {e}", what())))?;
    let batches = reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| StageError::new(format!("{}: {e}", what())))?;
    Ok(Table::new(schema, batches))
}

/// The engine's built-in kinds live here rather than in `stage.rs`, so that `stage` (the
/// trait and the registry) does not import this kind, which imports `stage`.
impl Registry {
    /// A registry with the engine's built-in kinds (`command`).
    pub fn with_builtins() -> Registry {
        let mut r = Registry::default();
        r.register::<CommandStage>();
        r
    }
}
