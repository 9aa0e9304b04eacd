//! DDPM (Ho, Jain, Abbeel 2020) for the policy's diffusion action head: the noise schedule,
//! the timestep embedding, the training draws and the reverse (sampling) step.
//!
//! The authors' policy uses a DDPM with 20 steps and the cosine schedule (method.md stage 3,
//! *code*), the same steps for training and sampling. The schedule and the reverse step follow
//! the usual DDPM scheduler: `squaredcos_cap_v2` betas (Nichol & Dhariwal 2021), epsilon
//! prediction, the predicted `x_0` clipped before the posterior mean, and the "fixed small"
//! posterior variance `beta~_t`. Everything here is host arithmetic on small chunks; the network
//! that predicts the noise lives in [`super::policy`].

use super::rng;

/// Denoising steps of the authors' policy (method.md stage 3: "DDPM, 20 steps").
pub const DEFAULT_DIFFUSION_STEPS: usize = 20;
/// The cosine schedule's offset `s` (Nichol & Dhariwal 2021, eq. 17), which keeps `beta_0`
/// from vanishing.
const COSINE_OFFSET: f64 = 0.008;
/// Largest beta of the cosine schedule (Nichol & Dhariwal 2021 clip at 0.999 so the last step
/// does not divide by zero).
const MAX_BETA: f64 = 0.999;
/// The predicted clean chunk is clipped to this many standard deviations of the training
/// actions before the posterior mean (the DDPM scheduler's `clip_sample`, which clips to the
/// `[-1, 1]` range of min-max-normalised actions; flowret's actions are standardised, and a
/// standardised action beyond 5 is an outlier the early, noisiest steps must not produce).
pub const X0_CLIP: f32 = 5.0;
/// Width of the sinusoidal timestep embedding.
pub const TIME_EMBED_DIM: usize = 32;
/// Longest period of the timestep embedding (the Transformer's 10,000).
const TIME_EMBED_MAX_PERIOD: f64 = 10_000.0;
/// Draw streams (under the batch's or the call's noise seed).
const STREAM_TIMESTEP: u64 = 1;
const STREAM_NOISE: u64 = 2;
const STREAM_START: u64 = 3;
const STREAM_POSTERIOR: u64 = 4;

/// The cumulative products `alpha_bar_t` of a schedule of `steps` betas.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    alpha_bar: Vec<f64>,
}

