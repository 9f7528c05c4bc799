//! The `teacher` stage: dense per-view supervision for every sample of `sample`.
//!
//! Models ([`super::params`]):
//! - `pi3`: the pi3 network (`ott3r-nn`, burn) on the sample's images, with the user's
//!   released weights (`weights:`), at pi3's pixel budget or a fixed `resolution`; `student`
//!   likewise, with a student's weights.
//! - `ground_truth` ([`super::ground_truth`]): labels from the manifest's depth, intrinsics
//!   and poses.
//!
//! Output `views` (columns in `crate::tables::views`, rendered in `docs/reference/`): parts of at most `samples_per_part`
//! samples of one scene each, so a killed run redoes at most one part, `--shard i/n` spreads
//! the work over machines, and a part whose samples, manifest rows and files are unchanged is
//! reused when scenes or datasets are added (each part declares what it reads).

use std::sync::{Arc, OnceLock};

use pipeline::stage::{
    part_summaries, Columns, Context as _, ExternalFile, Finished, InputSlot, OutputDecl,
    OutputSlot, ParamError, PartInput, PartOutput, Stage, StageContext, StageError, StageResult,
    TypedStage,
};
use rayon::prelude::*;

use super::ground_truth::ground_truth_sample;
use super::output::{output, PartSummary, StageSummary, REJECTED_TABLE};
use super::params::{TeacherModel, TeacherParams};
use crate::io::resolution::Resolution;
use crate::models::spec::Network;
use crate::tables::manifest::OnError;
use crate::tables::manifest_index::ManifestIndex;
use crate::tables::samples::{read_samples_where, SampleRow};
use crate::tables::views::{self, TeacherView};

pub struct Teacher {
    pub(super) p: TeacherParams,
    /// The loaded network (pi3), once per process; a failure is kept too (shared: every part
    /// reports it, with its chain).
    pub(super) pi3: OnceLock<Result<Arc<ott3r_nn::Pi3>, Arc<StageError>>>,
    /// The manifest by image path, read once per process (parts share it).
    pub(super) by_image: OnceLock<Arc<ManifestIndex>>,
    /// The samples table, read once per process.
    pub(super) samples: OnceLock<Arc<Vec<SampleRow>>>,
    /// The parts' samples ([`Teacher::group_samples`]), once per process: every `run_part`
    /// asks, and regrouping 33,000 samples for each of 32 parts cost 0.6 s.
    pub(super) groups: OnceLock<Arc<Vec<(String, Vec<usize>)>>>,
}

impl TypedStage for Teacher {
    const KIND: &'static str = "teacher";
    // 2: params read as types (a model takes only its own keys; resolved params recorded in
    // that form), same labels.
    const VERSION: u32 = 2;
    const DOC: &'static str = "Dense labels per view of every sample: local points, confidence logits and camera-to-world poses, from pi3 (`model: pi3`, the user's weights) or from the manifest's depth, intrinsics and poses (`model: ground_truth`).";
    const INPUTS: &'static [InputSlot] = &[
        InputSlot::new("samples", true, "the samples table (`sample`)"),
        InputSlot::new(
            "manifest",
            false,
            "the manifest the samples came from (required by `ground_truth`)",
        ),
        InputSlot::new(
            "student",
            false,
            "a `train` stage (model `student`): its `student.safetensors` and `student.json`",
        )
        .reading(pipeline::stage::Reads::Artifacts(&[
            "student.safetensors",
            "student.json",
        ])),
    ];
    const USES_SEED: bool = true;
    const OUTPUTS: &'static [OutputSlot] = &[
        OutputSlot {
            name: "views",
            doc: "one row per (sample, view): local points, confidence logits, pose",
            columns: Columns::Fixed(views::TABLE),
        },
        OutputSlot {
            name: "rejected",
            doc: "samples left out under `on_error: skip` (empty under `on_error: fail`)",
            columns: Columns::Fixed(REJECTED_TABLE),
        },
    ];
    type Params = TeacherParams;
    fn parse_params(v: serde_json::Value) -> Result<TeacherParams, ParamError> {
        TeacherParams::parse(v)
    }
    fn new(p: TeacherParams) -> Result<Self, ParamError> {
        Ok(Teacher {
            p,
            pi3: OnceLock::new(),
            by_image: OnceLock::new(),
            samples: OnceLock::new(),
            groups: OnceLock::new(),
        })
    }
}

