//! `flowret train-vae`: trains the motion VAE on the `flows` table, checkpointed and
//! resumable, and writes the model under `models/<model-id>/`.
//!
//! The whole training run is one job unit (its id is a hash of the inputs and options), so
//! the engine skips a finished run and reruns an unfinished one; inside the unit, a
//! checkpoint every `checkpoint_every` steps (`models/_runs/<run>/checkpoint.safetensors`:
//! weights, Adam moments, step, the loss log so far, the resolved config) lets a killed run
//! continue where it stopped. The loss log lands in `vae_loss/model=<id>/loss.parquet`. Every random draw is a function of (seed, step), and the data
//! stream a function of (seed, footers), so the resumed run reproduces the uninterrupted one.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{ArrayRef, Float32Array, Float64Array, StringArray, UInt64Array};
use arrow::datatypes::Schema;
use arrow::record_batch::RecordBatch;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::vae_data::{flow_files, FlowDataError, StreamConfig, TrainData};
use crate::job::{
    InputFingerprint, JobError, OutputFile, Stage, UnitContext, UnitFailure, UnitOutcome, UnitSpec,
};
use crate::model::adam::{Adam, AdamConfig, Moments};
use crate::model::store::{self as models, MODELS};
use crate::model::trainer::Trainer;
use crate::model::vae::{Arch, Vae, VaeConfig, DEFAULT_BETA, LOG_STD_RANGE, SMALL_CHANNELS};
use crate::model::{rng, ModelError};
use crate::store::parquet::TableWriter;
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

/// What the user asks of a training run. Everything here is part of the run's identity.
/// Pipeline files' `[[train_vae]]` tables take the same keys (missing ones default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainVaeOptions {
    /// Datasets to train on; empty means every dataset with flows.
    pub datasets: Vec<String>,
    pub steps: u64,
    pub seed: u64,
    pub batch: usize,
    pub arch: Arch,
    pub latent: usize,
    /// Encoder widths; `None` is the architecture's default.
    pub channels: Option<Vec<usize>>,
    /// Pooling factor from stored flows to the model input; `None` pools to at most
    /// [`CPU_INPUT_SIDE`] px.
    pub pool: Option<usize>,
    /// Input multiplier; `None` is 1 / RMS of the first chunk's training flows.
    pub input_scale: Option<f32>,
    pub lr: f64,
    /// Warm-up steps; `None` is 5% of the steps, at most the authors' 2,000.
    pub warmup_steps: Option<u64>,
    pub weight_decay: f64,
    pub beta: f64,
    pub checkpoint_every: u64,
    pub eval_every: u64,
    pub val_fraction: f64,
    pub val_rows: usize,
    /// Memory for buffered training rows, in MiB.
    pub buffer_mib: usize,
}

impl Default for TrainVaeOptions {
    fn default() -> Self {
        TrainVaeOptions {
            datasets: vec![],
            steps: 1000,
            seed: 0,
            batch: 64,
            arch: Arch::Small,
            latent: 64,
            channels: None,
            pool: None,
            input_scale: None,
            lr: AdamConfig::default().lr,
            warmup_steps: None,
            weight_decay: 0.0,
            beta: DEFAULT_BETA,
            checkpoint_every: 100,
            eval_every: 100,
            val_fraction: 0.1,
            val_rows: 2048,
            buffer_mib: 512,
        }
    }
}

