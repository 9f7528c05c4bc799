//! Hyperparameters of Pi3 and of its building blocks.
//!
//! The JSON layout follows the golden `config.json` blocks (`tiny` and
//! `full_size_released_checkpoint`), so either block deserializes directly. Every field, at any
//! depth, is optional and defaults to the released Pi3 checkpoint's value: deserializing merges
//! the given JSON over the serialized [`Pi3Config::pi3`] (role-specific defaults, e.g. qk-norm on
//! in the decoder only, cannot be expressed with per-field `serde(default)`). Unknown fields (the
//! golden file's descriptive strings) are ignored.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// Error building a [`Pi3Config`].
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid config {path}: {reason}")]
    Invalid {
        path: std::path::PathBuf,
        reason: String,
    },
}

/// Why a [`Pi3Config`] is refused: JSON that does not describe one, or an architecture whose
/// sizes do not fit together ([`Pi3Config::validate`]).
#[derive(Debug, thiserror::Error)]
pub enum Pi3ConfigError {
    /// [`Pi3Config::from_json_str`]: the text does not parse into a config (the message of a
    /// refused architecture comes through serde's).
    #[error("{0}")]
    Json(#[source] serde_json::Error),
    #[error("Pi3 config must be a JSON object")]
    NotAnObject,
    /// One section (`encoder`, `decoder`, ...) does not deserialize.
    #[error("{section}: {source}")]
    Section {
        section: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("{stack}: embed_dim and num_heads must be > 0")]
    ZeroWidth { stack: &'static str },
    #[error("{stack}: embed_dim {embed_dim} not divisible by num_heads {num_heads}")]
    HeadsDoNotDivide {
        stack: &'static str,
        embed_dim: usize,
        num_heads: usize,
    },
    #[error("decoder depth {0} < 2: the output concatenates the last two blocks")]
    ShallowDecoder(usize),
    #[error("head_decoders.in_dim {in_dim} must be 2 × decoder embed_dim = {expected}")]
    HeadInput { in_dim: usize, expected: usize },
    #[error("camera_head.dim {dim} must equal head_decoders.camera_out_dim {camera_out_dim}")]
    CameraWidth { dim: usize, camera_out_dim: usize },
    #[error("{stack}: head_dim {head_dim} must be a multiple of 4 for 2D RoPE")]
    RopeHeadDim {
        stack: &'static str,
        head_dim: usize,
    },
    #[error("patch_size must be > 0")]
    ZeroPatch,
}

/// A pre-norm transformer block stack: `x += ls1 ⊙ Attn(LN1(x)); x += ls2 ⊙ MLP(LN2(x))`.
///
/// Shared by the ViT encoder, the frame/global decoder and the head decoders; they differ only in
/// these flags. Attention uses `num_heads × head_dim` inner channels (`qkv`: C → 3·H·d,
/// `proj`: H·d → C), the MLP is `fc1` C → hidden, exact GELU, `fc2` hidden → C.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockStackConfig {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// Per-head width; `None` means `embed_dim / num_heads`.
    #[serde(default)]
    pub head_dim: Option<usize>,
    pub mlp_ratio: f64,
    /// MLP hidden width; `None` means `round(embed_dim · mlp_ratio)`.
    #[serde(default)]
    pub mlp_hidden_dim: Option<usize>,
    pub qkv_bias: bool,
    pub proj_bias: bool,
    pub ffn_bias: bool,
    /// Per-head LayerNorm over head_dim on q and k (weights shared across heads).
    pub qk_norm: bool,
    pub qk_norm_eps: f64,
    /// Per-channel LayerScale γ after attention and MLP.
    pub layer_scale: bool,
    /// Initial γ value for freshly initialised (untrained) modules.
    pub layer_scale_init: f64,
    /// Epsilon of the pre-norm LayerNorms.
    pub norm_eps: f64,
}

impl BlockStackConfig {
    /// Per-head width.
    pub fn head_dim(&self) -> usize {
        self.head_dim.unwrap_or(self.embed_dim / self.num_heads)
    }
    /// Attention inner width `num_heads · head_dim`.
    pub fn inner_dim(&self) -> usize {
        self.num_heads * self.head_dim()
    }
    /// MLP hidden width.
    pub fn mlp_hidden_dim(&self) -> usize {
        self.mlp_hidden_dim
            .unwrap_or((self.embed_dim as f64 * self.mlp_ratio).round() as usize)
    }

