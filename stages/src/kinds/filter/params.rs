//! `filter`'s params: the confidence threshold, the window, and the edge rule as a tagged
//! choice (`edge: depth` with `rtol`, `edge: depth_normal` with `rtol` and `normal_tol_deg`,
//! `edge: none`), read into `ott3r_geom`'s [`EdgeRule`], so a tolerance the chosen rule does
//! not use is an error naming it rather than a value silently ignored.

use ott3r_geom::edges::EdgeRule;
use pipeline::params::{self, Branch, ParamMap};
use pipeline::stage::ParamError;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// Which edges are removed from the confident pixels (the `edge` tag).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Edge {
    /// `(max z - min z) / z > rtol` over the window (the OTT3R reference).
    #[default]
    Depth,
    /// Depth edges that are also normal edges (> `normal_tol_deg`): pi3's `depth_normal_edge`.
    DepthNormal,
    /// Confidence only.
    None,
}

impl Edge {
    fn as_str(self) -> &'static str {
        match self {
            Edge::Depth => "depth",
            Edge::DepthNormal => "depth_normal",
            Edge::None => "none",
        }
    }
}

/// The keys every rule takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FilterShared {
    /// Keep pixels with sigmoid(conf) above this (0..1). Default 0.1.
    pub conf_threshold: f32,
    /// Odd window size of the edge test. Default 3.
    pub kernel: usize,
}

impl Default for FilterShared {
    fn default() -> Self {
        FilterShared {
            conf_threshold: 0.1,
            kernel: 3,
        }
    }
}

/// `edge: depth`'s tolerance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DepthTol {
    /// Relative depth tolerance of the edge test (unitless, per pixel step). Default 0.03.
    pub rtol: f32,
}

impl Default for DepthTol {
    fn default() -> Self {
        DepthTol { rtol: 0.03 }
    }
}

/// `edge: depth_normal`'s tolerances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DepthNormalTol {
    /// Relative depth tolerance of the edge test (unitless, per pixel step). Default 0.03.
    pub rtol: f32,
    /// Normal-angle tolerance in degrees. Default 5.
    pub normal_tol_deg: f32,
}

impl Default for DepthNormalTol {
    fn default() -> Self {
        DepthNormalTol {
            rtol: 0.03,
            normal_tol_deg: 5.0,
        }
    }
}

/// Params of `filter`.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterParams {
    pub conf_threshold: f32,
    pub kernel: usize,
    pub edge: EdgeRule,
}

impl FilterParams {
    pub fn parse(v: Value) -> Result<FilterParams, ParamError> {
        let mut m = ParamMap::new(v)?;
        let tag: Edge = m.take("edge")?.unwrap_or_default();
        let takers = |k: &str| match k {
            "rtol" => Some("`edge: depth` or `edge: depth_normal`".to_string()),
            "normal_tol_deg" => Some("`edge: depth_normal`".to_string()),
            _ => None,
        };
        let mut expected = vec!["edge".to_string()];
        expected.extend(params::property_names::<FilterShared>());
        expected.extend(match tag {
            Edge::Depth => params::property_names::<DepthTol>(),
            Edge::DepthNormal => params::property_names::<DepthNormalTol>(),
            Edge::None => Vec::new(),
        });
        let chosen = format!("edge: {}", tag.as_str());
        m.check_keys(&chosen, takers, &expected)?;
        let shared: FilterShared = m.take_part()?;
        let edge = match tag {
            Edge::Depth => {
                let t: DepthTol = m.take_part()?;
                EdgeRule::Depth { rtol: t.rtol }
            }
            Edge::DepthNormal => {
                let t: DepthNormalTol = m.take_part()?;
                EdgeRule::DepthNormal {
                    rtol: t.rtol,
                    normal_tol_deg: t.normal_tol_deg,
                }
            }
            Edge::None => EdgeRule::None,
        };
        m.deny_rest(&chosen, takers, &expected)?;
        let p = FilterParams {
            conf_threshold: shared.conf_threshold,
            kernel: shared.kernel,
            edge,
        };
        p.check()?;
        Ok(p)
    }

