//! A network as params choose it: which one ([`Network`]: pi3 with its weights, or a student
//! from a checkpoint, a `train` stage or a preset) and where it runs ([`NetRun`]: device and
//! precision). `teacher`, `bench` and `infer` read the same types, so a key means one thing
//! everywhere and each model takes exactly its own keys.

use pipeline::params::ParamMap;
use pipeline::stage::ParamError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Model;
use crate::placement::Precision;

/// The pi3 network: the user's released weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Pi3Weights {
    /// The model's `model.safetensors` (f32, f16 or bf16; the reference's key names). Its
    /// content is part of the fingerprint. Relative to the recipe. Nothing is downloaded.
    pub weights: String,
    /// A model config JSON (fields as in `tests/golden/pi3_tiny/config.json`; missing fields
    /// take the released values). Default: the released pi3.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
}

/// A student network: a `checkpoint`, else the stage's `student` input (a `train` stage), else
/// an untrained `preset` initialised from the recipe seed.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StudentWeights {
    /// Without a `student` input: a `student.safetensors` file a `train` stage wrote (copied
    /// anywhere), with its `student.json` beside it or named by `config`. Relative to the
    /// recipe; its content is part of the fingerprint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
    /// The JSON of a `checkpoint`. Default: beside it (`X.safetensors` -> `X.json`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config: Option<String>,
    /// Without a `student` input or `checkpoint`: the untrained preset, initialised from the
    /// recipe seed as `train` initialises it (the baseline a trained student must beat).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<StudentPreset>,
}

/// The student configurations a stage can build untrained.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, clap::ValueEnum,
)]
pub enum StudentPreset {
    /// 626k parameters: tests and smoke runs.
    #[serde(rename = "tiny")]
    #[value(name = "tiny")]
    Tiny,
    /// The paper's 102M student.
    #[serde(rename = "ott3r_small")]
    #[value(name = "ott3r_small")]
    Ott3rSmall,
    #[serde(rename = "ott3r_base")]
    #[value(name = "ott3r_base")]
    Ott3rBase,
}

impl StudentPreset {
    /// The name `ott3r_nn::Pi3Config::preset` knows it by.
    pub fn name(self) -> &'static str {
        match self {
            StudentPreset::Tiny => "tiny",
            StudentPreset::Ott3rSmall => "ott3r_small",
            StudentPreset::Ott3rBase => "ott3r_base",
        }
    }
}

/// Which network a stage runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Network {
    Pi3(Pi3Weights),
    Student(StudentWeights),
}

impl Network {
    pub fn model(&self) -> Model {
        match self {
            Network::Pi3(_) => Model::Pi3,
            Network::Student(_) => Model::Student,
        }
    }

    /// Reads the network of `model` (already taken from `m`): its own keys, checked.
    pub fn take(model: Model, m: &mut ParamMap) -> Result<Network, ParamError> {
        match model {
            Model::Pi3 => {
                if !m.has("weights") {
                    return Err(ParamError::at(
                        "weights",
                        "model `pi3` needs `weights:` (the released model.safetensors; nothing is downloaded)",
                    ));
                }
                Ok(Network::Pi3(m.take_part()?))
            }
            Model::Student => {
                let s: StudentWeights = m.take_part()?;
                if s.config.is_some() && s.checkpoint.is_none() {
                    return Err(ParamError::at(
                        "config",
                        "model `student`: `config` names the JSON of a `checkpoint`",
                    ));
                }
                if s.checkpoint.is_some() && s.preset.is_some() {
                    return Err(ParamError::at(
                        "preset",
                        "model `student`: give `checkpoint` (trained weights) or `preset` (untrained), not both",
                    ));
                }
                Ok(Network::Student(s))
            }
            Model::GroundTruth => Err(ParamError::at(
                "model",
                "`ground_truth` is not a network: `student` or `pi3`",
            )),
        }
    }

    /// The files it names whose content decides the output, as (the param, the path); all
    /// required.
    pub fn files(&self) -> Vec<(&'static str, String)> {
        match self {
            Network::Pi3(p) => std::iter::once(("weights", p.weights.clone()))
                .chain(p.config.clone().map(|c| ("config", c)))
                .collect(),
            Network::Student(s) => {
                let mut v = Vec::new();
                if let Some(c) = &s.checkpoint {
                    v.push(("checkpoint", c.clone()));
                    match &s.config {
                        Some(j) => v.push(("config", j.clone())),
                        // A checkpoint without `config` reads the `student.json` beside it.
                        None => v.push(("checkpoint config", super::checkpoint_json(c))),
                    }
                }
                v
            }
        }
    }

    /// Loads it onto `device` in `precision`: pi3 from its weights, a student from its
    /// checkpoint, the stage's `student` input or its preset ([`super::load_student_network`]).
    pub fn load(
        &self,
        ctx: &pipeline::stage::StageContext,
        device: &ott3r_nn::device::Device,
        precision: Precision,
    ) -> pipeline::stage::StageResult<ott3r_nn::Pi3> {
        match self {
            Network::Pi3(w) => super::pi3::load(
                w.config.as_deref().map(|c| ctx.resolve(c)).as_deref(),
                &ctx.resolve(&w.weights),
                device,
                precision.dtype(),
            ),
            Network::Student(s) => super::load_student_network(
                ctx,
                s.checkpoint.as_deref(),
                s.config.as_deref(),
                s.preset.map(|p| p.name()),
                device,
                precision,
            ),
        }
    }

    /// Its keys as the recipe writes them (for the stage's resolved params).
    pub fn to_map(&self) -> serde_json::Map<String, serde_json::Value> {
        let v = match self {
            Network::Pi3(p) => serde_json::to_value(p),
            Network::Student(s) => serde_json::to_value(s),
        };
        match v {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        }
    }
}

/// Where a network runs and in what dtype.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct NetRun {
    /// The device the network runs on: `cpu` (burn's `flex` backend), or in a `--features
    /// wgpu` build `wgpu`, `wgpu:N`, `wgpu:integrated:N`, `wgpu:cpu`, in a `--features cuda`
    /// build `cuda`, `cuda:N` (see `ott3r_nn::device`). Default `cpu`.
    pub device: String,
    /// `f32`, `bf16` or `f16`, the dtype of the weights and activations on the device
    /// (outputs come back as f32). A device without arithmetic in that dtype is an error when
    /// the model loads. Default `f32` (on CPUs bf16 is slower than f32).
    pub precision: Precision,
}

impl Default for NetRun {
    fn default() -> Self {
        NetRun {
            device: crate::placement::cpu(),
            precision: Precision::F32,
        }
    }
}

impl NetRun {
    /// Reads it from `m`, the device name checked (the adapter is opened when the model loads).
    pub fn take(m: &mut ParamMap) -> Result<NetRun, ParamError> {
        let run: NetRun = m.take_part()?;
        crate::placement::check_device_name(&run.device)
            .map_err(|e| ParamError::at("device", e.to_string()))?;
        Ok(run)
    }
}
