//! `teacher`'s params: a model (`ground_truth`, or a network with where it runs and how it
//! labels) and the keys every model takes. The recipe writes them flat (`model: pi3` beside
//! `weights:`); [`TeacherParams::parse`] reads them into types that hold only what the model
//! takes, naming a key another model takes as such.

use pipeline::params::{self, Branch, ParamMap};
use pipeline::stage::ParamError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::io::resolution::Resolution;
use crate::models::refine::PoseRefine;
use crate::models::spec::{NetRun, Network, Pi3Weights, StudentWeights};
use crate::models::Model;
use crate::tables::manifest::OnError;

/// The keys every model takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherCommon {
    /// `fail` (default): a view whose image or depth map cannot be read fails the stage,
    /// naming the file. `skip`: its sample is left out and listed in the `rejected` output
    /// with the reason; the other samples are labelled.
    pub on_error: OnError,
    /// Samples per part (the unit of resume and sharding). Default 8.
    pub samples_per_part: usize,
    /// The networks: pi3's 255,000-pixel rule (`budget`, size from the first view), `budget:N`,
    /// or a fixed `WxH` in multiples of 14 (the OTT3R pipeline uses `518x224`). Default
    /// `budget`. ground_truth: the same choices; the depth maps and intrinsics are resampled
    /// onto the stretched image's pixels (edge-aware, `ott3r_geom::resample`), so a
    /// ground-truth cache lines up with a pi3 cache of the same samples. Default for
    /// ground_truth: the depth maps' own size (not trainable unless it is a multiple of 14).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resolution: Option<Resolution>,
    /// Only the samples for which this SQL predicate over the samples table holds (e.g.
    /// `split = 'test'`: a student scored on the test split need not label the training
    /// samples). Default: every sample.
    #[serde(rename = "where", skip_serializing_if = "Option::is_none")]
    pub where_: Option<String>,
}

impl Default for TeacherCommon {
    fn default() -> Self {
        TeacherCommon {
            on_error: OnError::Fail,
            samples_per_part: 8,
            resolution: None,
            where_: None,
        }
    }
}

/// How a network labels a part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Labelling {
    /// Samples per forward pass. Default 1.
    pub batch_size: usize,
    /// `none` (the camera head's poses, as the paper) or `photometric`: each sample's
    /// consecutive views aligned by direct photometric alignment of the predicted point maps
    /// (Gauss-Newton on SE(3), 3-level pyramid, Huber), from the head's relative motion and
    /// from none, the better fit kept; for views that overlap in order (a video, photos taken
    /// in order). A departure from the paper
    /// (docs/results/2026-12-24-7scenes-photometric-pose.md). Default `none`.
    #[serde(skip_serializing_if = "PoseRefine::is_none")]
    pub pose_refine: PoseRefine,
}

impl Default for Labelling {
    fn default() -> Self {
        Labelling {
            batch_size: 1,
            pose_refine: PoseRefine::None,
        }
    }
}

/// Where the labels come from.
#[derive(Debug, Clone, PartialEq)]
pub enum TeacherModel {
    /// The manifest's metric depth, intrinsics and camera-to-world poses.
    GroundTruth,
    /// A network on the sample's images.
    Net {
        net: Network,
        run: NetRun,
        labelling: Labelling,
    },
}

impl TeacherModel {
    pub fn model(&self) -> Model {
        match self {
            TeacherModel::GroundTruth => Model::GroundTruth,
            TeacherModel::Net { net, .. } => net.model(),
        }
    }
}

/// Params of `teacher`.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherParams {
    pub model: TeacherModel,
    pub common: TeacherCommon,
}

/// The models that take `key`, as an error names them; `None` for a key no model takes.
fn takers(key: &str) -> Option<String> {
    let has = |names: Vec<String>| names.iter().any(|n| n == key);
    let net = has(params::property_names::<NetRun>()) || has(params::property_names::<Labelling>());
    let pi3 = net || has(params::property_names::<Pi3Weights>());
    let student = net || has(params::property_names::<StudentWeights>());
    match (pi3, student) {
        (true, true) => Some("the networks (`model: pi3` or `student`)".into()),
        (true, false) => Some("`model: pi3`".into()),
        (false, true) => Some("`model: student`".into()),
        (false, false) => None,
    }
}

