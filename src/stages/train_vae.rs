//! `flowret train-vae`: trains the motion VAE on the `flows` table, checkpointed and
//! resumable, and writes the model under `models/<model-id>/`.
//!
//! The whole training run is one job unit (its id is a hash of the inputs and options), so
//! the engine skips a finished run and reruns an unfinished one; inside the unit, a
//! checkpoint every `checkpoint_every` steps (`models/_runs/<run>/checkpoint.safetensors`:
//! weights, Adam moments, step, the loss log so far, the resolved config) lets a killed run
//! continue where it stopped. The loss log lands in `vae_loss/model=<id>/loss.parquet`. Every random draw is a function of (seed, step), and the data
//! stream a function of (seed, footers), so the resumed run reproduces the uninterrupted one.

use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, Float32Array, Float64Array, StringArray, UInt64Array};
use arrow::datatypes::Schema;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::input::{
    flow_files, frame_files, InputFile, InputSource, StreamConfig, TrainData, VaeDataError,
};
use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, Unit, UnitContext, UnitFailure, UnitOutcome,
    UnitSpec,
};
use crate::model::adam::{Adam, AdamConfig};
use crate::model::store::{self as models, MODELS};
use crate::model::trainer::Trainer;
use crate::model::vae::{
    Arch, InputKind, Vae, VaeConfig, VaeInput, COLOUR_PLANES, DEFAULT_BETA, LOG_STD_RANGE,
};
use crate::model::{rng, ModelError};
use crate::store::{layout, Root};

/// Stage name, the ledger folder.
pub const STAGE: &str = "train-vae";
/// Bumped when training's result for the same inputs and options changes.
pub const TRAIN_VERSION: u32 = 1;
/// Random stream of the reparameterisation noise.
const STREAM_NOISE: u64 = 3 << 32;
/// Model input side the CPU default pools flows down to (64x64: the JAX peer's size).
pub const CPU_INPUT_SIDE: usize = 64;
/// Key of the checkpoint's metadata holding its state.
const META_CHECKPOINT: &str = "flowret.checkpoint";

/// What the user asks of a training run: the `flowret train-vae` flags and the keys of
/// `[[train_vae]]` in a pipeline file (one declaration for both; missing keys default).
/// Everything here is part of the run's identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainVaeOptions {
    /// Datasets to train on (`--dataset a b` or repeated; default: every dataset with flows,
    /// or with frames for image-action models).
    pub datasets: Vec<String>,
    /// What the model reads: flow (FlowRetrieval's motion VAE) or image-action (Behavior
    /// Retrieval's VAE over a camera's pictures and the actions).
    pub input: InputKind,
    /// Camera of image-action models (default: each frames file's primary camera).
    pub camera: Option<String>,
    /// Side image-action pictures are resized to (the model input is side x side).
    pub image_side: usize,
    pub steps: u64,
    pub seed: u64,
    pub batch: usize,
    pub arch: Arch,
    /// Latent dimension D of the embedding.
    pub latent: usize,
    /// Encoder widths, comma-separated (default: small 32,64,128,256; resnet18's stage widths
    /// 64,128,256,512; the decoder mirrors them).
    pub channels: Option<Vec<usize>>,
    /// Average-pooling factor from stored flows to the model input (default: down to
    /// [`CPU_INPUT_SIDE`] px).
    pub pool: Option<usize>,
    /// Multiplier of flow values before the encoder (default: 1 / RMS of the first chunk's
    /// training flows).
    pub input_scale: Option<f32>,
    pub lr: f64,
    /// Linear warm-up steps (default: 5% of --steps, at most the authors' 2,000).
    pub warmup_steps: Option<u64>,
    /// Decoupled weight decay (AdamW; 0 = Adam).
    pub weight_decay: f64,
    /// KL weight.
    pub beta: f64,
    pub checkpoint_every: u64,
    pub eval_every: u64,
    /// Share of episodes held out for validation.
    pub val_fraction: f64,
    /// Most validation rows evaluated.
    pub val_rows: usize,
    /// Memory for buffered training rows, in MiB.
    pub buffer_mib: usize,
}