    /// The same config with `head_dim` and `mlp_hidden_dim` made explicit.
    pub fn resolved(&self) -> Self {
        Self {
            head_dim: Some(self.head_dim()),
            mlp_hidden_dim: Some(self.mlp_hidden_dim()),
            ..self.clone()
        }
    }

    /// Parameters of one block.
    pub fn block_params(&self) -> usize {
        let c = self.embed_dim;
        let i = self.inner_dim();
        let h = self.mlp_hidden_dim();
        let b = |on: bool, n: usize| if on { n } else { 0 };
        let norms = 2 * 2 * c;
        let attn = c * 3 * i + b(self.qkv_bias, 3 * i) + i * c + b(self.proj_bias, c);
        let qk = b(self.qk_norm, 2 * 2 * self.head_dim());
        let ls = b(self.layer_scale, 2 * c);
        let mlp = c * h + b(self.ffn_bias, h) + h * c + b(self.ffn_bias, c);
        norms + attn + qk + ls + mlp
    }

    fn validate(&self, stack: &'static str) -> Result<(), Pi3ConfigError> {
        if self.num_heads == 0 || self.embed_dim == 0 {
            return Err(Pi3ConfigError::ZeroWidth { stack });
        }
        if self.head_dim.is_none() && !self.embed_dim.is_multiple_of(self.num_heads) {
            return Err(Pi3ConfigError::HeadsDoNotDivide {
                stack,
                embed_dim: self.embed_dim,
                num_heads: self.num_heads,
            });
        }
        Ok(())
    }
}

/// DINOv2 ViT encoder with cls and register tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    #[serde(flatten)]
    pub blocks: BlockStackConfig,
    /// Stored position-embedding grid (rows, cols) = construction image size / patch.
    pub pos_embed_grid: [usize; 2],
    pub num_register_tokens: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            blocks: BlockStackConfig {
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                head_dim: None,
                mlp_ratio: 4.0,
                mlp_hidden_dim: None,
                qkv_bias: true,
                proj_bias: true,
                ffn_bias: true,
                qk_norm: false,
                qk_norm_eps: 1e-5,
                layer_scale: true,
                layer_scale_init: 1.0,
                norm_eps: 1e-6,
            },
            pos_embed_grid: [37, 37],
            num_register_tokens: 4,
        }
    }
}

/// Alternating frame/global decoder (block i even: frame attention, odd: global attention).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    #[serde(flatten)]
    pub blocks: BlockStackConfig,
    /// Learned register tokens prepended to every view.
    pub num_register_tokens: usize,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        Self {
            blocks: BlockStackConfig {
                embed_dim: 1024,
                depth: 36,
                num_heads: 16,
                head_dim: None,
                mlp_ratio: 4.0,
                mlp_hidden_dim: None,
                qkv_bias: true,
                proj_bias: true,
                ffn_bias: true,
                qk_norm: true,
                qk_norm_eps: 1e-5,
                layer_scale: true,
                layer_scale_init: 0.01,
                norm_eps: 1e-6,
            },
            num_register_tokens: 5,
        }
    }
}

/// 2D rotary position embedding.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeConfig {
    /// Frequency base (`rope100` → 100).
    pub base_freq: f64,
}

impl Default for RopeConfig {
    fn default() -> Self {
        Self { base_freq: 100.0 }
    }
}

/// The three head decoders (point, conf, camera): `projects` Linear(in_dim → embed_dim),
/// frame-attention blocks with RoPE, then `linear_out`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadDecoderConfig {
    #[serde(flatten)]
    pub blocks: BlockStackConfig,
    /// Input width = 2 × decoder width (last two decoder blocks concatenated).
    pub in_dim: usize,
    pub point_conf_out_dim: usize,
    pub camera_out_dim: usize,
}

impl Default for HeadDecoderConfig {
    fn default() -> Self {
        Self {
            blocks: BlockStackConfig {
                embed_dim: 1024,
                depth: 5,
                num_heads: 16,
                head_dim: None,
                mlp_ratio: 4.0,
                mlp_hidden_dim: None,
                qkv_bias: true,
                proj_bias: true,
                ffn_bias: true,
                qk_norm: false,
                qk_norm_eps: 1e-5,
                layer_scale: false,
                layer_scale_init: 1.0,
                norm_eps: 1e-6,
            },
            in_dim: 2048,
            point_conf_out_dim: 1024,
            camera_out_dim: 512,
        }
    }
}

