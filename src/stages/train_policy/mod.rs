//! `flowret train-policy`: flow-guided co-training (method.md stage 3) from a retrieval
//! manifest, checkpointed and resumable like `train-vae`.
//!
//! Two jobs run in order: `policy-samples` ([`samples`]) prepares the manifest's
//! samples once; `train-policy`, one unit per training run, streams them. Each batch draws
//! `round(target_share * batch)` target samples and the rest from the retrieved samples, from
//! two seeded streams with bounded buffers, so the composition is exact at every step and
//! memory does not grow with the dataset. `L = L_BC + lambda * L_flow` (lambda = 0: the
//! no-flow baselines); `--retrieved-actions false` keeps retrieved samples out of `L_BC`.
//!
//! Outputs: `policies/<name>/policy.safetensors` (weights, config in the metadata),
//! `policies/<name>/policy.json` (what was trained on, the final losses),
//! `policies/<name>/loss.png`, and the loss log `policy_loss/policy=<name>/loss.parquet`
//! (SQL table `policy_loss`). A checkpoint (`policies/_runs/<run>/checkpoint.safetensors`:
//! weights, Adam moments, step, the log so far) every `checkpoint_every` steps lets a killed
//! run continue; every random draw is a function of (seed, step), so the resumed run
//! reproduces the uninterrupted one.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, Float32Array, Float64Array, UInt64Array};
use arrow::datatypes::Schema;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub mod samples;

use crate::input::{InputSource, StreamConfig, TrainData};
use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, Unit, UnitContext, UnitFailure, UnitOutcome,
    UnitSpec,
};
use crate::model::adam::{Adam, AdamConfig};
use crate::model::diffusion::DEFAULT_DIFFUSION_STEPS;
use crate::model::policy::{
    standardise, EncoderKind, HeadKind, Policy, PolicyBatch, PolicyConfig, DEFAULT_CHANNELS,
    DEFAULT_CHUNK, DEFAULT_FLOW_SIDE, DEFAULT_HIDDEN, DEFAULT_IMAGE_SIDE,
};
use crate::model::resnet::RESNET18_WIDTHS;
use crate::model::rng;
use crate::model::store as models;
use crate::model::trainer::Trainer;
use crate::model::vae::PIXEL_OFFSET;
use crate::model::{mean_std, ModelError};
use crate::store::{layout, Root};
use samples::{PolicyDataError, SampleLayout, SampleOptions, SampleRole, SampleStage, Weighting};

/// Stage name, the ledger folder.
pub const STAGE: &str = "train-policy";
/// Bumped when training's result for the same inputs and options changes.
const TRAIN_VERSION: u32 = 1;
/// The authors' auxiliary flow loss weight lambda (method.md stage 3).
pub const DEFAULT_FLOW_WEIGHT: f64 = 0.01;
/// Default training steps (a CPU-sized run; the authors train far longer on accelerators).
pub const DEFAULT_STEPS: u64 = 1000;
/// Default batch (the authors' 256 is for accelerators).
pub const DEFAULT_BATCH: usize = 64;
/// The authors' batch composition: half target, half retrieved (method.md stage 3).
pub const DEFAULT_TARGET_SHARE: f64 = 0.5;
/// Default steps between checkpoints.
pub const DEFAULT_EVERY: u64 = 100;
/// Default memory for buffered samples per stream, MiB.
pub const DEFAULT_BUFFER_MIB: usize = 256;
pub use crate::records::policy::META_POLICY;
/// Key of the checkpoint's metadata holding its state.
const META_CHECKPOINT: &str = "flowret.policy_checkpoint";
/// Seed offset of the retrieved stream (the target stream uses the run's seed).
const RETRIEVED_STREAM_SEED: u64 = 0x7265_7472_6965_7665;
/// Stream of the per-step seeds of the diffusion head's draws.
const DIFFUSION_NOISE_STREAM: u64 = 0x6464_706d;

