//! The `train` stage: a student distilled from a training cache.
//!
//! Every optimizer step draws `batch_size x accumulation` training samples and, per sample,
//! `views` of its views in a random order (so pose cannot be read from the view index), all
//! from (recipe seed, step) only. The student sees the source images resized to the cache's
//! map size (PIL-exact LANCZOS) and is supervised by the decoded cache (points, confidence,
//! mask, poses) through the OTT3R losses (`ott3r_nn::loss`). AdamW, linear warmup then
//! cosine to `min_lr`, global-norm clipping (`ott3r_nn::train`).
//!
//! Checkpoints (weights, optimizer state, step) go to `<stage>/_work/checkpoints/<fingerprint>/`
//! every `checkpoint_every` steps; a killed run resumes from the newest one of the same
//! fingerprint, and because the data order depends only on (seed, step) the resumed loss
//! curve continues the interrupted one. `run --force` removes them and starts from step 0. Outputs: `log` (one row per step: lr, every loss
//! term, gradient norm, samples/s, and validation terms every `val_every` steps) and the
//! artifacts `student.safetensors` + `student.json` (the model config).

use ott3r_nn::Pi3Config;
use pipeline::stage::{
    Columns, InputSlot, OutputDecl, OutputSlot, ParamError, PartOutput, Stage, StageContext,
    StageResult, TypedStage,
};

use super::checkpoint;
use super::data::{self, Images};
use super::fit::Run;
use super::params::TrainParams;
use crate::tables::cache::CacheReader;
use crate::tables::train_log;

pub struct Train {
    p: TrainParams,
    model: Pi3Config,
    images: Images,
}

impl TypedStage for Train {
    const KIND: &'static str = "train";
    // 2: per-group gradient norms, per-term gradient probes and held-out scores in the log.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Distils a student (tiny / ott3r_small / ott3r_base) from a training cache with the OTT3R losses: AdamW, warmup + cosine, clipping, accumulation, resumable checkpoints, a per-step log and held-out validation.";
    const INPUTS: &'static [InputSlot] = &[InputSlot::new(
        "cache",
        true,
        "a training cache (`quantize`)",
    )];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "log",
            doc: "one row per optimizer step: lr, loss terms, gradient norms, samples/s, validation terms",
            columns: Columns::Open(train_log::TABLE, train_log::MORE),
        },
    ];
    type Params = TrainParams;
    fn new(p: TrainParams) -> Result<Self, ParamError> {
        let model = super::checks::check(&p)?;
        Ok(Train {
            p,
            model,
            images: Images::default(),
        })
    }
}

impl Stage for Train {
    fn external_files(&self) -> Vec<pipeline::stage::ExternalFile> {
        self.p
            .encoder_init
            .iter()
            .map(|p| pipeline::stage::ExternalFile {
                label: "encoder_init".into(),
                path: p.clone(),
                optional: false,
            })
            .collect()
    }
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn plan(&self, _ctx: &StageContext) -> StageResult<usize> {
        Ok(1)
    }
    fn resume_note(
        &self,
        store: &pipeline::store::Store,
        stage: &str,
        fingerprint: &str,
    ) -> Option<String> {
        checkpoint::resume_note(store, stage, fingerprint, self.p.steps)
    }
    /// The images it decodes are named by the cache: their content is an input too.
    fn part_inputs(
        &self,
        ctx: &StageContext,
        _n: usize,
    ) -> StageResult<Option<Vec<pipeline::stage::PartInput>>> {
        let images = crate::filedeps::image_column(ctx, "cache", "image")?;
        crate::filedeps::one_part(ctx, &["cache"], "image", images.iter().map(String::as_str))
    }
    fn run_part(&self, ctx: &StageContext, _part: usize, _n: usize) -> StageResult<PartOutput> {
        let cache = CacheReader::from_dataset(ctx.dataset("cache")?)?;
        let ids = data::select_samples(&self.p, &cache)?;
        data::check_sizes(&self.p, self.model.patch_size, &cache, &ids.train)?;
        let cfg = super::trainer::config(&self.p);
        let seed = ctx.seed.unwrap_or(0);
        let local_root = checkpoint::checkpoint_root(ctx)?;
        let (latest, trainer) = match checkpoint::resume(&self.model, &cfg, ctx.stage, &local_root)
        {
            Some((name, t)) => (Some(name), t),
            None => (
                None,
                super::trainer::fresh(&self.p, &self.model, ctx, &cfg, seed)?,
            ),
        };
        let mut trainer = super::trainer::place(&self.p, ctx, trainer)?;
        let mut log = checkpoint::resumed_log(&local_root, latest.as_deref())?;
        let val = data::val_samples(&self.p, &cache, &ids.val)?;
        let sel = data::val_samples(&self.p, &cache, &ids.sel)?;
        let run = Run {
            p: &self.p,
            images: &self.images,
            ctx,
            cache: &cache,
            train_ids: &ids.train,
            val: &val,
            sel: &sel,
            local_root: &local_root,
            seed,
        };
        run.train_loop(&mut trainer, &mut log)?;
        super::output::output(&run, &self.model, &trainer, &log, &cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(yaml: &str) -> TrainParams {
        serde_json::from_value(serde_json::Value::Object(
            yaml.split(';')
                .filter(|kv| !kv.trim().is_empty())
                .map(|kv| {
                    let (k, v) = kv.split_once('=').unwrap();
                    (
                        k.trim().to_string(),
                        serde_json::from_str(v.trim()).unwrap(),
                    )
                })
                .collect(),
        ))
        .unwrap()
    }

    fn rejects(p: &str, path: &[&str], msg: &str) {
        match Train::new(params(p)) {
            Ok(_) => panic!("`{p}` was accepted"),
            Err(e) => {
                assert_eq!(
                    e.path,
                    path.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
                    "{p}: {}",
                    e.msg
                );
                assert!(e.msg.contains(msg), "{p}: {}", e.msg);
            }
        }
    }

    #[test]
    fn params_are_checked_up_front() {
        assert!(Train::new(params("")).is_ok());
        rejects(r#"model="pi3""#, &["model"], "expected `tiny`");
        rejects("batch_size=0", &["batch_size"], "at least 1");
        rejects("views=1", &["views"], "at least 2");
        rejects("lr=0", &["lr"], "positive");
        rejects("lr=1e-3; min_lr=1e-2", &["min_lr"], "[0, lr]");
        rejects(
            "steps=10; warmup_steps=20",
            &["warmup_steps"],
            "more than `steps`",
        );
        rejects("devices=[]", &["devices"], "at least one device");
        rejects(
            r#"devices=["cpu", "tpu"]"#,
            &["devices", "1"],
            "unknown device `tpu`",
        );
        // Precision is a closed set (serde rejects the rest when the recipe is read).
        assert!(
            serde_json::from_value::<TrainParams>(serde_json::json!({"precision": "fp8"})).is_err()
        );
        let p = params(r#"devices=["cpu", "cpu"]; precision="bf16""#);
        assert_eq!(p.precision.dtype(), ott3r_nn::train::DType::BF16);
        assert!(Train::new(p).is_ok());
    }

    #[test]
    fn default_placement_keeps_the_recorded_params() {
        // Recipes written before `devices` / `precision` existed keep their fingerprints: the
        // defaults are not serialised.
        let v = serde_json::to_value(params("")).unwrap();
        assert!(
            v.get("devices").is_none() && v.get("precision").is_none(),
            "{v}"
        );
        let v = serde_json::to_value(params(r#"precision="bf16""#)).unwrap();
        assert_eq!(v["precision"], "bf16");
    }
}