/// Default training steps.
pub const DEFAULT_STEPS: u64 = 1000;
/// Default batch (the authors' 256 is for accelerators).
pub const DEFAULT_BATCH: usize = 64;
/// Default latent width.
pub const DEFAULT_LATENT: usize = 64;
/// Default steps between checkpoints and between validations.
pub const DEFAULT_EVERY: u64 = 100;
/// Default share of episodes held out.
pub const DEFAULT_VAL_FRACTION: f64 = 0.1;
/// Default most validation rows.
pub const DEFAULT_VAL_ROWS: usize = 2048;
/// Default buffer for training rows, MiB.
pub const DEFAULT_BUFFER_MIB: usize = 512;

impl Default for TrainVaeOptions {
    fn default() -> Self {
        TrainVaeOptions {
            datasets: vec![],
            input: InputKind::Flow,
            camera: None,
            image_side: CPU_INPUT_SIDE,
            steps: DEFAULT_STEPS,
            seed: 0,
            batch: DEFAULT_BATCH,
            arch: Arch::Small,
            latent: DEFAULT_LATENT,
            channels: None,
            pool: None,
            input_scale: None,
            lr: AdamConfig::default().lr,
            warmup_steps: None,
            weight_decay: 0.0,
            beta: DEFAULT_BETA,
            checkpoint_every: DEFAULT_EVERY,
            eval_every: DEFAULT_EVERY,
            val_fraction: DEFAULT_VAL_FRACTION,
            val_rows: DEFAULT_VAL_ROWS,
            buffer_mib: DEFAULT_BUFFER_MIB,
        }
    }
}

/// Errors setting up a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainVaeError {
    #[error(transparent)]
    Data(#[from] VaeDataError),
    #[error("{0}")]
    Options(String),
}

/// The training summary stored as `models/<id>/model.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelInfo {
    pub model_id: String,
    pub run_id: String,
    pub config: VaeConfig,
    pub options: TrainVaeOptions,
    pub adam: AdamConfig,
    pub parameters: usize,
    pub forward_flops_per_sample: u64,
    pub datasets: Vec<String>,
    pub train_rows: usize,
    pub validation_rows: usize,
    /// Validation MSE of the reconstruction from `mu`, px² at the model input resolution
    /// (image-action models: in normalised input units).
    pub val_mse_px2: Option<f64>,
    /// Validation MSE of predicting the training mean input, in the same units (the trivial
    /// baseline).
    pub baseline_mse_px2: Option<f64>,
    pub final_train_loss: f64,
}

/// One row of the loss log.
#[derive(Debug, Clone, PartialEq)]
struct LogRow {
    step: u64,
    validation: bool,
    lr: f64,
    loss: f32,
    mse: f32,
    kl: f32,
}

/// The shape of the data a run trains on, known from the footers.
#[derive(Debug, Clone, PartialEq)]
enum DataShape {
    /// Flow fields of this (height, width).
    Flow { height: usize, width: usize },
    /// Pictures of `camera` (`None`: each file's primary camera) with actions of `action_dim`
    /// values.
    ImageAction {
        camera: Option<String>,
        action_dim: usize,
    },
}

/// What training measures on its first chunk before the model exists.
struct InputStats {
    scale: f32,
    action_mean: Vec<f32>,
    action_std: Vec<f32>,
}

impl InputStats {
    /// Neutral statistics, for checking the options' shapes.
    fn neutral(shape: &DataShape) -> Self {
        let n = match shape {
            DataShape::Flow { .. } => 0,
            DataShape::ImageAction { action_dim, .. } => *action_dim,
        };
        InputStats {
            scale: 1.0,
            action_mean: vec![0.0; n],
            action_std: vec![1.0; n],
        }
    }
}