impl Teacher {
    /// The network of `model: pi3` or `student`, loaded once per process; a failure is kept
    /// too, so every part reports it with its chain.
    fn network(&self, ctx: &StageContext) -> StageResult<Arc<ott3r_nn::Pi3>> {
        let TeacherModel::Net { net, run, .. } = &self.p.model else {
            return Err(StageError::new("ground truth runs no network"));
        };
        let r = self.pi3.get_or_init(|| -> Result<_, Arc<StageError>> {
            let t = std::time::Instant::now();
            // `device`: the model loads there and runs there (`forward_host` follows the
            // parameters' device); outputs come back to host memory.
            let device = crate::placement::open(&run.device, run.precision)
                .with_context(|| format!("teacher `{}`", ctx.stage))
                .map_err(Arc::new)?;
            let m = net.load(ctx, &device, run.precision).map_err(Arc::new)?;
            let from = match net {
                Network::Pi3(w) => format!("pi3 from `{}`", ctx.resolve(&w.weights).display()),
                Network::Student(_) => "the student".to_string(),
            };
            tracing::info!(
                "teacher `{}`: loaded {from} ({} parameters) on `{}` in {}, {:.1} s",
                ctx.stage,
                m.config.param_count(),
                run.device,
                run.precision.as_str(),
                t.elapsed().as_secs_f64()
            );
            Ok(Arc::new(m))
        });
        r.clone().map_err(StageError::from_source)
    }

    pub(super) fn samples(&self, ctx: &StageContext) -> StageResult<Arc<Vec<SampleRow>>> {
        if let Some(s) = self.samples.get() {
            return Ok(s.clone());
        }
        let all = read_samples_where(ctx.dataset("samples")?, self.p.common.where_.as_deref())?;
        Ok(self.samples.get_or_init(|| Arc::new(all)).clone())
    }

    /// A part's labels from the network: (views, rejected samples with the reason).
    fn label_with_network(
        &self,
        ctx: &StageContext,
        part: usize,
        chunk: &[SampleRow],
        skip: bool,
        inc: &(dyn Fn(u64) + Sync),
    ) -> StageResult<(Vec<TeacherView>, Vec<(String, String)>)> {
        let TeacherModel::Net { net, labelling, .. } = &self.p.model else {
            return Err(StageError::new("ground truth runs no network"));
        };
        let network = self.network(ctx)?;
        let resolution = self.p.common.resolution.unwrap_or_default();
        let mut refined = crate::models::refine::RefineCounts::default();
        let out = crate::models::pi3::run(
            &network,
            net.model().as_str(),
            chunk,
            &resolution,
            labelling.batch_size,
            skip,
            labelling.pose_refine,
            &mut refined,
            inc,
        )?;
        if !labelling.pose_refine.is_none() {
            tracing::debug!(
                "teacher `{}` part {part}: view pairs aligned from the head's motion {}, from none {}, from a neighbouring pair's motion {}, kept from the head (too little overlap, or a failed fit) {}; the alignment took {:.2} s for {} views ({:.2} ms per view)",
                ctx.stage, refined.from_poses, refined.from_identity, refined.from_neighbour, refined.kept,
                refined.seconds, refined.views,
                1e3 * refined.seconds / refined.views.max(1) as f64
            );
        }
        Ok(out)
    }

    /// A part's labels from the manifest's ground truth, samples in parallel.
    fn label_with_ground_truth(
        &self,
        ctx: &StageContext,
        chunk: &[SampleRow],
        skip: bool,
        inc: &(dyn Fn(u64) + Sync),
    ) -> StageResult<(Vec<TeacherView>, Vec<(String, String)>)> {
        let by_image = self.manifest(ctx)?;
        let size: Option<&Resolution> = self.p.common.resolution.as_ref();
        let per_sample: Vec<StageResult<Vec<TeacherView>>> = chunk
            .par_iter()
            .map(|s| {
                let v = ground_truth_sample(s, by_image.as_ref(), size);
                inc(s.images.len() as u64);
                v
            })
            .collect();
        let mut views: Vec<TeacherView> = Vec::new();
        let mut rejected = Vec::new();
        for (s, r) in chunk.iter().zip(per_sample) {
            match r {
                Ok(v) => views.extend(v),
                Err(e) if skip => rejected.push((s.sample_id.clone(), e.to_string())),
                Err(e) => return Err(e),
            }
        }
        Ok((views, rejected))
    }