impl TeacherParams {
    /// Reads the recipe's map (see the module doc).
    pub fn parse(v: Value) -> Result<TeacherParams, ParamError> {
        let mut m = ParamMap::new(v)?;
        let tag: Model = m.take("model")?.unwrap_or_default();
        let chosen = format!("model: {}", tag.as_str());
        if tag == Model::GroundTruth {
            ground_truth_runs_no_network(&mut m)?;
        }
        m.check_keys(&chosen, takers, &expected(tag))?;
        let common: TeacherCommon = m.take_part()?;
        if common.samples_per_part == 0 {
            return Err(ParamError::at("samples_per_part", "must be at least 1"));
        }
        let model = match tag {
            Model::GroundTruth => TeacherModel::GroundTruth,
            net => {
                let net = Network::take(net, &mut m)?;
                let run = NetRun::take(&mut m)?;
                let labelling: Labelling = m.take_part()?;
                if labelling.batch_size == 0 {
                    return Err(ParamError::at("batch_size", "must be at least 1"));
                }
                TeacherModel::Net {
                    net,
                    run,
                    labelling,
                }
            }
        };
        m.deny_rest(&chosen, takers, &expected(tag))?;
        Ok(TeacherParams { model, common })
    }

    /// The map the recipe would write for these params, every default explicit (the
    /// fingerprint's record of them).
    pub fn to_map(&self) -> Map<String, Value> {
        let mut out = Map::new();
        out.insert("model".into(), Value::from(self.model.model().as_str()));
        merge(&mut out, &self.common);
        if let TeacherModel::Net {
            net,
            run,
            labelling,
        } = &self.model
        {
            out.extend(net.to_map());
            merge(&mut out, run);
            merge(&mut out, labelling);
        }
        out
    }
}

/// Ground truth runs no network: the network keys are accepted only at the values that do
/// nothing (`device: cpu`, `precision: f32`, `batch_size: 1`, `pose_refine: none`), so a recipe that switches
/// its `model:` need not delete them, and any other value is an error naming the key.
fn ground_truth_runs_no_network(m: &mut ParamMap) -> Result<(), ParamError> {
    let run: NetRun = m.take_part()?;
    let labelling: Labelling = m.take_part()?;
    let defaults = (NetRun::default(), Labelling::default());
    let refused = if run.device != defaults.0.device {
        Some("device")
    } else if run.precision != defaults.0.precision {
        Some("precision")
    } else if labelling.pose_refine != defaults.1.pose_refine {
        Some("pose_refine")
    } else if labelling.batch_size != defaults.1.batch_size {
        Some("batch_size")
    } else {
        None
    };
    match refused {
        Some(k) => Err(ParamError::at(
            k,
            "applies to the networks (`model: pi3` or `student`); ground truth runs no model",
        )),
        None => Ok(()),
    }
}

/// The keys model `tag` takes.
fn expected(tag: Model) -> Vec<String> {
    let mut v = vec!["model".to_string()];
    v.extend(params::property_names::<TeacherCommon>());
    match tag {
        Model::GroundTruth => {}
        Model::Pi3 => v.extend(params::property_names::<Pi3Weights>()),
        Model::Student => v.extend(params::property_names::<StudentWeights>()),
    }
    if tag != Model::GroundTruth {
        v.extend(params::property_names::<NetRun>());
        v.extend(params::property_names::<Labelling>());
    }
    v
}

fn merge<T: Serialize>(out: &mut Map<String, Value>, part: &T) {
    if let Ok(Value::Object(m)) = serde_json::to_value(part) {
        out.extend(m);
    }
}

impl Serialize for TeacherParams {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_map().serialize(s)
    }
}

impl<'de> Deserialize<'de> for TeacherParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<TeacherParams, D::Error> {
        params::deserialize_with(d, TeacherParams::parse)
    }
}

