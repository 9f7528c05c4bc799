//! The input size of a model: pi3's pixel budget or a fixed `WxH`, as a recipe's `resolution`
//! param writes it (`budget`, `budget:N`, `518x224`) and as the preprocessing uses it. The type
//! reads and writes its own text ([`FromStr`], serde, JSON Schema), so a stage holds a checked
//! `Resolution`, never the string.

use std::fmt;
use std::str::FromStr;

/// Default pixel budget `L` of the reference loader.
pub const PI3_PIXEL_BUDGET: u64 = 255_000;

/// ViT patch size of the pi3 encoder; target sides are multiples of it.
pub const PI3_PATCH: u32 = 14;

/// Target size `(width, height)` that the reference loader picks for an image of `w0 × h0`
/// under a pixel budget `budget`, with sides in multiples of `patch` (14 for pi3).
///
/// The rule, evaluated in f64 in the same order as the Python reference so that every rounding
/// decision agrees with it:
/// - `s = √(budget / (w0·h0))`; `s` may exceed 1, so small images are upscaled.
/// - `Wt = w0·s`, `Ht = h0·s`.
/// - `k = round(Wt / patch)`, `m = round(Ht / patch)` with Python's `round` (ties to even).
/// - While `(patch·k)·(patch·m) > budget`: if `k/m > Wt/Ht` then `k -= 1`, else `m -= 1`.
/// - Result `(patch·max(1, k), patch·max(1, m))`.
///
/// The final `max(1, ·)` means a very elongated image can exceed the budget (its short side
/// still gets one patch). A zero-area input has no defined scale and yields one patch each way.
pub fn budget_target_size(w0: u32, h0: u32, budget: u64, patch: u32) -> (u32, u32) {
    let p = u64::from(patch.max(1));
    let area = u64::from(w0) * u64::from(h0);
    if area == 0 {
        return (p as u32, p as u32);
    }
    let s = (budget as f64 / area as f64).sqrt();
    let wt = f64::from(w0) * s;
    let ht = f64::from(h0) * s;
    let pf = p as f64;
    // Non-negative and finite, so the casts cannot wrap.
    let mut k = (wt / pf).round_ties_even() as u64;
    let mut m = (ht / pf).round_ties_even() as u64;
    // The product is zero (loop exits) before either factor can reach zero and divide by it.
    while (p * k) * (p * m) > budget {
        if k as f64 / m as f64 > wt / ht {
            k -= 1;
        } else {
            m -= 1;
        }
    }
    let side = |n: u64| u32::try_from(p * n.max(1)).unwrap_or(u32::MAX);
    (side(k), side(m))
}

/// How the common input size of a set of views is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resolution {
    /// The reference loader's rule ([`budget_target_size`]) applied to the first view.
    Budget { pixels: u64 },
    /// An explicit size; both sides must be positive multiples of [`PI3_PATCH`].
    Fixed { width: u32, height: u32 },
}

/// Why a resolution setting is refused: the text does not parse (the `resolution` param) or
/// the size cannot be a model input ([`Resolution::validate`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResolutionError {
    #[error("pixel budget must be positive")]
    ZeroBudget,
    #[error("fixed resolution {width}x{height}: {side} {value} is not a positive multiple of the {patch}-pixel patch", patch = PI3_PATCH)]
    NotPatchMultiple {
        width: u32,
        height: u32,
        side: &'static str,
        value: u32,
    },
    /// `budget:N` with an `N` that is not a count.
    #[error("`{text}`: `{count}` is not a pixel count")]
    NotAPixelCount { text: String, count: String },
    /// `WxH` with a side that is not a number.
    #[error("`{text}`: `{side}` is not a number")]
    NotANumber { text: String, side: String },
    #[error("`{0}`: expected `budget`, `budget:N` or `WxH` (e.g. `518x224`)")]
    Unknown(String),
}

impl Default for Resolution {
    fn default() -> Self {
        Resolution::Budget {
            pixels: PI3_PIXEL_BUDGET,
        }
    }
}

