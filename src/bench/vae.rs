//! `flowret bench vae`: training samples/s and encoding frames/s of the motion VAE on one and
//! two threads, beside the JAX/Flax peer (`scripts/peers/flax_vae.py`, the same network) run
//! in the same process tree, at each flow size.
//!
//! Both sides train on the same kind of batch (Gaussian fields with standard deviation 3 px,
//! as the peer draws them) with Adam at lr 3e-4; times exclude one warm-up step (the peer's
//! JIT compilation, our first allocations).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::Serialize;

use super::BenchError;
use crate::model::adam::{Adam, AdamConfig};
use crate::model::rng;
use crate::model::trainer::Trainer;
use crate::model::vae::{Arch, Vae, VaeConfig, DEFAULT_BETA, LOG_STD_RANGE, SMALL_CHANNELS};

/// Standard deviation of the peer's random input fields (`jax.random.normal(...) * 3.0`).
const PEER_INPUT_STD: f32 = 3.0;

/// What to measure.
#[derive(Debug, Clone)]
pub struct VaeBenchOptions {
    pub sizes: Vec<usize>,
    pub latent: usize,
    pub batch: usize,
    /// Timed steps per measurement.
    pub steps: usize,
    pub threads: Vec<usize>,
    /// `(python, script)` of the peer; `None` measures flowret alone.
    pub peer: Option<(String, PathBuf)>,
}

/// One measurement.
#[derive(Debug, Clone, Serialize)]
pub struct VaeBenchRow {
    pub framework: String,
    pub size: usize,
    pub threads: usize,
    pub train_samples_per_s: f64,
    pub encode_frames_per_s: f64,
    /// Training FLOP/s (3x the forward FLOPs per sample: forward, and a backward of twice
    /// its cost), in GFLOP/s.
    pub train_gflops: f64,
    pub encode_gflops: f64,
}

/// Everything the benchmark measured.
#[derive(Debug, Clone, Serialize)]
pub struct VaeBenchReport {
    pub latent: usize,
    pub batch: usize,
    pub parameters: Vec<(usize, usize)>,
    pub forward_flops_per_sample: Vec<(usize, u64)>,
    pub rows: Vec<VaeBenchRow>,
}

/// The peer's network at `size` x `size` input with `latent` dimensions.
pub(super) fn config(size: usize, latent: usize) -> VaeConfig {
    VaeConfig {
        input: crate::model::vae::VaeInput::Flow,
        arch: Arch::Small,
        flow_height: size,
        flow_width: size,
        pool: 1,
        input_scale: 1.0,
        latent,
        channels: SMALL_CHANNELS.to_vec(),
        log_std_min: LOG_STD_RANGE.0,
        log_std_max: LOG_STD_RANGE.1,
        beta: DEFAULT_BETA,
    }
}

fn measure(size: usize, o: &VaeBenchOptions) -> Result<(f64, f64), BenchError> {
    let fail = |e: &dyn std::fmt::Display| BenchError::Failed(e.to_string());
    let cfg = config(size, o.latent);
    let vae = Vae::new(cfg.clone(), 0).map_err(|e| fail(&e))?;
    let b = o.batch;
    let x: Vec<f32> = (0..(b * cfg.input_len()) as u64)
        .map(|i| PEER_INPUT_STD * rng::normal(1, 0, i))
        .collect();
    let x = Tensor::from_vec(x, (b, size, size, 2), &Device::Cpu).map_err(|e| fail(&e))?;
    let sizes: Vec<usize> = vae.params.values().map(|v| v.elem_count()).collect();
    let adam = Adam::new(
        AdamConfig {
            warmup_steps: 1,
            total_steps: 1 << 40,
            ..Default::default()
        },
        &sizes,
    );
    let mut trainer = Trainer::new(vae, adam).map_err(|e| fail(&e))?;
    let mut step = |i: u64| -> Result<(), BenchError> {
        let eps: Vec<f32> = (0..(b * o.latent) as u64)
            .map(|j| rng::normal(2, i, j))
            .collect();
        let eps = Tensor::from_vec(eps, (b, o.latent), &Device::Cpu).map_err(|e| fail(&e))?;
        trainer.step(&x, &eps).map_err(|e| fail(&e))?;
        Ok(())
    };
    step(0)?;
    let t = Instant::now();
    for i in 0..o.steps {
        step(1 + i as u64)?;
    }
    let train = (o.steps * b) as f64 / t.elapsed().as_secs_f64();
    let vae = &trainer.model;
    let encode = || {
        vae.encode(&x)
            .and_then(|(mu, _)| Ok(mu.sum_all()?.to_scalar::<f32>()?))
    };
    encode().map_err(|e| fail(&e))?;
    let t = Instant::now();
    for _ in 0..o.steps {
        encode().map_err(|e| fail(&e))?;
    }
    let enc = (o.steps * b) as f64 / t.elapsed().as_secs_f64();
    Ok((train, enc))
}