impl JsonSchema for TeacherParams {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "TeacherParams".into()
    }
    fn json_schema(g: &mut schemars::SchemaGenerator) -> schemars::Schema {
        let common = params::part_schema::<TeacherCommon>(g);
        let mut pi3 = vec![params::part_schema::<Pi3Weights>(g)];
        let mut student = vec![params::part_schema::<StudentWeights>(g)];
        for parts in [&mut pi3, &mut student] {
            parts.push(params::part_schema::<NetRun>(g));
            parts.push(params::part_schema::<Labelling>(g));
        }
        params::tagged_schema(
            "model",
            Some("ground_truth"),
            &[common],
            &[
                Branch {
                    tag: "ground_truth",
                    doc: "the manifest's depth, intrinsics and camera-to-world poses (needs the `manifest` input); the default",
                    parts: vec![],
                },
                Branch {
                    tag: "pi3",
                    doc: "the pi3 network with the user's released `weights`",
                    parts: pi3,
                },
                Branch {
                    tag: "student",
                    doc: "a student: the `student` input (a `train` stage), a `checkpoint`, or an untrained `preset`",
                    parts: student,
                },
            ],
        )
    }
}

#[cfg(test)]
mod tests_support {
    use pipeline::stage::{ParamError, TypedStage};

    use super::TeacherParams;
    use crate::kinds::teacher::Teacher;

    /// The teacher the engine would configure from the recipe map `v`.
    pub fn teacher(v: serde_json::Value) -> Result<Teacher, ParamError> {
        <Teacher as TypedStage>::parse_params(v).and_then(<Teacher as TypedStage>::new)
    }

    #[test]
    fn ground_truth_takes_a_resolution_param() {
        assert!(
            teacher(serde_json::json!({"model": "ground_truth", "resolution": "224x168"})).is_ok()
        );
        let e = teacher(serde_json::json!({"model": "ground_truth", "resolution": "225x168"}))
            .err()
            .expect("not a multiple of 14");
        assert_eq!(e.path, vec!["resolution".to_string()]);
    }

