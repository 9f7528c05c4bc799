//! `bench`'s params: a network (`model: student` by default, or `pi3`) with exactly its own
//! keys, where it runs, and what is timed.

use pipeline::params::{self, Branch, ParamMap};
use pipeline::stage::ParamError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::io::resolution::Resolution;
use crate::models::spec::{NetRun, Network, Pi3Weights, StudentWeights};
use crate::models::Model;

/// What is timed, whatever the network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Timing {
    /// View counts N. Default [2, 8, 32] (the paper adds 64 and 128 on a GPU).
    pub views: Vec<usize>,
    /// Input `WxH`, multiples of 14 (a budget depends on images, which a benchmark does not
    /// have). Default `518x224`.
    pub resolution: Resolution,
    /// Timed passes per N (after one warm-up pass). Default 3.
    pub repeats: usize,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            views: vec![2, 8, 32],
            resolution: Resolution::Fixed {
                width: 518,
                height: 224,
            },
            repeats: 3,
        }
    }
}

/// Params of `bench`.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchParams {
    pub net: Network,
    pub run: NetRun,
    pub timing: Timing,
    /// The input size (`timing.resolution`, checked to be fixed).
    pub size: (usize, usize),
}

impl BenchParams {
    pub fn parse(v: Value) -> Result<BenchParams, ParamError> {
        let mut m = ParamMap::new(v)?;
        let tag: Model = m.take("model")?.unwrap_or(Model::Student);
        let takers = |k: &str| {
            let has = |names: Vec<String>| names.iter().any(|n| n == k);
            if has(params::property_names::<Pi3Weights>()) {
                Some("`model: pi3`".to_string())
            } else if has(params::property_names::<StudentWeights>()) {
                Some("`model: student`".to_string())
            } else {
                None
            }
        };
        let mut expected = vec!["model".to_string()];
        expected.extend(match tag {
            Model::Pi3 => params::property_names::<Pi3Weights>(),
            _ => params::property_names::<StudentWeights>(),
        });
        expected.extend(params::property_names::<NetRun>());
        expected.extend(params::property_names::<Timing>());
        let chosen = format!("model: {}", tag.as_str());
        m.check_keys(&chosen, takers, &expected)?;
        let net = Network::take(tag, &mut m)?;
        let run = NetRun::take(&mut m)?;
        let timing: Timing = m.take_part()?;
        if timing.views.is_empty() || timing.views.contains(&0) {
            return Err(ParamError::at(
                "views",
                "give at least one view count, each at least 1",
            ));
        }
        if timing.repeats == 0 {
            return Err(ParamError::at("repeats", "must be at least 1"));
        }
        let Resolution::Fixed { width, height } = timing.resolution else {
            return Err(ParamError::at(
                "resolution",
                "a fixed `WxH` (the pixel budget depends on images, which a benchmark does not have)",
            ));
        };
        m.deny_rest(&chosen, takers, &expected)?;
        Ok(BenchParams {
            net,
            run,
            timing,
            size: (width as usize, height as usize),
        })
    }

    /// The map the recipe would write, every default explicit.
    pub fn to_map(&self) -> Map<String, Value> {
        let mut out = Map::new();
        out.insert("model".into(), Value::from(self.net.model().as_str()));
        out.extend(self.net.to_map());
        for part in [
            serde_json::to_value(&self.run),
            serde_json::to_value(&self.timing),
        ] {
            if let Ok(Value::Object(m)) = part {
                out.extend(m);
            }
        }
        out
    }
}

impl Serialize for BenchParams {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_map().serialize(s)
    }
}

impl<'de> Deserialize<'de> for BenchParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<BenchParams, D::Error> {
        params::deserialize_with(d, BenchParams::parse)
    }
}

impl JsonSchema for BenchParams {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "BenchParams".into()
    }
    fn json_schema(g: &mut schemars::SchemaGenerator) -> schemars::Schema {
        let shared = [
            params::part_schema::<NetRun>(g),
            params::part_schema::<Timing>(g),
        ];
        params::tagged_schema(
            "model",
            Some("student"),
            &shared,
            &[
                Branch {
                    tag: "student",
                    doc: "the `student` input (a `train` stage), a `checkpoint`, or an untrained `preset`; the default",
                    parts: vec![params::part_schema::<StudentWeights>(g)],
                },
                Branch {
                    tag: "pi3",
                    doc: "pi3 with the user's released `weights`",
                    parts: vec![params::part_schema::<Pi3Weights>(g)],
                },
            ],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn each_model_takes_its_own_keys() {
        let p = BenchParams::parse(json!({"preset": "tiny", "views": [2]})).unwrap();
        assert_eq!(p.net.model(), Model::Student);
        assert_eq!(p.size, (518, 224));
        let e = BenchParams::parse(json!({"model": "pi3"})).unwrap_err();
        assert_eq!(e.path, ["weights"]);
        let e = BenchParams::parse(json!({"model": "pi3", "weights": "w", "preset": "tiny"}))
            .unwrap_err();
        assert_eq!(e.path, ["preset"]);
        assert!(e.msg.contains("`model: student`"), "{}", e.msg);
        let e = BenchParams::parse(json!({"model": "ground_truth"})).unwrap_err();
        assert_eq!(e.path, ["model"]);
        let e = BenchParams::parse(json!({"resolution": "budget"})).unwrap_err();
        assert_eq!(e.path, ["resolution"]);
        let e = BenchParams::parse(json!({"views": []})).unwrap_err();
        assert_eq!(e.path, ["views"]);
        let back = serde_json::to_value(&p).unwrap();
        assert_eq!(BenchParams::parse(back).unwrap(), p);
    }
}