/// Camera head: residual MLP blocks, mean pool, 2-layer MLP, `fc_t` (3) and `fc_rot` (9).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraHeadConfig {
    /// Width; must equal `head_decoders.camera_out_dim`.
    pub dim: usize,
    pub res_blocks: usize,
}

impl Default for CameraHeadConfig {
    fn default() -> Self {
        Self {
            dim: 512,
            res_blocks: 2,
        }
    }
}

/// ImageNet normalisation applied inside `forward`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageNormalization {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for ImageNormalization {
    fn default() -> Self {
        Self {
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }
}

/// Every hyperparameter of Pi3. `Default` = [`Pi3Config::pi3`] = the released checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "serde_json::Value")]
pub struct Pi3Config {
    pub patch_size: usize,
    pub encoder: EncoderConfig,
    pub decoder: DecoderConfig,
    pub rope: RopeConfig,
    pub head_decoders: HeadDecoderConfig,
    pub camera_head: CameraHeadConfig,
    pub image_normalization: ImageNormalization,
}

impl Default for Pi3Config {
    fn default() -> Self {
        Self {
            patch_size: 14,
            encoder: EncoderConfig::default(),
            decoder: DecoderConfig::default(),
            rope: RopeConfig::default(),
            head_decoders: HeadDecoderConfig::default(),
            camera_head: CameraHeadConfig::default(),
            image_normalization: ImageNormalization::default(),
        }
    }
}

impl Pi3Config {
    /// The released Pi3 model (ViT-L encoder, 36-block decoder, 958,696,732 parameters).
    pub fn pi3() -> Self {
        Self::default()
    }

    /// OTT3R's 102M student (`ott3r_base`): DINOv2/DUNE ViT-S/14 encoder (384-d, 12 layers,
    /// 6 heads, 4 registers), `encoder_proj` 384 -> 512, 12 alternating RoPE blocks (512-d,
    /// 8 heads, qk-norm, LayerScale 0.01, 5 registers), concat of the last two blocks (1024-d),
    /// point and confidence head decoders of 4 blocks at 512-d (output 512 per token before the
    /// pixel shuffle), camera head decoder of 4 blocks to 384-d and pi3's camera head at 384.
    pub fn ott3r_base() -> Self {
        Self::student(384, 12, 6, 512, 12, 8, 512, 4, 8, 512, 384)
    }

    /// The half-size ablation (`ott3r_small`, about 54M): the same ViT-S encoder, a 384-d
    /// decoder of 8 blocks (6 heads; no projection) and 384-d head decoders of 3 blocks. The
    /// paper gives only the size; these widths are our choice to reach it.
    pub fn ott3r_small() -> Self {
        Self::student(384, 12, 6, 384, 8, 6, 384, 3, 6, 384, 384)
    }

    /// A student that trains in minutes on 2 CPU cores (demo and tests): 96-d encoder of
    /// 4 layers, `encoder_proj` 96 -> 128, 128-d decoder of 4 blocks, 64-d head decoders of
    /// 2 blocks.
    pub fn student_tiny() -> Self {
        let mut c = Self::student(96, 4, 3, 128, 4, 4, 64, 2, 2, 64, 64);
        c.encoder.pos_embed_grid = [16, 16];
        c
    }

    /// The named presets: `pi3`, `ott3r_base`, `ott3r_small`, `tiny`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "pi3" => Some(Self::pi3()),
            "ott3r_base" => Some(Self::ott3r_base()),
            "ott3r_small" => Some(Self::ott3r_small()),
            "tiny" => Some(Self::student_tiny()),
            _ => None,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn student(
        enc_dim: usize,
        enc_depth: usize,
        enc_heads: usize,
        dec_dim: usize,
        dec_depth: usize,
        dec_heads: usize,
        head_dim_: usize,
        head_depth: usize,
        head_heads: usize,
        point_conf_out: usize,
        camera_out: usize,
    ) -> Self {
        let mut c = Self::pi3();
        c.encoder.blocks.embed_dim = enc_dim;
        c.encoder.blocks.depth = enc_depth;
        c.encoder.blocks.num_heads = enc_heads;
        // DINOv2 at 518 px: a 37 x 37 grid, resized to the input like pi3's.
        c.encoder.pos_embed_grid = [37, 37];
        c.encoder.num_register_tokens = 4;
        c.decoder.blocks.embed_dim = dec_dim;
        c.decoder.blocks.depth = dec_depth;
        c.decoder.blocks.num_heads = dec_heads;
        c.decoder.num_register_tokens = 5;
        c.head_decoders.blocks.embed_dim = head_dim_;
        c.head_decoders.blocks.depth = head_depth;
        c.head_decoders.blocks.num_heads = head_heads;
        c.head_decoders.in_dim = 2 * dec_dim;
        c.head_decoders.point_conf_out_dim = point_conf_out;
        c.head_decoders.camera_out_dim = camera_out;
        c.camera_head.dim = camera_out;
        c
    }

