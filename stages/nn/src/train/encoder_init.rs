//! Student encoder initialisation from a DINOv2-layout checkpoint (`dinov2_vits14`,
//! `dinov2_vits14_reg`, converted to safetensors), the paper's starting point; or from another
//! ViT-S/14 whose keys differ from DINOv2's only by a prefix (e.g. DUNE's encoder).
//!
//! Our encoder's state-dict names are pi3's, which are DINOv2's under `encoder.`
//! (`encoder.blocks.3.attn.qkv.weight` <- `blocks.3.attn.qkv.weight`). Every encoder tensor
//! must come from the file with the same shape; all missing or mis-shaped tensors are reported
//! at once, by name and shape, as the teacher's loader does. File tensors the encoder has no
//! use for (DINOv2's `mask_token`, a classification head, other modules of a larger
//! checkpoint) are listed, not loaded. Decoder and heads keep their fresh initialisation.

use std::collections::BTreeSet;
use std::path::Path;

use super::{checkpoint, TrainConfig, TrainError, Trainer};
use crate::safetensors::SafeTensors;
use crate::{LoadError, Pi3Config, WeightProblem};

/// What an encoder initialisation did.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderInit {
    /// Encoder tensors taken from the file.
    pub loaded: usize,
    /// File tensors under the prefix that the encoder does not use.
    pub ignored: Vec<String>,
}

impl Trainer {
    /// Fresh weights from `seed` ([`Trainer::new`]), then every `encoder.*` parameter from
    /// `file`'s tensor `<prefix><name without encoder.>`.
    pub fn with_encoder_init(
        model: &Pi3Config,
        cfg: TrainConfig,
        seed: u64,
        file: &Path,
        prefix: &str,
    ) -> Result<(Self, EncoderInit), TrainError> {
        let mut t = Trainer::new(model, cfg.clone(), seed);
        let src = SafeTensors::read(file).map_err(LoadError::from)?;
        let mut problems = Vec::new();
        let mut used = BTreeSet::new();
        for (slot, values) in t.layout.slots.iter().zip(t.params.iter_mut()) {
            let Some(rest) = slot.name.strip_prefix("encoder.") else {
                continue;
            };
            let key = format!("{prefix}{rest}");
            match src.tensors.get(&key) {
                None => problems.push(WeightProblem::Missing {
                    name: key,
                    expected: slot.file_shape.clone(),
                }),
                Some(r) if r.shape != slot.file_shape => problems.push(WeightProblem::WrongShape {
                    name: key,
                    expected: slot.file_shape.clone(),
                    actual: r.shape.clone(),
                }),
                Some(r) => {
                    *values = slot.from_file(&r.to_f32());
                    used.insert(key);
                }
            }
        }
        if !problems.is_empty() {
            return Err(LoadError::Mismatch {
                path: file.to_path_buf(),
                problems,
            }
            .into());
        }
        if used.is_empty() {
            return Err(TrainError::Config(format!(
                "`{}`: the model has no encoder parameters to initialise",
                file.display()
            )));
        }
        let ignored: Vec<String> = src
            .tensors
            .keys()
            .filter(|k| k.starts_with(prefix) && !used.contains(*k))
            .cloned()
            .collect();
        // The burn module still holds the fresh values: rebuild it from the merged state dict.
        let merged = SafeTensors::parse(checkpoint::weights_bytes(&t)?, file.to_path_buf())
            .map_err(LoadError::from)?;
        let t = Trainer::from_state_dict(model, &merged, cfg)?;
        Ok((
            t,
            EncoderInit {
                loaded: used.len(),
                ignored,
            },
        ))
    }
}