/// What the user asks of a policy training run: the `flowret train-policy` flags and the keys
/// of `[[train_policy]]` in a pipeline file. Everything here is part of the run's identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainPolicyOptions {
    /// The retrieval run whose manifest to train on (`retrievals/<run>/manifest.parquet`).
    pub manifest: String,
    /// The policy's name, its folder under `policies/` (default: the manifest's run).
    pub name: Option<String>,
    pub steps: u64,
    pub seed: u64,
    pub batch: usize,
    /// Share of each batch drawn from the target rows, the rest from the retrieved rows
    /// (1: the target alone, plain BC).
    pub target_share: f64,
    /// lambda, the weight of the auxiliary flow loss (0: no flow decoder loss).
    pub flow_weight: f64,
    /// Whether retrieved samples enter the action loss (false: flow loss only, as the paper
    /// does when the prior's viewpoints differ).
    pub retrieved_actions: bool,
    /// How retrieved frames are drawn: uniform, or in proportion to the manifest's `weight`
    /// (the density ratio of `retrieve --delta auto`; 1 for a hard cut).
    // Left out of the run's identity at its default.
    #[serde(skip_serializing_if = "is_uniform")]
    pub weighting: Weighting,
    /// Feed the frames' `state` vector to the action head (off by default: pictures only).
    pub use_state: bool,
    /// Camera (default: each frames file's primary camera).
    pub camera: Option<String>,
    pub image_side: usize,
    pub flow_side: usize,
    /// Actions predicted per observation.
    pub chunk: usize,
    /// The visual encoder: `small` (fused CPU convolutions) or `resnet18` (GroupNorm
    /// ResNet-18 on candle's convolutions, for accelerators; it has ResNet-18's own widths).
    // Left out of the run's identity at its default, like `head`.
    #[serde(skip_serializing_if = "is_small")]
    pub encoder: EncoderKind,
    /// Widths of the small encoder, comma-separated (one stride-2 layer each).
    pub channels: Vec<usize>,
    pub hidden: usize,
    /// The action head: `mlp` regression, or `diffusion` (DDPM over the chunk, the authors').
    // Left out of the run's identity at its default, so runs from before the switch keep their
    // ids (and their trained policies).
    #[serde(skip_serializing_if = "is_mlp")]
    pub head: HeadKind,
    /// Denoising steps of the diffusion head (training and sampling).
    #[serde(skip_serializing_if = "is_default_diffusion_steps")]
    pub diffusion_steps: usize,
    pub lr: f64,
    /// Linear warm-up steps (default: 5% of --steps).
    pub warmup_steps: Option<u64>,
    /// Decoupled weight decay (AdamW; 0 = Adam).
    pub weight_decay: f64,
    pub checkpoint_every: u64,
    /// Memory for buffered samples of each stream, in MiB.
    pub buffer_mib: usize,
}

impl Default for TrainPolicyOptions {
    fn default() -> Self {
        TrainPolicyOptions {
            manifest: String::new(),
            name: None,
            steps: DEFAULT_STEPS,
            seed: 0,
            batch: DEFAULT_BATCH,
            target_share: DEFAULT_TARGET_SHARE,
            flow_weight: DEFAULT_FLOW_WEIGHT,
            retrieved_actions: true,
            weighting: Weighting::Uniform,
            use_state: false,
            camera: None,
            image_side: DEFAULT_IMAGE_SIDE,
            flow_side: DEFAULT_FLOW_SIDE,
            chunk: DEFAULT_CHUNK,
            encoder: EncoderKind::Small,
            channels: DEFAULT_CHANNELS.to_vec(),
            hidden: DEFAULT_HIDDEN,
            head: HeadKind::Mlp,
            diffusion_steps: DEFAULT_DIFFUSION_STEPS,
            lr: AdamConfig::default().lr,
            warmup_steps: None,
            weight_decay: 0.0,
            checkpoint_every: DEFAULT_EVERY,
            buffer_mib: DEFAULT_BUFFER_MIB,
        }
    }
}

fn is_uniform(weighting: &Weighting) -> bool {
    *weighting == Weighting::Uniform
}

fn is_small(encoder: &EncoderKind) -> bool {
    *encoder == EncoderKind::Small
}

fn is_mlp(head: &HeadKind) -> bool {
    *head == HeadKind::Mlp
}

