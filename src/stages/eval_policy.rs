//! `flowret eval-policy`: closed-loop evaluation of a trained policy in a simulator.
//!
//! Each episode starts from its own seed (disjoint from every seed the scenario generator
//! uses), renders the camera at the size the policy was trained on, resizes it exactly as
//! training did ([`crate::input::resize_picture`]), predicts an action chunk and
//! executes its first `execute` actions open-loop before observing again. Episodes run in
//! parallel; each is a pure function of (policy, seed), so the result does not depend on the
//! thread count. The success rate comes with a Wilson 95% interval; the first few rollouts are
//! saved as PNG strips.

use serde::de::IgnoredAny;
use serde::{Deserialize, Serialize};

use rayon::prelude::*;

use crate::model::policy::Policy;
use crate::model::rng;
use crate::sim::world::{Background, World, ACTION_DIM, MAX_STEPS};
use crate::store::{layout, Root};

/// Seeds of evaluation episodes start here: far above the scenario's
/// `seed * 1_000_003 + role * 100_000 + index` for any demo seed a user picks.
pub const EVAL_SEED_BASE: u64 = 1 << 40;
/// The normal quantile of a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;
/// A strip keeps one frame every this many steps.
const STRIP_EVERY: usize = 8;
/// Stream of the diffusion head's sampling seeds (one per episode and step).
const ACT_NOISE_STREAM: u64 = 0x0061_6374;
/// Most frames in a strip.
const STRIP_FRAMES: usize = 12;

/// Errors evaluating a policy.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Model(#[from] crate::model::store::ModelStoreError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error("{0}")]
    Options(String),
}

crate::choice_enum! {
    /// Simulators a policy can be evaluated in.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum Env {
        /// Peg world's target task: background A, the nut onto the square peg.
        PegWorld = "peg-world",
    }
    default PegWorld;
}

impl Env {
    /// The name in paths and reports.
    pub fn name(self) -> &'static str {
        match self {
            Env::PegWorld => "peg-world",
        }
    }
}

/// The `flowret eval-policy` flags and the keys of `[[eval_policy]]` in a pipeline file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalOptions {
    /// The policy's name (its folder under `policies/`).
    pub policy: String,
    pub env: Env,
    pub episodes: usize,
    pub seed: u64,
    /// Actions of each predicted chunk executed before observing again (at most the chunk).
    pub execute: usize,
    /// Steps after which an episode counts as failed.
    pub max_steps: usize,
    /// Rollouts saved as PNG strips.
    pub strips: usize,
}

/// Default episodes per evaluation.
pub const DEFAULT_EPISODES: usize = 50;
/// Default actions executed per chunk: half the authors' chunk of 8.
pub const DEFAULT_EXECUTE: usize = 4;
/// Default rollouts saved as strips.
pub const DEFAULT_STRIPS: usize = 3;

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            policy: String::new(),
            env: Env::PegWorld,
            episodes: DEFAULT_EPISODES,
            seed: 0,
            execute: DEFAULT_EXECUTE,
            max_steps: MAX_STEPS,
            strips: DEFAULT_STRIPS,
        }
    }
}

/// One episode's outcome.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeOutcome {
    pub seed: u64,
    pub success: bool,
    pub steps: usize,
    /// The nut ended on the wrong (round) peg: the adversarial prior's task.
    pub wrong_peg: bool,
}

/// What an evaluation found, also written to `policies/<name>/eval/<env>.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalReport {
    pub policy: String,
    /// The training run that produced the evaluated weights (empty in reports written before
    /// it was recorded, which are then redone).
    #[serde(default)]
    pub policy_run: String,
    pub env: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson 95% interval of the success rate.
    pub ci95: (f64, f64),
    pub wrong_peg: usize,
    pub seed: u64,
    pub execute: usize,
    pub max_steps: usize,
    /// Paths (relative to the root) of the saved rollout strips.
    pub strips: Vec<String>,
    pub outcomes: Vec<EpisodeOutcome>,
}