    fn manifest(&self, ctx: &StageContext) -> StageResult<Arc<ManifestIndex>> {
        if !ctx.inputs.contains_key("manifest") {
            return Err(StageError::new(
                "model `ground_truth` needs the `manifest` input (depth, intrinsics and poses)",
            ));
        }
        crate::tables::manifest_index::by_image(ctx, "manifest", &self.by_image)
    }
}

impl Stage for Teacher {
    fn outputs(&self) -> Vec<OutputDecl> {
        OutputDecl::from_slots(Self::OUTPUTS)
    }
    fn external_files(&self) -> Vec<ExternalFile> {
        let TeacherModel::Net { net, .. } = &self.p.model else {
            return Vec::new();
        };
        net.files()
            .into_iter()
            .map(|(label, path)| ExternalFile {
                label: label.into(),
                path,
                optional: false,
            })
            .collect()
    }
    fn plan(&self, ctx: &StageContext) -> StageResult<usize> {
        Ok(self.groups(ctx)?.len())
    }
    fn part_inputs(&self, ctx: &StageContext, _n: usize) -> StageResult<Option<Vec<PartInput>>> {
        let t0 = std::time::Instant::now();
        let all = self.samples(ctx)?;
        let by_image = match self.p.model {
            TeacherModel::GroundTruth if ctx.inputs.contains_key("manifest") => {
                Some(self.manifest(ctx)?)
            }
            _ => None,
        };
        let student = if ctx.inputs.contains_key("student") {
            Some(ctx.input_content("student")?)
        } else {
            None
        };
        let t_index = t0.elapsed().as_secs_f64();
        let groups = self.groups(ctx)?;
        let digests: Vec<String> = groups
            .par_iter()
            .map(|(_, g)| self.part_digest(ctx, &all, g, by_image.as_deref(), student.as_deref()))
            .collect::<StageResult<_>>()?;
        tracing::debug!(
            "`{}`: part inputs: manifest index by {t_index:.3} s, {} part digests by {:.3} s (the samples were read by `plan`)",
            ctx.stage,
            groups.len(),
            t0.elapsed().as_secs_f64()
        );
        Ok(Some(
            groups
                .iter()
                .zip(digests)
                .map(|((label, _), digest)| PartInput {
                    digest,
                    label: label.clone(),
                })
                .collect(),
        ))
    }
    fn plan_only_params(&self) -> &'static [&'static str] {
        // Which samples form a part is in each part's digest; how many go to a part is not.
        &["samples_per_part"]
    }
    fn run_part(&self, ctx: &StageContext, part: usize, _n: usize) -> StageResult<PartOutput> {
        let all = self.samples(ctx)?;
        let groups = self.groups(ctx)?;
        let picked: Vec<SampleRow> = groups
            .get(part)
            .map(|(_, g)| g.iter().map(|&i| all[i].clone()).collect())
            .unwrap_or_default();
        let chunk = &picked[..];
        let bar = ctx.bar(chunk.iter().map(|s| s.images.len() as u64).sum(), "views");
        let skip = self.p.common.on_error == OnError::Skip;
        let (views, rejected) = match &self.p.model {
            TeacherModel::Net { .. } => {
                self.label_with_network(ctx, part, chunk, skip, &|n| bar.inc(n))?
            }
            TeacherModel::GroundTruth => {
                self.label_with_ground_truth(ctx, chunk, skip, &|n| bar.inc(n))?
            }
        };
        bar.finish_and_clear();
        output(ctx, chunk.len(), views, rejected)
    }
    fn finish(&self, _ctx: &StageContext, parts: &[serde_json::Value]) -> StageResult<Finished> {
        let parts = part_summaries::<PartSummary>(parts)?;
        let sum = |f: fn(&PartSummary) -> u64| parts.iter().map(f).sum();
        Finished::summary(&StageSummary {
            model: self.p.model.model().as_str().to_string(),
            samples: sum(|p| p.samples),
            views: sum(|p| p.views),
            rejected: sum(|p| p.rejected),
        })
    }
}