    /// Parse a JSON config (all fields optional) and validate it.
    pub fn from_json_str(s: &str) -> Result<Self, Pi3ConfigError> {
        serde_json::from_str(s).map_err(Pi3ConfigError::Json)
    }

    /// Read a config file. It may be a plain `Pi3Config` JSON, or a golden `config.json`, in
    /// which case its `tiny` block is used (see [`Pi3Config::from_golden_config`]).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let v = read_json(path)?;
        let v = v.get("tiny").cloned().unwrap_or(v);
        serde_json::from_value(v).map_err(|e| invalid(path, e.to_string()))
    }

    /// The `tiny` block of a golden `config.json` (e.g. `tests/golden/pi3_tiny/config.json`).
    pub fn from_golden_config(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let tiny = read_json(path)?
            .get("tiny")
            .cloned()
            .ok_or_else(|| invalid(path, "no `tiny` block".into()))?;
        serde_json::from_value(tiny).map_err(|e| invalid(path, e.to_string()))
    }

    /// The same config with every derived size (head_dim, mlp_hidden_dim) explicit, so two
    /// configs describing the same architecture compare equal.
    pub fn resolved(&self) -> Self {
        let mut c = self.clone();
        c.encoder.blocks = c.encoder.blocks.resolved();
        c.decoder.blocks = c.decoder.blocks.resolved();
        c.head_decoders.blocks = c.head_decoders.blocks.resolved();
        c
    }

    /// Check the cross-module constraints of the architecture.
    pub fn validate(&self) -> Result<(), Pi3ConfigError> {
        self.encoder.blocks.validate("encoder")?;
        self.decoder.blocks.validate("decoder")?;
        self.head_decoders.blocks.validate("head_decoders")?;
        if self.decoder.blocks.depth < 2 {
            return Err(Pi3ConfigError::ShallowDecoder(self.decoder.blocks.depth));
        }
        // Unequal encoder and decoder widths get an `encoder_proj` Linear (the students).
        let d = self.decoder.blocks.embed_dim;
        if self.head_decoders.in_dim != 2 * d {
            return Err(Pi3ConfigError::HeadInput {
                in_dim: self.head_decoders.in_dim,
                expected: 2 * d,
            });
        }
        if self.camera_head.dim != self.head_decoders.camera_out_dim {
            return Err(Pi3ConfigError::CameraWidth {
                dim: self.camera_head.dim,
                camera_out_dim: self.head_decoders.camera_out_dim,
            });
        }
        for (stack, head_dim) in [
            ("decoder", self.decoder.blocks.head_dim()),
            ("head_decoders", self.head_decoders.blocks.head_dim()),
        ] {
            if head_dim % 4 != 0 {
                return Err(Pi3ConfigError::RopeHeadDim { stack, head_dim });
            }
        }
        if self.patch_size == 0 {
            return Err(Pi3ConfigError::ZeroPatch);
        }
        Ok(())
    }

    /// Output features of the point head's per-token projection: 3·p².
    pub fn point_head_out(&self) -> usize {
        3 * self.patch_size * self.patch_size
    }
    /// Output features of the confidence head's per-token projection: p².
    pub fn conf_head_out(&self) -> usize {
        self.patch_size * self.patch_size
    }

    /// Trainable parameter count, computed from the hyperparameters only (buffers excluded).
    pub fn param_count(&self) -> usize {
        let p = self.patch_size;
        let enc = &self.encoder;
        let c = enc.blocks.embed_dim;
        let grid = enc.pos_embed_grid[0] * enc.pos_embed_grid[1];
        let encoder = c // cls
            + (1 + grid) * c // pos_embed
            + enc.num_register_tokens * c
            + 3 * p * p * c + c // patch embed conv
            + enc.blocks.depth * enc.blocks.block_params()
            + 2 * c; // final norm
        let dec = &self.decoder;
        let decoder = dec.num_register_tokens * dec.blocks.embed_dim
            + dec.blocks.depth * dec.blocks.block_params();
        let hd = &self.head_decoders;
        let hc = hd.blocks.embed_dim;
        let head_dec = |out: usize| {
            hd.in_dim * hc + hc + hd.blocks.depth * hd.blocks.block_params() + hc * out + out
        };
        let lin = |i: usize, o: usize| i * o + o;
        let point_head = lin(hd.point_conf_out_dim, self.point_head_out());
        let conf_head = lin(hd.point_conf_out_dim, self.conf_head_out());
        let cd = self.camera_head.dim;
        let camera_head = self.camera_head.res_blocks * 3 * lin(cd, cd)
            + 2 * lin(cd, cd)
            + lin(cd, 3)
            + lin(cd, 9);
        let (ce, cdec) = (c, dec.blocks.embed_dim);
        let proj = if ce != cdec { lin(ce, cdec) } else { 0 };
        encoder
            + proj
            + decoder
            + 2 * head_dec(hd.point_conf_out_dim)
            + head_dec(hd.camera_out_dim)
            + point_head
            + conf_head
            + camera_head
    }
}