/// A training job over the flows (or the frames) of some datasets.
pub struct TrainVaeStage {
    root: Root,
    opts: TrainVaeOptions,
    files: Vec<InputFile>,
    shape: DataShape,
    run_id: String,
    progress: bool,
}

impl TrainVaeStage {
    /// Lists the flows to train on and checks the options.
    pub fn new(root: &Root, opts: TrainVaeOptions, progress: bool) -> Result<Self, TrainVaeError> {
        let bad = |m: String| Err(TrainVaeError::Options(m));
        if opts.steps == 0 || opts.batch == 0 || opts.checkpoint_every == 0 || opts.eval_every == 0
        {
            return bad(
                "--steps, --batch, --checkpoint-every and --eval-every must be at least 1".into(),
            );
        }
        if !(0.0..1.0).contains(&opts.val_fraction) {
            return bad(format!(
                "--val-fraction {} must be in [0, 1)",
                opts.val_fraction
            ));
        }
        if opts.input == InputKind::ImageAction
            && (opts.pool.is_some() || opts.input_scale.is_some())
        {
            return bad(
                "--pool and --input-scale apply to flow models; image-action models read --image-side pictures, normalised by the training data".into(),
            );
        }
        if opts.input == InputKind::Flow && opts.camera.is_some() {
            return bad("--camera applies to image-action models (flows have their camera)".into());
        }
        let (files, shape) = match opts.input {
            InputKind::Flow => {
                let files = flow_files(root, &opts.datasets)?;
                let (height, width) = files.first().map_or((0, 0), |f| (f.height, f.width));
                (files, DataShape::Flow { height, width })
            }
            InputKind::ImageAction => {
                let f = frame_files(root, &opts.datasets, opts.camera.as_deref())?;
                let shape = DataShape::ImageAction {
                    camera: opts.camera.clone(),
                    action_dim: f.action_dim,
                };
                (f.files, shape)
            }
        };
        model_config(&opts, &shape, &InputStats::neutral(&shape))
            .validate()
            .map_err(|e| TrainVaeError::Options(format!("{}: {e}", root.display())))?;
        let mut h = Sha256::new();
        h.update(serde_json::json!({ "version": TRAIN_VERSION, "options": opts }).to_string());
        for f in &files {
            h.update(format!(
                "{}\u{1f}{}\u{1f}{}\n",
                f.info.rel, f.info.size, f.info.version
            ));
        }
        let run_id = hex::encode(&h.finalize()[..8]);
        Ok(TrainVaeStage {
            root: root.clone(),
            opts,
            files,
            shape,
            run_id,
            progress,
        })
    }