fn is_default_diffusion_steps(steps: &usize) -> bool {
    *steps == DEFAULT_DIFFUSION_STEPS
}

impl TrainPolicyOptions {
    /// The policy's folder name.
    pub fn policy_name(&self) -> &str {
        self.name.as_deref().unwrap_or(&self.manifest)
    }

    /// Samples per batch from the target and from the retrieved rows.
    fn split_batch(&self) -> (usize, usize) {
        let t = ((self.batch as f64 * self.target_share).round() as usize).clamp(1, self.batch);
        (t, self.batch - t)
    }
}

/// Errors setting up a policy training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainPolicyError {
    #[error(transparent)]
    Data(#[from] PolicyDataError),
    #[error(transparent)]
    Job(#[from] JobError),
    #[error("{0}")]
    Options(String),
}

/// The training summary `policies/<name>/policy.json` as train-policy writes it.
pub type PolicyInfo = crate::records::policy::PolicyInfo<TrainPolicyOptions>;

/// One row of the loss log.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LogRow {
    step: u64,
    lr: f64,
    loss: f32,
    bc: f32,
    flow: f32,
}

/// What training keeps of a samples job: not the manifest's rows, which only preparing them
/// needs, so training's memory does not grow with the manifest.
struct Samples {
    id: String,
    /// The manifest's retrieval method.
    method: String,
    layout: SampleLayout,
    /// The camera and its stored picture size (height, width).
    camera: (String, usize, usize),
}

impl Samples {
    fn of(stage: &SampleStage) -> Self {
        Samples {
            id: stage.id().to_string(),
            method: stage.manifest().method.clone(),
            layout: stage.layout(),
            camera: stage.camera(),
        }
    }
}

/// A training run of one policy on one manifest's samples (prepared by [`SampleStage`]).
pub struct TrainPolicyStage {
    root: Root,
    opts: TrainPolicyOptions,
    samples: Samples,
    target: Vec<crate::input::InputFile>,
    retrieved: Vec<crate::input::InputFile>,
    run_id: String,
    progress: bool,
}

/// Checks the options and opens the sample-preparation job that a training run with them
/// reads: the stage, and the batch's retrieved share (0 when it trains on the target alone).
fn sample_stage(
    root: &Root,
    opts: &TrainPolicyOptions,
) -> Result<(SampleStage, usize), TrainPolicyError> {
    let bad = |m: String| Err(TrainPolicyError::Options(m));
    if opts.manifest.is_empty() {
        return bad("--manifest (a retrieval run) is required".into());
    }
    if let Some(problem) = layout::name_problem(opts.policy_name()) {
        return bad(format!(
            "policy name {:?}: it {problem}",
            opts.policy_name()
        ));
    }
    if opts.steps == 0 || opts.batch == 0 || opts.checkpoint_every == 0 || opts.chunk == 0 {
        return bad("--steps, --batch, --checkpoint-every and --chunk must be at least 1".into());
    }
    if !(opts.target_share > 0.0 && opts.target_share <= 1.0) {
        return bad(format!(
            "--target-share {} must be in (0, 1]",
            opts.target_share
        ));
    }
    if !(opts.flow_weight.is_finite() && opts.flow_weight >= 0.0) {
        return bad(format!("--flow-weight {} must be >= 0", opts.flow_weight));
    }
    let (_, br) = opts.split_batch();
    let mut roles = vec![SampleRole::Target];
    if br > 0 {
        roles.push(SampleRole::Retrieved);
    }
    let sample_opts = SampleOptions {
        camera: opts.camera.clone(),
        image_side: opts.image_side,
        flow_side: opts.flow_side,
        chunk: opts.chunk,
        roles,
        weighting: opts.weighting,
    };
    let samples = SampleStage::new(root, &opts.manifest, sample_opts)?;
    let counts = &samples.manifest().counts;
    if counts.get(&SampleRole::Target).copied().unwrap_or(0) == 0 {
        return bad(format!(
            "the manifest of {:?} has no target rows",
            opts.manifest
        ));
    }
    if br > 0 && counts.get(&SampleRole::Retrieved).copied().unwrap_or(0) == 0 {
        return bad(format!(
            "the manifest of {:?} has no retrieved rows: train on the target alone with --target-share 1",
            opts.manifest
        ));
    }
    let layout = samples.layout();
    // The config's shape constraints, checked before any work.
    policy_config(
        &opts,
        &Samples::of(&samples),
        &Stats::neutral(&layout, opts.use_state),
    )
    .validate()
    .map_err(|e| TrainPolicyError::Options(e.to_string()))?;
    Ok((samples, br))
}

