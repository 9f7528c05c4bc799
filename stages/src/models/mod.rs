//! The networks the stage kinds run, as the kinds choose and load them: [`Model`] (the
//! `model:` param of `teacher` and `bench`), a student from a checkpoint, a `train` stage or
//! a preset ([`load_student_network`]), and pi3 on a sample's images ([`pi3`]). Built on
//! `ott3r_nn`; no stage kind lives here.

pub mod pi3;
pub mod refine;
pub mod spec;

use pipeline::stage::{Context, StageContext, StageError, StageResult};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::placement::Precision;

/// Which model produces the labels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Model {
    /// Metric depth + intrinsics + pose from the manifest (needs the `manifest` input).
    #[default]
    GroundTruth,
    /// The pi3 network with the weights named by `weights`.
    Pi3,
    /// A student: the one a `train` stage wrote (input `student`), or, without that input,
    /// an untrained `preset` (the baseline a trained student must beat).
    Student,
}

impl Model {
    pub fn as_str(self) -> &'static str {
        match self {
            Model::GroundTruth => "ground_truth",
            Model::Pi3 => "pi3",
            Model::Student => "student",
        }
    }
}

/// A student network for a stage: from `checkpoint` (a `student.safetensors` with its JSON
/// beside it or at `config`), else from the stage's `student` input (a `train` stage), else an
/// untrained `preset` initialised from the recipe seed exactly as `train` initialises it. The
/// weights load onto `device` in `precision` (see [`crate::placement::open`]).
pub fn load_student_network(
    ctx: &StageContext,
    checkpoint: Option<&str>,
    config: Option<&str>,
    preset: Option<&str>,
    device: &ott3r_nn::device::Device,
    precision: Precision,
) -> StageResult<ott3r_nn::Pi3> {
    let load = |cfg: &ott3r_nn::Pi3Config, weights: &std::path::Path| {
        ott3r_nn::load_pi3_with_dtype(cfg, weights, device, precision.dtype())
    };
    if checkpoint.is_some() && ctx.inputs.contains_key("student") {
        return Err(StageError::new(
            "model `student`: give the `student` input or `checkpoint`, not both",
        ));
    }
    if let Some(ck) = checkpoint {
        let weights = ctx.resolve(ck);
        let json = ctx.resolve(
            config
                .map(str::to_string)
                .unwrap_or_else(|| checkpoint_json(ck))
                .as_str(),
        );
        let at = || format!("student config `{}`", json.display());
        let text = std::fs::read_to_string(&json).with_context(at)?;
        let cfg = ott3r_nn::Pi3Config::from_json_str(&text).with_context(at)?;
        return load(&cfg, &weights)
            .with_context(|| format!("student checkpoint `{}`", weights.display()));
    }
    let tmp = std::env::temp_dir().join(format!(
        "ott3r-student-{}-{}.safetensors",
        std::process::id(),
        ctx.stage
    ));
    let cfg = if ctx.inputs.contains_key("student") {
        let ds = ctx.dataset("student")?;
        let get = |name: &str| -> StageResult<bytes::Bytes> {
            let key = format!("{}/{name}", ds.stage);
            ds.store().get(&key)?.ok_or_else(|| {
                StageError::new(format!(
                    "`{}` is missing: is `{}` a `train` stage?",
                    ds.store().display(&key),
                    ds.stage
                ))
            })
        };
        let cfg = ott3r_nn::Pi3Config::from_json_str(
            std::str::from_utf8(&get("student.json")?).map_err(StageError::from_source)?,
        )
        .map_err(StageError::from_source)?;
        std::fs::write(&tmp, get("student.safetensors")?).map_err(StageError::from_source)?;
        cfg
    } else {
        let name = preset.ok_or_else(|| StageError::new("model `student` needs the `student` input (a `train` stage), `checkpoint`, or an untrained `preset`"))?;
        let cfg = ott3r_nn::Pi3Config::preset(name)
            .ok_or_else(|| StageError::new(format!("unknown preset `{name}`")))?;
        let seed = crate::rng::derive_seed(ctx.seed.unwrap_or(0), "train-init", 0);
        ott3r_nn::train::Trainer::new(&cfg, ott3r_nn::train::TrainConfig::default(), seed)
            .save_weights(&tmp)
            .map_err(StageError::from_source)?;
        cfg
    };
    let m = load(&cfg, &tmp).map_err(StageError::from_source);
    let _ = std::fs::remove_file(&tmp);
    m
}

/// The config JSON a `train` stage writes beside its weights: `student.safetensors` ->
/// `student.json` (any `X.safetensors` -> `X.json`).
pub fn checkpoint_json(checkpoint: &str) -> String {
    match checkpoint.strip_suffix(".safetensors") {
        Some(stem) => format!("{stem}.json"),
        None => format!("{checkpoint}.json"),
    }
}