/// Errors setting up a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainVaeError {
    #[error(transparent)]
    Data(#[from] FlowDataError),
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
    /// Validation MSE of the reconstruction from `mu`, px² at the model input resolution.
    pub val_mse_px2: Option<f64>,
    /// Validation MSE of predicting the training mean field, px² (the trivial baseline).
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

/// A training job over the flows of some datasets.
pub struct TrainVaeStage {
    root: Root,
    opts: TrainVaeOptions,
    files: Vec<super::vae_data::FlowFile>,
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
        let files = flow_files(root, &opts.datasets)?;
        let (h, w) = files.first().map_or((0, 0), |f| (f.height, f.width));
        model_config(&opts, h, w, 1.0)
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
        let (height, width) = (self.files[0].height, self.files[0].width);
        // Checked by `new`; the scale does not change the shapes.
        let probe = model_config(&self.opts, height, width, 1.0);
        let row_bytes = probe.input_len() * 4;
        let stream = StreamConfig {
            seed: self.opts.seed,
            batch: self.opts.batch,
            buffer_rows: ((self.opts.buffer_mib << 20) / row_bytes).max(self.opts.batch),
            pool: probe.pool,
            val_fraction: self.opts.val_fraction,
            val_rows: self.opts.val_rows,
        };
        let mut data =
            TrainData::new(&self.root, self.files.clone(), stream).map_err(|e| err(&e))?;
        let len = data.input_len;

        // Input statistics from the first chunk: the scale and the baseline's mean field.
        let (n0, rows0) = data.first_chunk_rows().map_err(|e| err(&e))?;
        let mut mean_field = vec![0.0f64; len];
        let mut sq = 0.0f64;
        for r in rows0.chunks_exact(len).take(n0) {
            for (m, v) in mean_field.iter_mut().zip(r) {
                *m += *v as f64;
                sq += (*v as f64) * (*v as f64);
            }
        }
        let count = n0.max(1) as f64;
        mean_field.iter_mut().for_each(|m| *m /= count);
        let rms = (sq / (count * len as f64)).sqrt();
        let auto_scale = if rms > 0.0 { (1.0 / rms) as f32 } else { 1.0 };
        let scale = self.opts.input_scale.unwrap_or(auto_scale);

        let val = data.validation().map_err(|e| err(&e))?;
        let n_val = val.len() / len;
        let baseline = (n_val > 0).then(|| {
            val.chunks_exact(len)
                .flat_map(|r| {
                    r.iter()
                        .zip(&mean_field)
                        .map(|(v, m)| (*v as f64 - m).powi(2))
                })
                .sum::<f64>()
                / (n_val * len) as f64
        });

        let adam_cfg = self.adam_config();
        let (vae, adam, mut log, start) = match self.load_checkpoint().map_err(|e| err(&e))? {
            Some(c) => c,
            None => {
                let cfg = model_config(&self.opts, height, width, scale);
                let vae = Vae::new(cfg, self.opts.seed).map_err(|e| err(&e))?;
                let sizes: Vec<usize> = vae.params.values().map(|v| v.elem_count()).collect();
                (vae, Adam::new(adam_cfg.clone(), &sizes), Vec::new(), 0)
            }
        };
        let cfg = vae.config.clone();
        let (ih, iw) = cfg.input_size();
        let mut trainer = Trainer::new(vae, adam).map_err(|e| err(&e))?;
        let bar = progress_bar(self.opts.steps, start, self.progress);
        let started = Instant::now();
        let b = self.opts.batch;
        let d = cfg.latent;
        for step in start..self.opts.steps {
            if ctx.aborted() {
                return Err(UnitFailure::Aborted);
            }
            let mut x = data.batch(step).map_err(|e| err(&e))?;
            x.iter_mut().for_each(|v| *v *= cfg.input_scale);
            let xt = Tensor::from_vec(x, (b, ih, iw, 2), &Device::Cpu).map_err(|e| err(&e))?;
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
                return Err(UnitFailure::Failed(format!(
                    "training diverged at step {step}: loss {} (lower --lr or set --input-scale)",
                    row.loss
                )));
            }
            log.push(row);
            let done = step + 1;
            if (done % self.opts.eval_every == 0 || done == self.opts.steps) && n_val > 0 {
                log.push(validate(&trainer.vae, &val, n_val, b, done - 1).map_err(|e| err(&e))?);
            }
            if done % self.opts.checkpoint_every == 0 && done < self.opts.steps {
                self.save_checkpoint(&trainer.vae, &trainer.adam, &log)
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
        let Trainer { vae, adam, .. } = trainer;

        let model_id = models::write_weights(&self.root, &vae).map_err(|e| err(&e))?;
        let mut outputs = Vec::new();
        let weights = models::weights_path(&model_id);
        let loss_rel = layout::vae_loss_part(&model_id);
        let (rows, bytes) = write_loss_log(&self.root, &loss_rel, &model_id, &log, cfg.input_scale)
            .map_err(|e| err(&e))?;
        let png = crate::report::plot::loss_curve(&loss_series(&log, cfg.input_scale), baseline)
            .map_err(|e| err(&e))?;
        let png_rel = format!("{MODELS}/{model_id}/loss.png");
        self.root.write(&png_rel, png.into()).map_err(|e| err(&e))?;
        let s2 = (cfg.input_scale as f64).powi(2);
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
        models::set_latest(&self.root, &model_id).map_err(|e| err(&e))?;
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

    fn save_checkpoint(&self, vae: &Vae, adam: &Adam, log: &[LogRow]) -> Result<(), ModelError> {
        let dev = &Device::Cpu;
        let mut tensors = Vec::new();
        for ((name, t), mo) in vae.tensors().into_iter().zip(&adam.moments) {
            let dims = t.dims().to_vec();
            tensors.push((
                format!("adam.m.{name}"),
                Tensor::from_slice(&mo.m, dims.as_slice(), dev)?,
            ));
            tensors.push((
                format!("adam.v.{name}"),
                Tensor::from_slice(&mo.v, dims.as_slice(), dev)?,
            ));
            tensors.push((format!("param.{name}"), t));
        }
        let n = log.len();
        let col = |f: &dyn Fn(&LogRow) -> f32| {
            Tensor::from_vec(log.iter().map(f).collect::<Vec<f32>>(), n, dev)
        };
        tensors.push(("log.loss".into(), col(&|r| r.loss)?));
        tensors.push(("log.mse".into(), col(&|r| r.mse)?));
        tensors.push(("log.kl".into(), col(&|r| r.kl)?));
        tensors.push((
            "log.lr".into(),
            Tensor::from_vec(log.iter().map(|r| r.lr).collect::<Vec<f64>>(), n, dev)?,
        ));
        tensors.push((
            "log.step".into(),
            Tensor::from_vec(
                log.iter()
                    .map(|r| r.step as u32 | if r.validation { 1 << 31 } else { 0 })
                    .collect::<Vec<u32>>(),
                n,
                dev,
            )?,
        ));
        let state = serde_json::json!({
            "run_id": self.run_id,
            "adam_step": adam.step,
            "config": vae.config,
            "adam": adam.config,
        });
        let bytes = models::to_safetensors(
            &tensors,
            HashMap::from([(META_CHECKPOINT.to_string(), state.to_string())]),
        )?;
        self.root
            .write(&self.checkpoint_path(), bytes)
            .map_err(|e| ModelError::Config(e.to_string()))
    }

    /// The state of the last checkpoint, if any: model, optimiser, log, next step.
    #[allow(clippy::type_complexity)]
    fn load_checkpoint(
        &self,
    ) -> Result<Option<(Vae, Adam, Vec<LogRow>, u64)>, models::ModelStoreError> {
        let path = self.checkpoint_path();
        let Some(bytes) = self.root.read(&path)? else {
            return Ok(None);
        };
        let display = format!("{}/{path}", self.root.display().trim_end_matches('/'));
        let bad = |p: String| models::ModelStoreError::Bad {
            path: display.clone(),
            problem: p,
        };
        let (tensors, meta) = models::from_safetensors(&bytes, &display)?;
        let state: serde_json::Value = meta
            .get(META_CHECKPOINT)
            .and_then(|s| serde_json::from_str(s).ok())
            .ok_or_else(|| bad(format!("no {META_CHECKPOINT} metadata")))?;
        let config: VaeConfig =
            serde_json::from_value(state["config"].clone()).map_err(|e| bad(e.to_string()))?;
        let adam_cfg: AdamConfig =
            serde_json::from_value(state["adam"].clone()).map_err(|e| bad(e.to_string()))?;
        let adam_step = state["adam_step"]
            .as_u64()
            .ok_or_else(|| bad("no adam_step".into()))?;
        let params: HashMap<String, Tensor> = tensors
            .iter()
            .filter_map(|(k, t)| Some((k.strip_prefix("param.")?.to_string(), t.clone())))
            .collect();
        let vae = Vae::from_tensors(config, &params).map_err(|e| bad(e.to_string()))?;
        let vec32 = |name: &str| -> Result<Vec<f32>, models::ModelStoreError> {
            tensors
                .get(name)
                .ok_or_else(|| bad(format!("no tensor {name}")))?
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(|e| bad(format!("{name}: {e}")))
        };
        let mut moments = Vec::new();
        for name in vae.params.keys() {
            moments.push(Moments {
                m: vec32(&format!("adam.m.{name}"))?,
                v: vec32(&format!("adam.v.{name}"))?,
            });
        }
        let adam = Adam {
            config: adam_cfg,
            moments,
            step: adam_step,
        };
        let (loss, mse, kl) = (vec32("log.loss")?, vec32("log.mse")?, vec32("log.kl")?);
        let lr = tensors
            .get("log.lr")
            .ok_or_else(|| bad("no tensor log.lr".into()))?
            .to_vec1::<f64>()
            .map_err(|e| bad(e.to_string()))?;
        let steps = tensors
            .get("log.step")
            .ok_or_else(|| bad("no tensor log.step".into()))?
            .to_vec1::<u32>()
            .map_err(|e| bad(e.to_string()))?;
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
        Ok(Some((vae, adam, log, adam_step)))
    }
}

/// The network the options ask for, reading `height x width` flows scaled by `scale`.
fn model_config(opts: &TrainVaeOptions, height: usize, width: usize, scale: f32) -> VaeConfig {
    let pool = opts
        .pool
        .unwrap_or_else(|| (height.max(width) / CPU_INPUT_SIDE).max(1));
    VaeConfig {
        arch: opts.arch,
        flow_height: height,
        flow_width: width,
        pool,
        input_scale: scale,
        latent: opts.latent,
        channels: opts
            .channels
            .clone()
            .unwrap_or_else(|| SMALL_CHANNELS.to_vec()),
        log_std_min: LOG_STD_RANGE.0,
        log_std_max: LOG_STD_RANGE.1,
        beta: opts.beta,
    }
}

/// Validation loss from `mu` (no sampling) over `n` rows, in batches of `b`.
fn validate(vae: &Vae, val: &[f32], n: usize, b: usize, step: u64) -> Result<LogRow, ModelError> {
    let cfg = &vae.config;
    let (ih, iw) = cfg.input_size();
    let len = cfg.input_len();
    let (mut se, mut kl) = (0.0f64, 0.0f64);
    for start in (0..n).step_by(b) {
        let m = b.min(n - start);
        let x: Vec<f32> = val[start * len..(start + m) * len]
            .iter()
            .map(|v| v * cfg.input_scale)
            .collect();
        let xt = Tensor::from_vec(x, (m, ih, iw, 2), &Device::Cpu)?;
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

fn loss_series(log: &[LogRow], scale: f32) -> crate::report::plot::LossSeries {
    let s2 = (scale as f64).powi(2);
    let pick = |v: bool| {
        log.iter()
            .filter(|r| r.validation == v)
            .map(|r| (r.step as f64, r.mse as f64 / s2))
            .collect()
    };
    crate::report::plot::LossSeries {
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
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| {
        crate::store::parquet::WriteError::Parquet {
            path: rel.to_string(),
            source: e.into(),
        }
    })?;
    let mut w = TableWriter::create(root, rel, &schema)?;
    w.write_row_group(&batch)?;
    w.commit()
}

fn progress_bar(steps: u64, start: u64, enabled: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(steps),
        crate::job::progress::draw_target(enabled),
    );
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "train-vae [{bar:30}] step {pos}/{len}  {msg}  {elapsed_precise} eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_position(start);
    bar
}

impl Stage for TrainVaeStage {
    fn name(&self) -> &str {
        STAGE
    }

    fn scope(&self) -> String {
        self.run_id.clone()
    }

    fn units(&self) -> Result<Vec<UnitSpec>, JobError> {
        Ok(vec![UnitSpec {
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
        }])
    }

    fn run_unit(&self, _unit: &UnitSpec, ctx: &UnitContext) -> Result<UnitOutcome, UnitFailure> {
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