    /// The run's id (its checkpoint folder and ledger unit).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    fn checkpoint_path(&self) -> String {
        format!("{MODELS}/_runs/{}/checkpoint.safetensors", self.run_id)
    }

    fn adam_config(&self) -> AdamConfig {
        let warmup = self
            .opts
            .warmup_steps
            .unwrap_or_else(|| (self.opts.steps / 20).clamp(1, AdamConfig::default().warmup_steps));
        AdamConfig {
            lr: self.opts.lr,
            weight_decay: self.opts.weight_decay,
            warmup_steps: warmup,
            total_steps: self.opts.steps,
            ..AdamConfig::default()
        }
    }

    fn train(&self, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
        let err = |e: &dyn std::fmt::Display| e.to_string();
        // Checked by `new`; the statistics do not change the shapes.
        let probe = model_config(&self.opts, &self.shape, &InputStats::neutral(&self.shape));
        let row_bytes = probe.input_len() * 4;
        let stream = StreamConfig {
            seed: self.opts.seed,
            batch: self.opts.batch,
            buffer_rows: ((self.opts.buffer_mib << 20) / row_bytes).max(self.opts.batch),
            source: InputSource::of(&probe),
            val_fraction: self.opts.val_fraction,
            val_rows: self.opts.val_rows,
        };
        let mut data =
            TrainData::new(&self.root, self.files.clone(), stream).map_err(|e| err(&e))?;
        let len = data.input_len;

        // Input statistics from the first chunk, then the baseline's mean input (normalised).
        let (n0, rows0) = data.first_chunk_rows().map_err(|e| err(&e))?;
        let stats = self.input_stats(&rows0[..n0 * len], len);
        let fresh = model_config(&self.opts, &self.shape, &stats);
        let mut mean_input = vec![0.0f64; len];
        for r in rows0.chunks_exact(len).take(n0) {
            let mut r = r.to_vec();
            fresh.normalise(&mut r);
            for (m, v) in mean_input.iter_mut().zip(&r) {
                *m += *v as f64;
            }
        }
        mean_input.iter_mut().for_each(|m| *m /= n0.max(1) as f64);

        let val = data.validation().map_err(|e| err(&e))?;
        let n_val = val.len() / len;
        let s2 = (fresh.input_scale as f64).powi(2);
        let baseline = (n_val > 0).then(|| {
            val.chunks_exact(len)
                .flat_map(|r| {
                    let mut r = r.to_vec();
                    fresh.normalise(&mut r);
                    r.into_iter()
                        .zip(&mean_input)
                        .map(|(v, m)| (v as f64 - m).powi(2))
                        .collect::<Vec<_>>()
                })
                .sum::<f64>()
                / (n_val * len) as f64
                / s2
        });

        let adam_cfg = self.adam_config();
        let (vae, adam, mut log, start) = match self.load_checkpoint().map_err(|e| err(&e))? {
            Some(c) => c,
            None => {
                let vae = Vae::new(fresh.clone(), self.opts.seed).map_err(|e| err(&e))?;
                let sizes: Vec<usize> = vae.params.values().map(|v| v.elem_count()).collect();
                (vae, Adam::new(adam_cfg.clone(), &sizes), Vec::new(), 0)
            }
        };
        let cfg = vae.config.clone();
        let mut trainer = Trainer::new(vae, adam).map_err(|e| err(&e))?;
        let bar = crate::job::progress::step_bar(STAGE, self.opts.steps, start, self.progress);
        let started = Instant::now();
        let b = self.opts.batch;
        let d = cfg.latent;
        for step in start..self.opts.steps {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let x = data.batch(step).map_err(|e| err(&e))?;
            let xt = cfg.input_tensor(x).map_err(|e| err(&e))?;
            let base = step * (b * d) as u64;
            let eps: Vec<f32> = (0..(b * d) as u64)
                .map(|i| rng::normal(self.opts.seed, STREAM_NOISE, base + i))
                .collect();
            let eps = Tensor::from_vec(eps, (b, d), &Device::Cpu).map_err(|e| err(&e))?;
            let (parts, lr) = trainer.step(&xt, &eps).map_err(|e| err(&e))?;
            let scalar = |t: &Tensor| t.to_scalar::<f32>().map_err(|e| err(&e));
            let row = LogRow {
                step,
                validation: false,
                lr,
                loss: scalar(&parts.loss)?,
                mse: scalar(&parts.mse)?,
                kl: scalar(&parts.kl)?,
            };
            if !row.loss.is_finite() {
                return Err(UnitFailure::failed(format!(
                    "training diverged at step {step}: loss {} (lower --lr or set --input-scale)",
                    row.loss
                )));
            }
            log.push(row);
            let done = step + 1;
            if (done % self.opts.eval_every == 0 || done == self.opts.steps) && n_val > 0 {
                log.push(validate(&trainer.model, &val, n_val, b, done - 1).map_err(|e| err(&e))?);
            }
            if done % self.opts.checkpoint_every == 0 && done < self.opts.steps {
                self.save_checkpoint(&trainer.model, &trainer.adam, &log)
                    .map_err(|e| err(&e))?;
            }
            let trained = (done - start) as f64 * b as f64;
            bar.set_position(done);
            bar.set_message(format!(
                "loss {:.4}  {:.0} samples/s",
                log.iter()
                    .rev()
                    .find(|r| !r.validation)
                    .map_or(0.0, |r| r.loss),
                trained / started.elapsed().as_secs_f64().max(1e-9)
            ));
        }
        bar.finish_and_clear();
        let Trainer {
            model: vae, adam, ..
        } = trainer;

        let model_id = models::write_weights(&self.root, &vae).map_err(|e| err(&e))?;
        let mut outputs = Vec::new();
        let weights = models::weights_path(&model_id);
        let loss_rel = layout::vae_loss_part(&model_id);
        let (rows, bytes) = write_loss_log(&self.root, &loss_rel, &model_id, &log, cfg.input_scale)
            .map_err(|e| err(&e))?;
        let png = crate::chart::loss_curve(&loss_series(&log, cfg.input_scale), baseline)
            .map_err(|e| err(&e))?;
        let png_rel = format!("{MODELS}/{model_id}/loss.png");
        self.root.write(&png_rel, png.into()).map_err(|e| err(&e))?;
        let info = ModelInfo {
            model_id: model_id.clone(),
            run_id: self.run_id.clone(),
            parameters: vae.parameter_count(),
            forward_flops_per_sample: cfg.forward_flops(),
            config: cfg,
            options: self.opts.clone(),
            adam: adam.config.clone(),
            datasets: {
                let mut d: Vec<String> = self.files.iter().map(|f| f.dataset.clone()).collect();
                d.dedup();
                d
            },
            train_rows: data.train_rows(),
            validation_rows: n_val,
            val_mse_px2: log
                .iter()
                .rev()
                .find(|r| r.validation)
                .map(|r| r.mse as f64 / s2),
            baseline_mse_px2: baseline,
            final_train_loss: log
                .iter()
                .rev()
                .find(|r| !r.validation)
                .map_or(f64::NAN, |r| r.loss as f64),
        };
        models::write_info(&self.root, &model_id, &info).map_err(|e| err(&e))?;
        models::set_latest(&self.root, &model_id, self.opts.input).map_err(|e| err(&e))?;
        let listed = self
            .root
            .list(&format!("{MODELS}/{model_id}"))
            .map_err(|e| err(&e))?;
        for rel in [weights, models::info_path(&model_id), png_rel] {
            let size = listed.iter().find(|o| o.rel == rel).map_or(0, |o| o.size);
            outputs.push(OutputFile {
                path: rel,
                rows: 0,
                bytes: size,
            });
        }
        outputs.push(OutputFile {
            path: loss_rel,
            rows,
            bytes,
        });
        self.root
            .delete(&self.checkpoint_path())
            .map_err(|e| err(&e))?;
        if let Some(dir) = self.root.local_path() {
            // Object stores have no folders; a local root keeps no empty run folder either.
            let _ = std::fs::remove_dir(dir.join(format!("{MODELS}/_runs/{}", self.run_id)));
            let _ = std::fs::remove_dir(dir.join(format!("{MODELS}/_runs")));
        }
        ctx.add_rows(self.opts.steps);
        Ok(UnitOutcome {
            outputs,
            rows: self.opts.steps,
            quarantined: vec![],
        })
    }

    /// The input scale (flows: 1 / RMS unless set) or the per-dimension action mean and
    /// standard deviation (image-action) of `rows`, raw inputs of `len` values each.
    fn input_stats(&self, rows: &[f32], len: usize) -> InputStats {
        let n = (rows.len() / len.max(1)).max(1) as f64;
        match &self.shape {
            DataShape::Flow { .. } => {
                let sq: f64 = rows.iter().map(|v| (*v as f64).powi(2)).sum();
                let rms = (sq / (n * len as f64)).sqrt();
                let auto = if rms > 0.0 { (1.0 / rms) as f32 } else { 1.0 };
                InputStats {
                    scale: self.opts.input_scale.unwrap_or(auto),
                    action_mean: vec![],
                    action_std: vec![],
                }
            }
            DataShape::ImageAction { action_dim, .. } => {
                // The action is repeated at every pixel: the first pixel's copy is enough.
                let (mean, std) = crate::model::mean_std(
                    rows.chunks_exact(len)
                        .map(|r| &r[COLOUR_PLANES..COLOUR_PLANES + action_dim]),
                    *action_dim,
                );
                InputStats {
                    scale: 1.0,
                    action_mean: mean,
                    action_std: std,
                }
            }
        }
    }

    fn save_checkpoint(&self, vae: &Vae, adam: &Adam, log: &[LogRow]) -> Result<(), ModelError> {
        use crate::model::checkpoint::{column, save};
        let cols = vec![
            (
                "loss".to_string(),
                column(log.iter().map(|r| r.loss).collect())?,
            ),
            (
                "mse".to_string(),
                column(log.iter().map(|r| r.mse).collect())?,
            ),
            (
                "kl".to_string(),
                column(log.iter().map(|r| r.kl).collect())?,
            ),
            (
                "lr".to_string(),
                column(log.iter().map(|r| r.lr).collect())?,
            ),
            (
                "step".to_string(),
                column(
                    log.iter()
                        .map(|r| r.step as u32 | if r.validation { 1 << 31 } else { 0 })
                        .collect(),
                )?,
            ),
        ];
        let state = serde_json::json!({ "run_id": self.run_id, "config": vae.config });
        save(
            &self.root,
            &self.checkpoint_path(),
            META_CHECKPOINT,
            vae.tensors(),
            adam,
            cols,
            state,
        )
    }

    /// The state of the last checkpoint, if any: model, optimiser, log, next step.
    #[allow(clippy::type_complexity)]
    fn load_checkpoint(
        &self,
    ) -> Result<Option<(Vae, Adam, Vec<LogRow>, u64)>, models::ModelStoreError> {
        let Some(c) =
            crate::model::checkpoint::load(&self.root, &self.checkpoint_path(), META_CHECKPOINT)?
        else {
            return Ok(None);
        };
        let config: VaeConfig = c.state_field("config")?;
        let vae = Vae::from_tensors(config, &c.params()).map_err(|e| c.bad(e.to_string()))?;
        let adam = c.adam(vae.params.keys())?;
        let (loss, mse, kl) = (
            c.log::<f32>("loss")?,
            c.log::<f32>("mse")?,
            c.log::<f32>("kl")?,
        );
        let (lr, steps) = (c.log::<f64>("lr")?, c.log::<u32>("step")?);
        let log: Vec<LogRow> = (0..loss.len())
            .map(|i| LogRow {
                step: (steps[i] & !(1 << 31)) as u64,
                validation: steps[i] >> 31 == 1,
                lr: lr[i],
                loss: loss[i],
                mse: mse[i],
                kl: kl[i],
            })
            .collect();
        let step = adam.step;
        Ok(Some((vae, adam, log, step)))
    }
}

