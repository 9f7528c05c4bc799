//! The `ott3r` binary's own subcommands, beside the engine's (`run`, `status`, `query` ...).

use std::path::PathBuf;

use clap::{Subcommand, ValueEnum};
use pipeline::cli::RecipeArgs;
use pipeline::error::{Error, Result};
use pipeline::progress::Progress;
use pipeline::stage::Registry;
use pipeline::store::Store;

use crate::tables::cache::{export, CacheReader};

#[derive(Subcommand, Debug)]
pub enum Extra {
    /// Inspect a training cache (a `quantize` stage's output).
    #[command(subcommand)]
    Cache(CacheCmd),
    /// Run a network outside a recipe.
    #[command(subcommand)]
    Model(ModelCmd),
    /// Run pi3 or a student on images: points.ply, a COLMAP text model (sparse/0), depth and
    /// confidence maps, cameras.json and preview.png in --out.
    Infer(crate::infer::InferArgs),
    /// Write a first recipe and its manifest for a folder of videos or image folders (one scene
    /// each): `ott3r init FOLDER -o DIR`, then `ott3r run DIR/<name>.yaml`.
    Init(crate::init::InitArgs),
}

#[derive(Subcommand, Debug)]
pub enum ModelCmd {
    /// One forward pass on a tensor file: reads tensor `imgs` [B, N, 3, H, W] in [0, 1] from
    /// --input, writes every output (`local_points`, `conf` logits, `camera_poses`
    /// camera-to-world, `points`) and the `debug.*` intermediates to --output (safetensors).
    Forward {
        /// The architecture.
        #[arg(long, value_enum, default_value = "pi3")]
        arch: Arch,
        /// Model config JSON (`{"patch_size", "encoder": {...}, "decoder": {...},
        /// "head_decoders": {...}}`; missing fields take the released pi3's values).
        #[arg(long)]
        config: PathBuf,
        /// Weights (safetensors, the reference's key names; f32, f16 or bf16).
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
    },
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arch {
    Pi3,
}

#[derive(Subcommand, Debug)]
pub enum CacheCmd {
    /// Decode one sample and write it as `.npz` (NumPy: local points, confidence, mask,
    /// poses, intrinsics) or `.ply` (world-frame point cloud with colour and confidence).
    Export {
        #[command(flatten)]
        r: RecipeArgs,
        /// The sample id (`dataset/scene/NNNN`; see `ott3r query R "SELECT DISTINCT sample_id FROM cache"`).
        sample: String,
        /// The cache stage in the recipe.
        #[arg(long, default_value = "cache")]
        stage: String,
        /// Output format (default: from the file extension of --out).
        #[arg(long, value_enum)]
        format: Option<ExportFormat>,
        /// Output file.
        #[arg(long, short)]
        out: PathBuf,
    },
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportFormat {
    Npz,
    Ply,
}

pub fn dispatch(e: Extra, registry: &Registry, progress: Progress) -> Result<()> {
    match e {
        Extra::Init(a) => crate::init::run(&a).map(|_| ()),
        Extra::Infer(a) => {
            let files = crate::infer::run(&a, registry, progress)?;
            let main = ["points.ply", "sparse/0", "cameras.json", "preview.png"];
            println!("wrote {} files to {}", files.len(), a.out.display());
            for m in main {
                if files.iter().any(|f| f.starts_with(m)) {
                    println!("  {}", a.out.join(m).display());
                }
            }
            Ok(())
        }
        Extra::Model(ModelCmd::Forward {
            arch: Arch::Pi3,
            config,
            weights,
            input,
            output,
        }) => {
            let t = std::time::Instant::now();
            ott3r_nn::forward_file(&config, &weights, &input, &output)
                .map_err(|e| Error::Usage(e.to_string()))?;
            tracing::info!(
                "wrote `{}` in {:.2} s",
                output.display(),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Extra::Cache(CacheCmd::Export {
            r,
            sample,
            stage,
            format,
            out,
        }) => {
            let plan = pipeline::cli::load(&r, registry)?;
            if !plan.recipe.stages.contains_key(&stage) {
                return Err(Error::Usage(format!(
                    "recipe `{}` has no stage `{stage}` (use --stage)",
                    r.recipe.display()
                )));
            }
            let format = match format {
                Some(f) => f,
                None => match out.extension().and_then(|e| e.to_str()) {
                    Some("npz") => ExportFormat::Npz,
                    Some("ply") => ExportFormat::Ply,
                    _ => {
                        return Err(Error::Usage(format!(
                            "`{}`: say --format npz or ply",
                            out.display()
                        )))
                    }
                },
            };
            let store = Store::open(&plan.recipe.workdir)?;
            // The cache names its images relative to the workdir.
            pipeline::filehash::set_workdir(&store);
            let usage = |e: &dyn std::error::Error| Error::Usage(e.to_string());
            let reader = CacheReader::open(&store, &stage).map_err(|e| usage(&e))?;
            let s = reader.read_sample(&sample).map_err(|e| usage(&e))?;
            let bytes = match format {
                ExportFormat::Npz => export::sample_npz(&s).map_err(|e| usage(&e))?,
                ExportFormat::Ply => {
                    let (b, why) = export::sample_ply(&s).map_err(|e| usage(&e))?;
                    if let Some(w) = why {
                        tracing::warn!("no colours: {w}");
                    }
                    b
                }
            };
            std::fs::write(&out, &bytes)
                .map_err(|e| Error::io_from(format!("cannot write `{}`", out.display()), e))?;
            tracing::info!(
                "wrote sample `{sample}` ({} views) to `{}` ({} bytes)",
                s.views.len(),
                out.display(),
                bytes.len()
            );
            Ok(())
        }
    }
}