/// Prepares this worker's share (`run.shard`) of the samples a `train-policy` run with `opts`
/// reads, and nothing else: a cluster runs it as an array of workers, then one training run
/// finds every unit done.
pub fn prepare_samples(
    root: &Root,
    opts: &TrainPolicyOptions,
    run: &crate::job::RunOptions,
) -> Result<crate::job::RunSummary, TrainPolicyError> {
    let (samples, _) = sample_stage(root, opts)?;
    Ok(crate::job::run(root, &samples, run)?)
}

/// Checks the options, prepares (or finds prepared) samples, and returns the training stage
/// with the samples job's summary.
pub fn prepare(
    root: &Root,
    opts: TrainPolicyOptions,
    run: &crate::job::RunOptions,
) -> Result<(TrainPolicyStage, crate::job::RunSummary), TrainPolicyError> {
    let bad = |m: String| Err(TrainPolicyError::Options(m));
    let (samples, br) = sample_stage(root, &opts)?;
    let summary = crate::job::run(root, &samples, run)?;
    if summary.units_failed > 0 {
        return bad(format!(
            "{} of the manifest's frames files could not be prepared (see `flowret status` and _jobs/{}/errors.jsonl)",
            summary.units_failed,
            samples::STAGE
        ));
    }
    let target = samples.prepared(SampleRole::Target)?.files;
    let retrieved = if br > 0 {
        samples.prepared(SampleRole::Retrieved)?.files
    } else {
        vec![]
    };
    if target.is_empty() || (br > 0 && retrieved.is_empty()) {
        return bad(format!(
            "no samples were prepared from the manifest of {:?} (do its frames have the camera and flows?)",
            opts.manifest
        ));
    }
    let mut h = Sha256::new();
    h.update(serde_json::json!({ "version": TRAIN_VERSION, "options": opts }).to_string());
    for f in target.iter().chain(&retrieved) {
        h.update(format!(
            "{}\u{1f}{}\u{1f}{}\n",
            f.info.rel, f.info.size, f.info.version
        ));
    }
    let run_id = hex::encode(&h.finalize()[..8]);
    Ok((
        TrainPolicyStage {
            root: root.clone(),
            opts,
            samples: Samples::of(&samples),
            target,
            retrieved,
            run_id,
            progress: run.progress,
        },
        summary,
    ))
}

/// Input statistics measured on the first chunks.
struct Stats {
    flow_scale: f32,
    action_mean: Vec<f32>,
    action_std: Vec<f32>,
    state_mean: Vec<f32>,
    state_std: Vec<f32>,
}

impl Stats {
    fn neutral(l: &SampleLayout, use_state: bool) -> Self {
        let s = if use_state { l.state_dim } else { 0 };
        Stats {
            flow_scale: 1.0,
            action_mean: vec![0.0; l.action_dim],
            action_std: vec![1.0; l.action_dim],
            state_mean: vec![0.0; s],
            state_std: vec![1.0; s],
        }
    }

    /// Per-dimension mean and standard deviation of actions and states, and 1 / RMS of the
    /// flow values, over `rows` (sample rows of `l`).
    fn measure(l: &SampleLayout, rows: &[&[f32]], use_state: bool) -> Self {
        let (p, f, a) = (l.picture_len(), l.flow_len(), l.actions_len());
        let (action_mean, action_std) = mean_std(
            rows.iter()
                .flat_map(|r| r[p + f..p + f + a].chunks_exact(l.action_dim)),
            l.action_dim,
        );
        let (state_mean, state_std) = if use_state && l.state_dim > 0 {
            mean_std(rows.iter().map(|r| &r[p + f + a..]), l.state_dim)
        } else {
            (vec![], vec![])
        };
        let (sq, n) = rows.iter().fold((0.0f64, 0usize), |(s, n), r| {
            (
                s + r[p..p + f].iter().map(|v| (*v as f64).powi(2)).sum::<f64>(),
                n + f,
            )
        });
        let rms = (sq / n.max(1) as f64).sqrt();
        Stats {
            flow_scale: if rms > 0.0 { (1.0 / rms) as f32 } else { 1.0 },
            action_mean,
            action_std,
            state_mean,
            state_std,
        }
    }
}