/// The network the options ask for, reading data of `shape` normalised by `stats`.
fn model_config(opts: &TrainVaeOptions, shape: &DataShape, stats: &InputStats) -> VaeConfig {
    let (height, width, pool, input) = match shape {
        DataShape::Flow { height, width } => {
            let pool = opts
                .pool
                .unwrap_or_else(|| (height.max(width) / CPU_INPUT_SIDE).max(1));
            (*height, *width, pool, VaeInput::Flow)
        }
        DataShape::ImageAction { camera, action_dim } => (
            opts.image_side,
            opts.image_side,
            1,
            VaeInput::ImageAction {
                camera: camera.clone(),
                action_dim: *action_dim,
                action_mean: stats.action_mean.clone(),
                action_std: stats.action_std.clone(),
            },
        ),
    };
    VaeConfig {
        arch: opts.arch,
        input,
        flow_height: height,
        flow_width: width,
        pool,
        input_scale: stats.scale,
        latent: opts.latent,
        channels: opts
            .channels
            .clone()
            .unwrap_or_else(|| opts.arch.default_channels()),
        log_std_min: LOG_STD_RANGE.0,
        log_std_max: LOG_STD_RANGE.1,
        beta: opts.beta,
    }
}

/// Validation loss from `mu` (no sampling) over `n` rows, in batches of `b`.
fn validate(vae: &Vae, val: &[f32], n: usize, b: usize, step: u64) -> Result<LogRow, ModelError> {
    let cfg = &vae.config;
    let len = cfg.input_len();
    let (mut se, mut kl) = (0.0f64, 0.0f64);
    for start in (0..n).step_by(b) {
        let m = b.min(n - start);
        let xt = cfg.input_tensor(val[start * len..(start + m) * len].to_vec())?;
        let (mu, log_std) = vae.encode(&xt)?;
        let recon = vae.decode(&mu)?;
        se += (recon - &xt)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        kl += Vae::kl(&mu, &log_std)?.sum_all()?.to_scalar::<f32>()? as f64;
    }
    let mse = (se / (n * len) as f64) as f32;
    let kl = (kl / n as f64) as f32;
    Ok(LogRow {
        step,
        validation: true,
        lr: f64::NAN,
        loss: mse + (cfg.beta as f32) * kl,
        mse,
        kl,
    })
}