    /// The ranges no type says.
    pub fn check(&self) -> Result<(), ParamError> {
        if !(0.0..1.0).contains(&self.conf_threshold) {
            return Err(ParamError::at("conf_threshold", "must be in [0, 1)"));
        }
        let (rtol, normal) = match self.edge {
            EdgeRule::None => (None, None),
            EdgeRule::Depth { rtol } => (Some(rtol), None),
            EdgeRule::DepthNormal {
                rtol,
                normal_tol_deg,
            } => (Some(rtol), Some(normal_tol_deg)),
        };
        if rtol.is_some_and(|r| !(r > 0.0 && r.is_finite())) {
            return Err(ParamError::at("rtol", "must be a positive number"));
        }
        if normal.is_some_and(|n| !(n > 0.0 && n < 180.0)) {
            return Err(ParamError::at(
                "normal_tol_deg",
                "must be in (0, 180) degrees",
            ));
        }
        if self.kernel.is_multiple_of(2) || self.kernel > 15 {
            return Err(ParamError::at("kernel", "must be odd and at most 15"));
        }
        Ok(())
    }

    /// The rule's relative depth tolerance, if it has one.
    pub fn rtol(&self) -> Option<f32> {
        match self.edge {
            EdgeRule::None => None,
            EdgeRule::Depth { rtol } | EdgeRule::DepthNormal { rtol, .. } => Some(rtol),
        }
    }

    pub fn to_map(&self) -> Map<String, Value> {
        let mut out = Map::new();
        let (tag, tol) = match self.edge {
            EdgeRule::None => (Edge::None, Value::Null),
            EdgeRule::Depth { rtol } => (
                Edge::Depth,
                serde_json::to_value(DepthTol { rtol }).unwrap_or_default(),
            ),
            EdgeRule::DepthNormal {
                rtol,
                normal_tol_deg,
            } => (
                Edge::DepthNormal,
                serde_json::to_value(DepthNormalTol {
                    rtol,
                    normal_tol_deg,
                })
                .unwrap_or_default(),
            ),
        };
        out.insert("conf_threshold".into(), Value::from(self.conf_threshold));
        out.insert("edge".into(), Value::from(tag.as_str()));
        if let Value::Object(t) = tol {
            out.extend(t);
        }
        out.insert("kernel".into(), Value::from(self.kernel));
        out
    }
}

impl Serialize for FilterParams {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_map().serialize(s)
    }
}

impl<'de> Deserialize<'de> for FilterParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<FilterParams, D::Error> {
        params::deserialize_with(d, FilterParams::parse)
    }
}

impl JsonSchema for FilterParams {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "FilterParams".into()
    }
    fn json_schema(g: &mut schemars::SchemaGenerator) -> schemars::Schema {
        let shared = [params::part_schema::<FilterShared>(g)];
        params::tagged_schema(
            "edge",
            Some("depth"),
            &shared,
            &[
                Branch {
                    tag: "depth",
                    doc: "`(max z - min z) / z > rtol` over the window (the OTT3R reference); the default",
                    parts: vec![params::part_schema::<DepthTol>(g)],
                },
                Branch {
                    tag: "depth_normal",
                    doc: "depth edges that are also normal edges (> `normal_tol_deg`): pi3's `depth_normal_edge`",
                    parts: vec![params::part_schema::<DepthNormalTol>(g)],
                },
                Branch {
                    tag: "none",
                    doc: "confidence only",
                    parts: vec![],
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
    fn a_tolerance_of_another_rule_is_named() {
        let p = FilterParams::parse(json!({})).unwrap();
        assert_eq!(p.edge, EdgeRule::Depth { rtol: 0.03 });
        let p = FilterParams::parse(json!({"edge": "depth_normal", "normal_tol_deg": 10})).unwrap();
        assert_eq!(
            p.edge,
            EdgeRule::DepthNormal {
                rtol: 0.03,
                normal_tol_deg: 10.0
            }
        );
        let e = FilterParams::parse(json!({"edge": "depth", "normal_tol_deg": 10})).unwrap_err();
        assert_eq!(e.path, ["normal_tol_deg"]);
        assert_eq!(e.msg, "applies to `edge: depth_normal`, not `edge: depth`");
        let e = FilterParams::parse(json!({"edge": "none", "rtol": 0.1})).unwrap_err();
        assert_eq!(e.path, ["rtol"]);
        let e = FilterParams::parse(json!({"edge": "depth", "rtol": -1})).unwrap_err();
        assert_eq!(e.path, ["rtol"]);
        let back = serde_json::to_value(&p).unwrap();
        assert_eq!(FilterParams::parse(back).unwrap(), p);
    }
}