impl Resolution {
    /// Checks that the setting can produce a model input: a fixed size must have positive sides
    /// that are multiples of the 14-pixel patch, since the encoder's patch embedding tiles the
    /// image exactly; a budget must be positive.
    pub fn validate(&self) -> Result<(), ResolutionError> {
        match *self {
            Resolution::Budget { pixels } => {
                if pixels == 0 {
                    return Err(ResolutionError::ZeroBudget);
                }
            }
            Resolution::Fixed { width, height } => {
                for (side, value) in [("width", width), ("height", height)] {
                    if value == 0 || value % PI3_PATCH != 0 {
                        return Err(ResolutionError::NotPatchMultiple {
                            width,
                            height,
                            side,
                            value,
                        });
                    }
                }
            }
        }
        Ok(())
    }

    /// Target `(width, height)` for a set of views whose **first** view is `w0 × h0`; the other
    /// views' sizes play no part (they are stretched to this size).
    pub fn target_size(&self, w0: u32, h0: u32) -> Result<(u32, u32), ResolutionError> {
        self.validate()?;
        Ok(match *self {
            Resolution::Budget { pixels } => budget_target_size(w0, h0, pixels, PI3_PATCH),
            Resolution::Fixed { width, height } => (width, height),
        })
    }
}

impl FromStr for Resolution {
    type Err = ResolutionError;
    /// `budget` (pi3's 255,000 pixels), `budget:N`, or `WxH` (`518x224`), checked
    /// ([`Resolution::validate`]).
    fn from_str(s: &str) -> Result<Resolution, ResolutionError> {
        let s = s.trim();
        let r = if s == "budget" {
            Resolution::Budget {
                pixels: PI3_PIXEL_BUDGET,
            }
        } else if let Some(n) = s.strip_prefix("budget:") {
            Resolution::Budget {
                pixels: n
                    .trim()
                    .parse()
                    .map_err(|_| ResolutionError::NotAPixelCount {
                        text: s.to_string(),
                        count: n.to_string(),
                    })?,
            }
        } else if let Some((w, h)) = s.split_once(['x', 'X']) {
            let p = |v: &str| {
                v.trim()
                    .parse::<u32>()
                    .map_err(|_| ResolutionError::NotANumber {
                        text: s.to_string(),
                        side: v.to_string(),
                    })
            };
            Resolution::Fixed {
                width: p(w)?,
                height: p(h)?,
            }
        } else {
            return Err(ResolutionError::Unknown(s.to_string()));
        };
        r.validate()?;
        Ok(r)
    }
}

impl fmt::Display for Resolution {
    /// The text [`FromStr`] reads back: `budget` for pi3's own budget.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Resolution::Budget {
                pixels: PI3_PIXEL_BUDGET,
            } => write!(f, "budget"),
            Resolution::Budget { pixels } => write!(f, "budget:{pixels}"),
            Resolution::Fixed { width, height } => write!(f, "{width}x{height}"),
        }
    }
}

impl serde::Serialize for Resolution {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Resolution {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Resolution, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

impl schemars::JsonSchema for Resolution {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Resolution".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "type": "string",
            "pattern": "^\\s*(budget(:\\s*[0-9]+)?|[0-9]+\\s*[xX]\\s*[0-9]+)\\s*$",
            "description": "`budget` (pi3's 255,000-pixel rule), `budget:N`, or `WxH` in multiples of 14 (`518x224`)",
            "examples": ["budget", "518x224"]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_reads_back() {
        for s in ["budget", "budget:1000", "518x224"] {
            let r: Resolution = s.parse().unwrap();
            assert_eq!(r.to_string(), s);
            let json = serde_json::to_value(r).unwrap();
            assert_eq!(serde_json::from_value::<Resolution>(json).unwrap(), r);
        }
        assert_eq!(
            " 28 X 14 ".parse::<Resolution>().unwrap(),
            Resolution::Fixed {
                width: 28,
                height: 14
            }
        );
        let e = serde_json::from_value::<Resolution>(serde_json::json!("225x168")).unwrap_err();
        assert!(
            e.to_string().contains("multiple of the 14-pixel patch"),
            "{e}"
        );
        assert!("wide".parse::<Resolution>().is_err());
        assert!("budget:many".parse::<Resolution>().is_err());
    }
}