fn invalid(path: &Path, reason: String) -> ConfigError {
    ConfigError::Invalid {
        path: path.to_path_buf(),
        reason,
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| invalid(path, e.to_string()))
}

/// Recursively overwrite `base` with the keys of `over` that `base` knows; `base`'s objects are
/// merged key by key, everything else (numbers, arrays, null) is replaced.
fn merge_known(base: &mut serde_json::Value, over: &serde_json::Value) {
    if let (Some(b), Some(o)) = (base.as_object_mut(), over.as_object()) {
        for (k, v) in o {
            if let Some(slot) = b.get_mut(k) {
                if slot.is_object() {
                    merge_known(slot, v);
                } else {
                    *slot = v.clone();
                }
            }
        }
    }
}

impl TryFrom<serde_json::Value> for Pi3Config {
    type Error = Pi3ConfigError;

    /// Merge the given JSON over the released defaults, then validate.
    fn try_from(v: serde_json::Value) -> Result<Self, Pi3ConfigError> {
        if !v.is_object() {
            return Err(Pi3ConfigError::NotAnObject);
        }
        let mut base = serde_json::to_value(Pi3Config::pi3()).expect("serialize defaults");
        merge_known(&mut base, &v);
        // Widths that must agree follow the ones given, so a short config (`encoder.embed_dim`
        // only, say) stays consistent: decoder width = encoder width, head-decoder input =
        // 2 x decoder width (last two blocks concatenated), camera head = camera output width.
        let given = |path: &[&str]| path.iter().try_fold(&v, |x, k| x.get(*k)).is_some();
        let get = |b: &serde_json::Value, path: &[&str]| {
            path.iter().try_fold(b, |x, k| x.get(*k)).cloned()
        };
        if !given(&["decoder", "embed_dim"]) {
            if let Some(c) = get(&base, &["encoder", "embed_dim"]) {
                base["decoder"]["embed_dim"] = c;
            }
        }
        if !given(&["head_decoders", "in_dim"]) {
            if let Some(c) = get(&base, &["decoder", "embed_dim"]).and_then(|c| c.as_u64()) {
                base["head_decoders"]["in_dim"] = (2 * c).into();
            }
        }
        if !given(&["camera_head", "dim"]) {
            if let Some(c) = get(&base, &["head_decoders", "camera_out_dim"]) {
                base["camera_head"]["dim"] = c;
            }
        }
        let sec = |k: &str| base.get(k).cloned().unwrap_or_default();
        let e = |section: &'static str, source: serde_json::Error| Pi3ConfigError::Section {
            section,
            source,
        };
        let c = Pi3Config {
            patch_size: serde_json::from_value(sec("patch_size"))
                .map_err(|x| e("patch_size", x))?,
            encoder: serde_json::from_value(sec("encoder")).map_err(|x| e("encoder", x))?,
            decoder: serde_json::from_value(sec("decoder")).map_err(|x| e("decoder", x))?,
            rope: serde_json::from_value(sec("rope")).map_err(|x| e("rope", x))?,
            head_decoders: serde_json::from_value(sec("head_decoders"))
                .map_err(|x| e("head_decoders", x))?,
            camera_head: serde_json::from_value(sec("camera_head"))
                .map_err(|x| e("camera_head", x))?,
            image_normalization: serde_json::from_value(sec("image_normalization"))
                .map_err(|x| e("image_normalization", x))?,
        };
        c.validate()?;
        Ok(c)
    }
}