impl NoiseSchedule {
    /// The cosine schedule of `steps` steps: `alpha_bar(t) = cos^2((t/T + s) / (1 + s) * pi/2)`,
    /// `beta_t = min(1 - alpha_bar((t+1)/T) / alpha_bar(t/T), 0.999)`.
    pub fn cosine(steps: usize) -> Self {
        let f = |t: f64| {
            ((t / steps as f64 + COSINE_OFFSET) / (1.0 + COSINE_OFFSET)
                * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut alpha_bar = Vec::with_capacity(steps);
        let mut prod = 1.0;
        for t in 0..steps {
            let beta = (1.0 - f(t as f64 + 1.0) / f(t as f64)).min(MAX_BETA);
            prod *= 1.0 - beta;
            alpha_bar.push(prod);
        }
        NoiseSchedule { alpha_bar }
    }

    /// Number of steps.
    pub fn steps(&self) -> usize {
        self.alpha_bar.len()
    }

    /// `alpha_bar_t`.
    pub fn alpha_bar(&self, t: usize) -> f64 {
        self.alpha_bar[t]
    }

    fn alpha_bar_prev(&self, t: usize) -> f64 {
        if t == 0 {
            1.0
        } else {
            self.alpha_bar[t - 1]
        }
    }

    /// The training draws of a batch of `batch` chunks of `len` values: a timestep per chunk
    /// (uniform over the steps) and the noise `epsilon` (`batch * len` standard normals), a
    /// pure function of `seed`.
    pub fn training_draws(&self, seed: u64, batch: usize, len: usize) -> (Vec<usize>, Vec<f32>) {
        let steps = self.steps() as u64;
        let t = (0..batch as u64)
            .map(|i| ((rng::bits(seed, STREAM_TIMESTEP, i) as u128 * steps as u128) >> 64) as usize)
            .collect();
        let eps = (0..(batch * len) as u64)
            .map(|i| rng::normal(seed, STREAM_NOISE, i))
            .collect();
        (t, eps)
    }

    /// `x_t = sqrt(alpha_bar_t) x_0 + sqrt(1 - alpha_bar_t) epsilon` for chunks of `len`
    /// values, each at its own timestep.
    pub fn add_noise(&self, x0: &[f32], eps: &[f32], t: &[usize], len: usize) -> Vec<f32> {
        x0.chunks_exact(len)
            .zip(eps.chunks_exact(len))
            .zip(t)
            .flat_map(|((x, e), &t)| {
                let ab = self.alpha_bar(t);
                let (a, b) = (ab.sqrt() as f32, (1.0 - ab).sqrt() as f32);
                x.iter().zip(e).map(move |(x, e)| a * x + b * e)
            })
            .collect()
    }

    /// The starting sample `x_T ~ N(0, I)` of `n` values of a sampling call keyed by `seed`.
    pub fn start(&self, seed: u64, n: usize) -> Vec<f32> {
        (0..n as u64)
            .map(|i| rng::normal(seed, STREAM_START, i))
            .collect()
    }

    /// One reverse step from `t` to `t - 1` in place: the clean sample predicted from `eps`
    /// (clipped to [`X0_CLIP`]), the posterior mean, and at `t > 0` the posterior noise
    /// `sqrt(beta~_t) z` drawn under `seed`.
    pub fn reverse_step(&self, t: usize, x: &mut [f32], eps: &[f32], seed: u64) {
        let ab = self.alpha_bar(t);
        let ab_prev = self.alpha_bar_prev(t);
        let beta = 1.0 - ab / ab_prev;
        let c0 = (ab_prev.sqrt() * beta / (1.0 - ab)) as f32;
        let ct = ((1.0 - beta).sqrt() * (1.0 - ab_prev) / (1.0 - ab)) as f32;
        let (sa, sb) = (ab.sqrt() as f32, (1.0 - ab).sqrt() as f32);
        let sigma = ((1.0 - ab_prev) / (1.0 - ab) * beta).sqrt() as f32;
        for (i, (x, e)) in x.iter_mut().zip(eps).enumerate() {
            let x0 = ((*x - sb * e) / sa).clamp(-X0_CLIP, X0_CLIP);
            let mean = c0 * x0 + ct * *x;
            *x = if t > 0 {
                let stream = STREAM_POSTERIOR.wrapping_add((t as u64) << 8);
                mean + sigma * rng::normal(seed, stream, i as u64)
            } else {
                mean
            };
        }
    }
}

/// The sinusoidal embedding of timestep `t`: `TIME_EMBED_DIM / 2` sines then as many cosines
/// of `t / period^(k / (half - 1))` (the Transformer's position encoding, as DDPM uses it).
pub fn time_embedding(t: usize) -> [f32; TIME_EMBED_DIM] {
    let half = TIME_EMBED_DIM / 2;
    let mut out = [0.0f32; TIME_EMBED_DIM];
    for k in 0..half {
        let freq = (-(TIME_EMBED_MAX_PERIOD.ln()) * k as f64 / (half - 1) as f64).exp();
        let a = t as f64 * freq;
        out[k] = a.sin() as f32;
        out[half + k] = a.cos() as f32;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_schedule_decays_from_one_to_almost_zero() {
        let s = NoiseSchedule::cosine(DEFAULT_DIFFUSION_STEPS);
        assert_eq!(s.steps(), 20);
        assert!(
            s.alpha_bar(0) > 0.98 && s.alpha_bar(0) < 1.0,
            "{}",
            s.alpha_bar(0)
        );
        assert!(s.alpha_bar(19) < 1e-3, "{}", s.alpha_bar(19));
        for t in 1..20 {
            assert!(s.alpha_bar(t) < s.alpha_bar(t - 1));
        }
        // The schedule's value at the midpoint: cos^2(pi/4 * (0.5 + 0.008) / 0.504 ...).
        let f = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        assert!((s.alpha_bar(9) - f(0.5) / f(0.0)).abs() < 1e-9);
    }

    #[test]
    fn an_oracle_noise_prediction_samples_the_clean_chunk() {
        // If the network predicted exactly the noise that separates x_t from a known x_0,
        // the reverse chain must land on x_0 (the posterior noise shrinks to nothing at t = 0).
        let s = NoiseSchedule::cosine(DEFAULT_DIFFUSION_STEPS);
        let x0: Vec<f32> = (0..16).map(|i| (i as f32 - 8.0) / 4.0).collect();
        let mut x = s.start(7, x0.len());
        for t in (0..s.steps()).rev() {
            let ab = s.alpha_bar(t);
            let eps: Vec<f32> = x
                .iter()
                .zip(&x0)
                .map(|(x, x0)| ((*x as f64 - ab.sqrt() * *x0 as f64) / (1.0 - ab).sqrt()) as f32)
                .collect();
            s.reverse_step(t, &mut x, &eps, 7);
        }
        for (a, b) in x.iter().zip(&x0) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn draws_are_pure_functions_of_the_seed() {
        let s = NoiseSchedule::cosine(20);
        let (t, e) = s.training_draws(3, 64, 8);
        assert_eq!((t.clone(), e.clone()), s.training_draws(3, 64, 8));
        assert_ne!(e, s.training_draws(4, 64, 8).1);
        assert!(t.iter().all(|&t| t < 20));
        assert!(t.iter().collect::<std::collections::BTreeSet<_>>().len() > 10);
        let x = s.add_noise(&vec![1.0; 64 * 8], &e, &t, 8);
        let ab = s.alpha_bar(t[0]);
        assert!((x[0] - (ab.sqrt() as f32 + (1.0 - ab).sqrt() as f32 * e[0])).abs() < 1e-6);
        let emb = time_embedding(0);
        assert_eq!(emb[0], 0.0);
        assert_eq!(emb[TIME_EMBED_DIM / 2], 1.0);
        assert_ne!(time_embedding(3), time_embedding(4));
    }
}