    #[test]
    fn the_reference_lists_each_param_with_the_models_that_take_it() {
        let mut r = pipeline::stage::Registry::default();
        r.register::<Teacher>();
        let params = pipeline::kind_doc::params(r.get("teacher").unwrap());
        let get = |n: &str| {
            params
                .iter()
                .find(|p| p.name == n)
                .unwrap_or_else(|| panic!("{n}"))
        };
        assert_eq!(params[0].name, "model");
        assert_eq!(params[0].ty, r#"one of "ground_truth", "pi3", "student""#);
        assert_eq!(params[0].default.as_deref(), Some(r#""ground_truth""#));
        assert!(get("on_error").applies.is_empty());
        assert_eq!(get("weights").applies, ["model: pi3"]);
        assert!(get("weights").required);
        assert_eq!(get("preset").applies, ["model: student"]);
        assert_eq!(get("device").applies, ["model: pi3", "model: student"]);
        assert_eq!(params.iter().filter(|p| p.name == "config").count(), 1);
    }

    #[test]
    fn params_serialize_back_to_what_parses_them() {
        for v in [
            serde_json::json!({"model": "pi3", "weights": "w", "config": "c.json", "device": "cpu", "batch_size": 2}),
            serde_json::json!({"model": "student", "preset": "tiny", "pose_refine": "photometric", "where": "split = 'test'"}),
            serde_json::json!({"resolution": "112x84", "samples_per_part": 3}),
        ] {
            let p = TeacherParams::parse(v.clone()).unwrap();
            let back = serde_json::to_value(&p).unwrap();
            assert_eq!(TeacherParams::parse(back).unwrap(), p, "{v}");
        }
    }
}

#[cfg(test)]
mod device_param_tests {
    use super::tests_support::teacher;
    use pipeline::stage::ParamError;
    use serde_json::json;

    use super::TeacherParams;
    use crate::kinds::teacher::Teacher;

    fn pi3_on(device: &str) -> Result<Teacher, ParamError> {
        teacher(json!({"model": "pi3", "weights": "model.safetensors", "device": device}))
    }

    #[test]
    // `cfg!` asserts: what the build accepts depends on its features.
    #[allow(clippy::assertions_on_constants)]
    fn device_names_are_checked_when_the_recipe_is_read() {
        assert!(pi3_on("cpu").is_ok());
        let e = pi3_on("gpu").err().expect("unknown device");
        assert_eq!(e.path, vec!["device".to_string()]);
        assert!(
            e.msg.contains("unknown device `gpu`") && e.msg.contains("`cpu`"),
            "{}",
            e.msg
        );
        // Precision is a closed set: serde rejects the rest when the recipe is read.
        let e = serde_json::from_value::<TeacherParams>(
            json!({"model": "pi3", "weights": "w", "precision": "fp8"}),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("fp8") && e.to_string().contains("bf16"),
            "{e}"
        );
        assert!(teacher(json!({"model": "pi3", "weights": "w", "precision": "bf16"})).is_ok());
        // A student runs where it is told too; ground truth runs no network.
        assert_eq!(
            teacher(json!({"model": "student", "preset": "tiny", "device": "tpu"}))
                .err()
                .expect("unknown device")
                .path,
            vec!["device".to_string()]
        );
        assert!(
            teacher(json!({"model": "student", "preset": "tiny", "precision": "bf16"})).is_ok()
        );
        for (k, v) in [("device", "wgpu"), ("precision", "bf16")] {
            let e = teacher(json!({"model": "ground_truth", k: v}))
                .err()
                .expect("ground truth has no device");
            assert_eq!(e.path, vec![k.to_string()]);
        }
        // `wgpu` and `cuda` are accepted exactly when the binary carries the feature.
        match pi3_on("wgpu") {
            Ok(_) => assert!(cfg!(feature = "wgpu")),
            Err(e) => {
                assert!(!cfg!(feature = "wgpu"));
                assert!(e.msg.contains("--features wgpu"), "{}", e.msg);
            }
        }
        match pi3_on("cuda:1") {
            Ok(_) => assert!(cfg!(feature = "cuda")),
            Err(e) => {
                assert!(!cfg!(feature = "cuda"));
                assert!(e.msg.contains("--features cuda"), "{}", e.msg);
            }
        }
    }
}

#[cfg(test)]
mod model_param_tests {
    use super::tests_support::teacher;
    use serde_json::json;

    /// A field of another model is refused, naming the field, rather than silently ignored.
    #[test]
    fn a_param_of_another_model_is_refused_by_name() {
        for (v, key) in [
            (
                json!({"model": "ground_truth", "weights": "w.safetensors"}),
                "weights",
            ),
            (json!({"model": "ground_truth", "preset": "tiny"}), "preset"),
            (
                json!({"model": "ground_truth", "checkpoint": "s.safetensors"}),
                "checkpoint",
            ),
            (
                json!({"model": "ground_truth", "precision": "bf16"}),
                "precision",
            ),
            (
                json!({"model": "pi3", "weights": "w.safetensors", "preset": "tiny"}),
                "preset",
            ),
            (
                json!({"model": "pi3", "weights": "w", "checkpoint": "s"}),
                "checkpoint",
            ),
            (
                json!({"model": "student", "weights": "w.safetensors"}),
                "weights",
            ),
            (
                json!({"model": "ground_truth", "pose_refine": "photometric"}),
                "pose_refine",
            ),
        ] {
            let Err(e) = teacher(v.clone()) else {
                panic!("{v} was accepted");
            };
            assert_eq!(e.path, [key], "{v}: {}", e.msg);
        }
        for ok in [
            json!({"model": "ground_truth", "resolution": "112x84"}),
            json!({"model": "student", "preset": "tiny", "pose_refine": "photometric"}),
            json!({"model": "pi3", "weights": "w.safetensors", "batch_size": 2}),
            json!({"model": "ground_truth", "pose_refine": "none"}),
        ] {
            assert!(teacher(ok.clone()).is_ok(), "{ok}");
        }
    }
}