fn peer(
    python: &str,
    script: &Path,
    size: usize,
    o: &VaeBenchOptions,
    threads: usize,
) -> Result<(f64, f64), BenchError> {
    // XLA uses every core; one thread means pinning the process to one CPU.
    let mut cmd = if threads == 1 {
        let mut c = Command::new("taskset");
        c.args(["-c", "0", python]);
        c
    } else {
        Command::new(python)
    };
    let out = cmd
        .arg(script)
        .args([
            "--size",
            &size.to_string(),
            "--latent",
            &o.latent.to_string(),
        ])
        .args([
            "--batch",
            &o.batch.to_string(),
            "--steps",
            &o.steps.to_string(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| BenchError::Failed(format!("{python} {}: {e}", script.display())))?;
    let v = super::peer_json(script, &out)?;
    Ok((
        v["train_samples_per_s"].as_f64().unwrap_or(0.0),
        v["encode_frames_per_s"].as_f64().unwrap_or(0.0),
    ))
}

/// Runs the benchmark.
pub fn run(o: &VaeBenchOptions) -> Result<VaeBenchReport, BenchError> {
    let mut rows = Vec::new();
    let mut report = VaeBenchReport {
        latent: o.latent,
        batch: o.batch,
        parameters: vec![],
        forward_flops_per_sample: vec![],
        rows: vec![],
    };
    for &size in &o.sizes {
        let cfg = config(size, o.latent);
        let (flops, enc_flops) = (cfg.forward_flops(), cfg.encode_flops());
        let params = Vae::new(cfg, 0)
            .map_err(|e| BenchError::Failed(e.to_string()))?
            .parameter_count();
        report.parameters.push((size, params));
        report.forward_flops_per_sample.push((size, flops));
        let row = |framework: &str, threads, (train, enc): (f64, f64)| VaeBenchRow {
            framework: framework.into(),
            size,
            threads,
            train_samples_per_s: train,
            encode_frames_per_s: enc,
            train_gflops: train * 3.0 * flops as f64 / 1e9,
            encode_gflops: enc * enc_flops as f64 / 1e9,
        };
        for &threads in &o.threads {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .map_err(|e| BenchError::Failed(e.to_string()))?;
            let ours = pool.install(|| measure(size, o))?;
            rows.push(row("flowret candle + fused conv", threads, ours));
            if let Some((python, script)) = &o.peer {
                rows.push(row(
                    "jax/flax (peer)",
                    threads,
                    peer(python, script, size, o, threads)?,
                ));
            }
        }
    }
    report.rows = rows;
    Ok(report)
}

/// The report as a table with the ratios to the peer.
pub fn format(r: &VaeBenchReport) -> String {
    let mut out = format!(
        "motion VAE (small: conv 32-64-128-256, latent {}), batch {}\n",
        r.latent, r.batch
    );
    for ((size, p), (_, f)) in r.parameters.iter().zip(&r.forward_flops_per_sample) {
        out.push_str(&format!(
            "  {size}x{size}: {p} parameters, {:.1} MFLOP forward per sample\n",
            *f as f64 / 1e6
        ));
    }
    out.push_str("framework                     size threads  train/s  (GFLOP/s)  encode/s  (GFLOP/s)  train ratio  encode ratio\n");
    for row in &r.rows {
        let peer = r.rows.iter().find(|p| {
            p.framework.starts_with("jax") && p.size == row.size && p.threads == row.threads
        });
        let ratio =
            |a: f64, b: Option<f64>| b.map_or("-".to_string(), |b| format!("{:.2}x", a / b));
        out.push_str(&format!(
            "{:<29} {:>4} {:>7} {:>8.1} {:>10.1} {:>9.0} {:>10.1} {:>12} {:>13}\n",
            row.framework,
            row.size,
            row.threads,
            row.train_samples_per_s,
            row.train_gflops,
            row.encode_frames_per_s,
            row.encode_gflops,
            ratio(row.train_samples_per_s, peer.map(|p| p.train_samples_per_s)),
            ratio(row.encode_frames_per_s, peer.map(|p| p.encode_frames_per_s)),
        ));
    }
    out
}