fn policy_config(opts: &TrainPolicyOptions, samples: &Samples, stats: &Stats) -> PolicyConfig {
    let l = samples.layout;
    let (camera, h, w) = samples.camera.clone();
    PolicyConfig {
        camera,
        camera_height: h,
        camera_width: w,
        image_side: l.image_side,
        encoder: opts.encoder,
        channels: match opts.encoder {
            EncoderKind::Small => opts.channels.clone(),
            EncoderKind::Resnet18 => RESNET18_WIDTHS.to_vec(),
        },
        hidden: opts.hidden,
        chunk: l.chunk,
        action_dim: l.action_dim,
        head: opts.head,
        diffusion_steps: opts.diffusion_steps,
        state_dim: stats.state_mean.len(),
        flow_side: l.flow_side,
        flow_scale: stats.flow_scale,
        action_mean: stats.action_mean.clone(),
        action_std: stats.action_std.clone(),
        state_mean: stats.state_mean.clone(),
        state_std: stats.state_std.clone(),
    }
}

impl TrainPolicyStage {
    /// The run's id (its checkpoint folder and ledger unit).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    fn checkpoint_path(&self) -> String {
        format!(
            "{}/_runs/{}/checkpoint.safetensors",
            layout::POLICIES,
            self.run_id
        )
    }

    fn stream(
        &self,
        files: &[crate::input::InputFile],
        seed: u64,
        batch: usize,
    ) -> Result<TrainData, String> {
        let row_bytes = self.samples.layout.row_len() * 4;
        let cfg = StreamConfig {
            seed,
            batch,
            buffer_rows: ((self.opts.buffer_mib << 20) / row_bytes).max(batch),
            source: InputSource::PolicySample(self.samples.layout),
            val_fraction: 0.0,
            val_rows: 0,
        };
        TrainData::new(&self.root, files.to_vec(), cfg).map_err(|e| e.to_string())
    }

    /// A normalised batch from raw sample rows of the target and the retrieved streams, its
    /// diffusion draws keyed by `noise_seed`.
    fn batch(
        &self,
        cfg: &PolicyConfig,
        target: &[f32],
        retrieved: &[f32],
        noise_seed: u64,
    ) -> Result<PolicyBatch, ModelError> {
        let l = &self.samples.layout;
        let (p, f, a) = (l.picture_len(), l.flow_len(), l.actions_len());
        let n_t = target.len() / l.row_len();
        let rows: Vec<&[f32]> = target
            .chunks_exact(l.row_len())
            .chain(retrieved.chunks_exact(l.row_len()))
            .collect();
        let b = rows.len();
        let (mut px, mut flow, mut act, mut state) = (
            Vec::with_capacity(b * p),
            Vec::with_capacity(b * f),
            Vec::with_capacity(b * a),
            Vec::new(),
        );
        for r in &rows {
            px.extend(r[..p].iter().map(|v| v - PIXEL_OFFSET));
            flow.extend(r[p..p + f].iter().map(|v| v * cfg.flow_scale));
            act.extend(standardise(
                &r[p + f..p + f + a],
                &cfg.action_mean,
                &cfg.action_std,
            ));
            if cfg.state_dim > 0 {
                state.extend(standardise(
                    &r[p + f + a..],
                    &cfg.state_mean,
                    &cfg.state_std,
                ));
            }
        }
        let w_r = if self.opts.retrieved_actions {
            1.0
        } else {
            0.0
        };
        let weight: Vec<f32> = (0..b).map(|i| if i < n_t { 1.0 } else { w_r }).collect();
        let dev = &Device::Cpu;
        let s = l.image_side;
        Ok(PolicyBatch {
            pictures: Tensor::from_vec(px, (b, s, s, 3), dev)?,
            state: if cfg.state_dim > 0 {
                Some(Tensor::from_vec(state, (b, cfg.state_dim), dev)?)
            } else {
                None
            },
            actions: Tensor::from_vec(act, (b, a), dev)?,
            action_weight: Tensor::from_vec(weight, b, dev)?,
            flow: Tensor::from_vec(flow, (b, l.flow_side, l.flow_side, 2), dev)?,
            noise_seed,
        })
    }

    fn train(&self, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let err = |e: &dyn std::fmt::Display| UnitFailure::failed(e.to_string());
        let (bt, br) = self.opts.split_batch();
        let mut target = self.stream(&self.target, self.opts.seed, bt)?;
        let mut retrieved = if br > 0 {
            Some(self.stream(&self.retrieved, self.opts.seed ^ RETRIEVED_STREAM_SEED, br)?)
        } else {
            None
        };
        let len = self.samples.layout.row_len();
        // Statistics over the first chunk of each stream.
        let first_t = {
            let (n, rows) = target.first_chunk_rows().map_err(|e| err(&e))?;
            rows[..n * len].to_vec()
        };
        let first_r = match retrieved.as_mut() {
            Some(r) => {
                let (n, rows) = r.first_chunk_rows().map_err(|e| err(&e))?;
                rows[..n * len].to_vec()
            }
            None => vec![],
        };
        let rows: Vec<&[f32]> = first_t
            .chunks_exact(len)
            .chain(first_r.chunks_exact(len))
            .collect();
        let stats = Stats::measure(&self.samples.layout, &rows, self.opts.use_state);
        drop((first_t, first_r));
        let fresh = policy_config(&self.opts, &self.samples, &stats);

        let adam_cfg = AdamConfig {
            lr: self.opts.lr,
            weight_decay: self.opts.weight_decay,
            warmup_steps: self
                .opts
                .warmup_steps
                .unwrap_or_else(|| (self.opts.steps / 20).max(1)),
            total_steps: self.opts.steps,
            ..AdamConfig::default()
        };
        let (policy, adam, mut log, start) = match self.load_checkpoint().map_err(|e| err(&e))? {
            Some(c) => c,
            None => {
                let p = Policy::new(fresh, self.opts.seed).map_err(|e| err(&e))?;
                let sizes: Vec<usize> = p.params.values().map(|v| v.elem_count()).collect();
                (p, Adam::new(adam_cfg, &sizes), Vec::new(), 0)
            }
        };
        let cfg = policy.config.clone();
        let mut trainer = Trainer::new(policy, adam).map_err(|e| err(&e))?;
        let bar = crate::job::progress::step_bar(
            &format!("{STAGE} {}", self.opts.policy_name()),
            self.opts.steps,
            start,
            self.progress,
        );
        let started = Instant::now();
        for step in start..self.opts.steps {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let t = target.batch(step).map_err(|e| err(&e))?;
            let r = match retrieved.as_mut() {
                Some(s) => s.batch(step).map_err(|e| err(&e))?,
                None => vec![],
            };
            let noise_seed = rng::bits(self.opts.seed, DIFFUSION_NOISE_STREAM, step);
            let batch = self.batch(&cfg, &t, &r, noise_seed).map_err(|e| err(&e))?;
            let parts = trainer
                .model
                .loss(&batch, self.opts.flow_weight)
                .map_err(|e| err(&e))?;
            let lr = trainer.minimise(&parts.loss).map_err(|e| err(&e))?;
            let scalar = |t: &Tensor| t.to_scalar::<f32>().map_err(|e| err(&e));
            let row = LogRow {
                step,
                lr,
                loss: scalar(&parts.loss)?,
                bc: scalar(&parts.bc)?,
                flow: scalar(&parts.flow)?,
            };
            if !row.loss.is_finite() {
                return Err(UnitFailure::failed(format!(
                    "policy training diverged at step {step}: loss {} (lower --lr)",
                    row.loss
                )));
            }
            log.push(row);
            let done = step + 1;
            if done % self.opts.checkpoint_every == 0 && done < self.opts.steps {
                self.save_checkpoint(&trainer.model, &trainer.adam, &log)
                    .map_err(|e| err(&e))?;
            }
            bar.set_position(done);
            bar.set_message(format!(
                "bc {:.4}  flow {:.4}  {:.0} samples/s",
                row.bc,
                row.flow,
                (done - start) as f64 * self.opts.batch as f64
                    / started.elapsed().as_secs_f64().max(1e-9)
            ));
        }
        bar.finish_and_clear();
        let Trainer {
            model: policy,
            adam,
            ..
        } = trainer;
        let outputs = self
            .write_outputs(&policy, &adam, &log)
            .map_err(|e| err(&e))?;
        self.root
            .delete(&self.checkpoint_path())
            .map_err(|e| err(&e))?;
        if let Some(dir) = self.root.local_path() {
            // A local root keeps no empty run folder.
            let _ = std::fs::remove_dir(dir.join(format!(
                "{}/_runs/{}",
                layout::POLICIES,
                self.run_id
            )));
            let _ = std::fs::remove_dir(dir.join(format!("{}/_runs", layout::POLICIES)));
        }
        ctx.add_rows(self.opts.steps);
        Ok(UnitOutcome {
            outputs,
            rows: self.opts.steps,
            quarantined: vec![],
        })
    }

    fn write_outputs(
        &self,
        policy: &Policy,
        adam: &Adam,
        log: &[LogRow],
    ) -> Result<Vec<OutputFile>, String> {
        let name = self.opts.policy_name();
        let e = |x: &dyn std::fmt::Display| x.to_string();
        let dir = format!("{}/{name}", layout::POLICIES);
        let config = serde_json::to_string(&policy.config).map_err(|x| e(&x))?;
        let weights = models::to_safetensors(
            &policy.tensors(),
            HashMap::from([(META_POLICY.to_string(), config)]),
        )
        .map_err(|x| e(&x))?;
        let weights_rel = format!("{dir}/policy.safetensors");
        let mut outputs = vec![OutputFile {
            path: weights_rel.clone(),
            rows: 0,
            bytes: weights.len() as u64,
        }];
        self.root.write(&weights_rel, weights).map_err(|x| e(&x))?;
        let tail = &log[log.len() - (log.len() / 10).max(1)..];
        let mean = |f: &dyn Fn(&LogRow) -> f32| {
            tail.iter().map(|r| f(r) as f64).sum::<f64>() / tail.len() as f64
        };
        let counts = |files: &[crate::input::InputFile]| {
            files
                .iter()
                .map(|f| f.row_groups.iter().sum::<usize>())
                .sum()
        };
        let info = PolicyInfo {
            policy: name.to_string(),
            run_id: self.run_id.clone(),
            manifest: self.opts.manifest.clone(),
            method: self.samples.method.clone(),
            samples_id: self.samples.id.clone(),
            parameters: policy.parameter_count(),
            forward_flops_per_sample: policy.config.forward_flops(),
            config: policy.config.clone(),
            options: self.opts.clone(),
            adam: adam.config.clone(),
            target_samples: counts(&self.target),
            retrieved_samples: counts(&self.retrieved),
            final_bc_mse: mean(&|r| r.bc),
            final_flow_mse: mean(&|r| r.flow),
        };
        let info_rel = format!("{dir}/policy.json");
        let body = serde_json::to_vec_pretty(&info).map_err(|x| e(&x))?;
        outputs.push(OutputFile {
            path: info_rel.clone(),
            rows: 0,
            bytes: body.len() as u64,
        });
        self.root.write(&info_rel, body.into()).map_err(|x| e(&x))?;
        let series = crate::chart::LossSeries {
            train: log.iter().map(|r| (r.step as f64, r.bc as f64)).collect(),
            validation: log.iter().map(|r| (r.step as f64, r.flow as f64)).collect(),
        };
        let png = crate::chart::curves(
            &series,
            None,
            crate::chart::ChartLabels {
                y: "MSE (LOG)",
                first: "ACTION CHUNK (NORMALISED)",
                second: "FLOW (SCALED)",
                baseline: "",
            },
        )
        .map_err(|x| e(&x))?;
        let png_rel = format!("{dir}/loss.png");
        outputs.push(OutputFile {
            path: png_rel.clone(),
            rows: 0,
            bytes: png.len() as u64,
        });
        self.root.write(&png_rel, png.into()).map_err(|x| e(&x))?;
        let loss_rel = layout::policy_loss_part(name);
        let (rows, bytes) = write_loss_log(&self.root, &loss_rel, log).map_err(|x| e(&x))?;
        outputs.push(OutputFile {
            path: loss_rel,
            rows,
            bytes,
        });
        Ok(outputs)
    }

    fn save_checkpoint(
        &self,
        policy: &Policy,
        adam: &Adam,
        log: &[LogRow],
    ) -> Result<(), ModelError> {
        use crate::model::checkpoint::{column, save};
        let cols = vec![
            (
                "loss".to_string(),
                column(log.iter().map(|r| r.loss).collect())?,
            ),
            (
                "bc".to_string(),
                column(log.iter().map(|r| r.bc).collect())?,
            ),
            (
                "flow".to_string(),
                column(log.iter().map(|r| r.flow).collect())?,
            ),
            (
                "lr".to_string(),
                column(log.iter().map(|r| r.lr).collect())?,
            ),
        ];
        let state = serde_json::json!({ "run_id": self.run_id, "config": policy.config });
        save(
            &self.root,
            &self.checkpoint_path(),
            META_CHECKPOINT,
            policy.tensors(),
            adam,
            cols,
            state,
        )
    }

    /// The last checkpoint's policy, optimiser, log and next step, if any.
    #[allow(clippy::type_complexity)]
    fn load_checkpoint(
        &self,
    ) -> Result<Option<(Policy, Adam, Vec<LogRow>, u64)>, models::ModelStoreError> {
        let Some(c) =
            crate::model::checkpoint::load(&self.root, &self.checkpoint_path(), META_CHECKPOINT)?
        else {
            return Ok(None);
        };
        let config: PolicyConfig = c.state_field("config")?;
        let policy = Policy::from_tensors(config, &c.params()).map_err(|e| c.bad(e.to_string()))?;
        let adam = c.adam(policy.params.keys())?;
        let (loss, bc, flow) = (
            c.log::<f32>("loss")?,
            c.log::<f32>("bc")?,
            c.log::<f32>("flow")?,
        );
        let lr = c.log::<f64>("lr")?;
        let log = (0..loss.len())
            .map(|i| LogRow {
                step: i as u64,
                lr: lr[i],
                loss: loss[i],
                bc: bc[i],
                flow: flow[i],
            })
            .collect();
        let step = adam.step;
        Ok(Some((policy, adam, log, step)))
    }
}