/// The Wilson score interval of `k` successes in `n` trials at `z`.
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / d;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Evaluates `options.policy` in closed loop and writes its report and strips.
/// An evaluation of the same weights with the same options already on disk is returned as it
/// is (episodes are deterministic), so a re-run pipeline does no work.
pub fn evaluate(root: &Root, options: &EvalOptions) -> Result<EvalReport, EvalError> {
    if let Some(problem) = layout::name_problem(&options.policy) {
        return Err(EvalError::Options(format!(
            "--policy {:?}: the policy name {problem}",
            options.policy
        )));
    }
    // The reuse check reads the summary only, not the weights.
    if let (Some(info), Some(r)) = (
        crate::records::policy::read_info::<IgnoredAny>(root, &options.policy)?,
        read_report(root, &options.policy, options.env)?,
    ) {
        if r.policy_run == info.run_id
            && (r.episodes, r.seed, r.execute, r.max_steps, r.strips.len())
                == (
                    options.episodes,
                    options.seed,
                    options.execute,
                    options.max_steps,
                    options.strips.min(options.episodes),
                )
        {
            return Ok(r);
        }
    }
    let (policy, info) = crate::records::policy::load_policy::<IgnoredAny>(root, &options.policy)?;
    let c = &policy.config;
    if options.episodes == 0 || options.execute == 0 || options.execute > c.chunk {
        return Err(EvalError::Options(format!(
            "--episodes must be at least 1 and --execute in 1..={} (the policy's chunk)",
            c.chunk
        )));
    }
    if c.action_dim != ACTION_DIM
        || (c.state_dim != 0 && c.state_dim != crate::sim::world::STATE_DIM)
    {
        return Err(EvalError::Options(format!(
            "policy {:?} predicts {}-D actions from {}-D states; {} takes {ACTION_DIM}-D actions and gives {}-D states",
            options.policy,
            c.action_dim,
            c.state_dim,
            options.env.name(),
            crate::sim::world::STATE_DIM
        )));
    }
    let strip_count = options.strips.min(options.episodes);
    let runs: Vec<(EpisodeOutcome, Vec<Vec<u8>>)> = (0..options.episodes)
        .into_par_iter()
        .map(|i| {
            let seed = EVAL_SEED_BASE + options.seed.wrapping_mul(1_000_003) + i as u64;
            rollout(&policy, options, seed, i < strip_count)
        })
        .collect::<Result<_, _>>()?;
    let dir = format!("{}/{}/eval", layout::POLICIES, options.policy);
    let mut strips = Vec::new();
    for (i, (_, frames)) in runs.iter().enumerate().take(strip_count) {
        let rel = format!("{dir}/{}-rollout{i}.png", options.env.name());
        let png = crate::chart::panel_grid(
            std::slice::from_ref(frames),
            c.camera_width as u32,
            c.camera_height as u32,
        )
        .map_err(|e| EvalError::Options(e.to_string()))?;
        root.write(&rel, png.into())?;
        strips.push(rel);
    }
    let outcomes: Vec<EpisodeOutcome> = runs.into_iter().map(|(o, _)| o).collect();
    let successes = outcomes.iter().filter(|o| o.success).count();
    let report = EvalReport {
        policy: options.policy.clone(),
        policy_run: info.run_id.clone(),
        env: options.env.name().to_string(),
        episodes: options.episodes,
        successes,
        success_rate: successes as f64 / options.episodes as f64,
        ci95: wilson(successes, options.episodes, Z95),
        wrong_peg: outcomes.iter().filter(|o| o.wrong_peg).count(),
        seed: options.seed,
        execute: options.execute,
        max_steps: options.max_steps,
        strips,
        outcomes,
    };
    let body = serde_json::to_vec_pretty(&report).map_err(|e| EvalError::Options(e.to_string()))?;
    root.write(&format!("{dir}/{}.json", options.env.name()), body.into())?;
    Ok(report)
}

/// The last evaluation of `policy` in `env`, if any.
pub fn read_report(root: &Root, policy: &str, env: Env) -> Result<Option<EvalReport>, EvalError> {
    let rel = format!("{}/{policy}/eval/{}.json", layout::POLICIES, env.name());
    match root.read(&rel)? {
        Some(b) => serde_json::from_slice(&b)
            .map(Some)
            .map_err(|e| EvalError::Options(format!("{}/{rel}: {e}", root.display()))),
        None => Ok(None),
    }
}

/// One episode; returns its outcome and, when `keep`, the frames of its strip.
fn rollout(
    policy: &Policy,
    options: &EvalOptions,
    seed: u64,
    keep: bool,
) -> Result<(EpisodeOutcome, Vec<Vec<u8>>), EvalError> {
    let c = &policy.config;
    let (w, h) = (c.camera_width as u32, c.camera_height as u32);
    let mut world = World::new(Background::A, w, h);
    let mut state = world.reset(seed);
    let mut frames = Vec::new();
    let mut steps = 0;
    let mut done = false;
    while !done && steps < options.max_steps {
        let rgb = world.render();
        if keep && steps % STRIP_EVERY == 0 && frames.len() < STRIP_FRAMES {
            frames.push(rgb.clone());
        }
        let img = image::RgbImage::from_raw(w, h, rgb)
            .ok_or_else(|| EvalError::Options("internal: render size".into()))?;
        let px = crate::input::resize_picture(image::DynamicImage::ImageRgb8(img), c.image_side);
        let pictures: Vec<f32> = px
            .into_raw()
            .iter()
            .map(|v| *v as f32 / u8::MAX as f32)
            .collect();
        let states: &[f32] = if c.state_dim > 0 { &state } else { &[] };
        let chunk = policy
            .act(
                pictures,
                states,
                rng::bits(seed, ACT_NOISE_STREAM, steps as u64),
            )
            .map_err(|e| EvalError::Options(e.to_string()))?;
        let chunk = chunk.into_iter().next().unwrap_or_default();
        for a in chunk.chunks_exact(ACTION_DIM).take(options.execute) {
            let mut action = [0.0f32; ACTION_DIM];
            action.copy_from_slice(a);
            let r = world.step(&action);
            state = r.state;
            steps += 1;
            if r.done || steps >= options.max_steps {
                done = r.done;
                break;
            }
        }
    }
    if keep {
        frames.push(world.render());
    }
    Ok((
        EpisodeOutcome {
            seed,
            success: world.state.success,
            steps,
            wrong_peg: world.state.on_round_peg,
        },
        frames,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_the_published_formula() {
        // 0 of 10: (0, 0.2775); 5 of 10: (0.2366, 0.7634) (Wilson 1927; Newcombe 1998, table I).
        let (lo, hi) = wilson(0, 10, Z95);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{hi}");
        let (lo, hi) = wilson(5, 10, Z95);
        assert!(
            (lo - 0.2366).abs() < 1e-4 && (hi - 0.7634).abs() < 1e-4,
            "{lo} {hi}"
        );
    }
}