fn loss_series(log: &[LogRow], scale: f32) -> crate::chart::LossSeries {
    let s2 = (scale as f64).powi(2);
    let pick = |v: bool| {
        log.iter()
            .filter(|r| r.validation == v)
            .map(|r| (r.step as f64, r.mse as f64 / s2))
            .collect()
    };
    crate::chart::LossSeries {
        train: pick(false),
        validation: pick(true),
    }
}

/// The columns of the loss log (`vae_loss/model=<id>/loss.parquet`, SQL table `vae_loss`).
pub fn loss_schema() -> Arc<Schema> {
    let mut meta = crate::schema::table_metadata("vae_loss");
    meta.insert(
        "flowret.mse_unit".into(),
        "mse: model input units (pixels x input_scale); mse_px2: pixels squared".into(),
    );
    Arc::new(Schema::new_with_metadata(
        crate::schema::vae_loss_fields(),
        meta,
    ))
}

fn write_loss_log(
    root: &Root,
    rel: &str,
    model_id: &str,
    log: &[LogRow],
    scale: f32,
) -> Result<(u64, u64), crate::store::parquet::WriteError> {
    let schema = loss_schema();
    let n = log.len();
    let s2 = scale * scale;
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![model_id; n])),
        Arc::new(UInt64Array::from(
            log.iter().map(|r| r.step).collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from(
            log.iter()
                .map(|r| if r.validation { "validation" } else { "train" })
                .collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            log.iter()
                .map(|r| (!r.validation).then_some(r.lr))
                .collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.loss).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.mse).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.kl).collect::<Vec<_>>(),
        )),
        Arc::new(Float32Array::from(
            log.iter().map(|r| r.mse / s2).collect::<Vec<_>>(),
        )),
    ];
    crate::store::parquet::write_columns(root, rel, &schema, cols)
}

impl Stage for TrainVaeStage {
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
                .files
                .iter()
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

/// The model id a finished run produced, from its ledger record.
pub fn trained_model(root: &Root, run_id: &str) -> Result<Option<String>, JobError> {
    let recs = crate::job::ledger::read_records(root, STAGE)?;
    Ok(recs
        .into_iter()
        .find(|r| r.unit == run_id && r.status == crate::job::UnitStatus::Done)
        .and_then(|r| {
            r.outputs.iter().find_map(|o| {
                o.path
                    .strip_prefix(&format!("{MODELS}/"))?
                    .strip_suffix("/model.safetensors")
                    .map(str::to_string)
            })
        }))
}