/// The columns of the loss log file.
pub fn loss_schema() -> Arc<Schema> {
    Arc::new(Schema::new_with_metadata(
        crate::schema::policy_loss_fields(),
        crate::schema::table_metadata(layout::POLICY_LOSS),
    ))
}

fn write_loss_log(
    root: &Root,
    rel: &str,
    log: &[LogRow],
) -> Result<(u64, u64), crate::store::parquet::WriteError> {
    let schema = loss_schema();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from(
            log.iter().map(|r| r.step).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            log.iter().map(|r| r.lr).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.loss).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.bc).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.flow).collect::<Vec<_>>(),
        )),
    ];
    crate::store::parquet::write_columns(root, rel, &schema, cols)
}

impl Stage for TrainPolicyStage {
    type Work<'a> = ();

    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.run_id.clone()
    }

    fn units(&self) -> Result<Vec<Unit<()>>, JobError> {
        let spec = UnitSpec {
            id: self.run_id.clone(),
            inputs: self
                .target
                .iter()
                .chain(&self.retrieved)
                .map(|f| InputFingerprint {
                    path: f.info.rel.clone(),
                    size: f.info.size,
                    version: f.info.version.clone(),
                })
                .collect(),
            config_hash: self.run_id.clone(),
        };
        Ok(vec![Unit { spec, work: () }])
    }

    fn run_unit(&self, _work: &(), ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        self.train(ctx)
    }
}
