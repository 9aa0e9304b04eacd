//! Adam(W) with linear warm-up and cosine decay, its state kept as plain vectors so a
//! checkpoint stores it exactly.

use serde::{Deserialize, Serialize};

/// Optimiser settings (the authors' values are the defaults: Adam, lr 3e-4, 2k warm-up steps
/// then cosine decay; method.md stage 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    pub weight_decay: f64,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup_steps: u64,
    /// The step where the cosine reaches 0.
    pub total_steps: u64,
}

/// Adam's published defaults (Kingma & Ba 2015) and the authors' learning rate.
impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            warmup_steps: 2000,
            total_steps: 500_000,
        }
    }
}

impl AdamConfig {
    /// Learning rate of step `step` (0-based): linear warm-up, then half a cosine to 0.
    pub fn lr_at(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
        let t = ((step - self.warmup_steps) as f64 / span as f64).min(1.0);
        0.5 * self.lr * (1.0 + (std::f64::consts::PI * t).cos())
    }
}

/// First and second moment estimates of one parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

/// Adam's state: the moments per parameter (same order as the parameters) and the steps taken.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub config: AdamConfig,
    pub moments: Vec<Moments>,
    /// Updates applied so far (for the bias correction).
    pub step: u64,
}

impl Adam {
    /// Zero moments for parameters of these sizes.
    pub fn new(config: AdamConfig, sizes: &[usize]) -> Self {
        Adam {
            config,
            moments: sizes
                .iter()
                .map(|&n| Moments {
                    m: vec![0.0; n],
                    v: vec![0.0; n],
                })
                .collect(),
            step: 0,
        }
    }

    /// Applies one update to `params[i]` from `grads[i]` at the scheduled learning rate; returns
    /// that rate.
    pub fn update(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>]) -> f64 {
        let c = &self.config;
        let lr = c.lr_at(self.step);
        self.step += 1;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let (b1, b2) = (c.beta1 as f32, c.beta2 as f32);
        let step = (lr / bc1) as f32;
        let (sqrt_bc2, eps) = (bc2.sqrt() as f32, c.eps as f32);
        let decay = (1.0 - lr * c.weight_decay) as f32;
        for ((p, g), mo) in params.iter_mut().zip(grads).zip(&mut self.moments) {
            for (((p, g), m), v) in p.iter_mut().zip(g).zip(&mut mo.m).zip(&mut mo.v) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p = *p * decay - step * *m / (v.sqrt() / sqrt_bc2 + eps);
            }
        }
        lr
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays_to_zero() {
        let c = AdamConfig {
            warmup_steps: 10,
            total_steps: 110,
            ..Default::default()
        };
        assert!((c.lr_at(0) - 3e-5).abs() < 1e-12);
        assert!((c.lr_at(9) - 3e-4).abs() < 1e-12);
        assert!((c.lr_at(60) - 1.5e-4).abs() < 1e-9);
        assert!(c.lr_at(110).abs() < 1e-12 && c.lr_at(500).abs() < 1e-12);
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let c = AdamConfig {
            lr: 0.1,
            warmup_steps: 1,
            total_steps: 1000,
            ..Default::default()
        };
        let mut adam = Adam::new(c, &[2]);
        let mut p = vec![vec![3.0f32, -2.0]];
        for _ in 0..500 {
            let g = vec![p[0].iter().map(|x| 2.0 * x).collect::<Vec<_>>()];
            adam.update(&mut p, &g);
        }
        assert!(p[0].iter().all(|x| x.abs() < 1e-2), "{p:?}");
    }
}
