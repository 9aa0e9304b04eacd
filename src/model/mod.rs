//! Learned models on candle: the motion VAE ([`vae`]; the authors' ResNet-18 variant in
//! [`resnet`]), its fused convolution ([`conv`]), the co-training policy ([`policy`], with the
//! DDPM of its diffusion head in [`diffusion`]), the
//! optimiser ([`adam`]), counter-based random numbers ([`rng`]) and trained models in a root
//! ([`store`]).

pub mod adam;
pub mod checkpoint;
pub mod conv;
pub mod diffusion;
mod layers;
pub mod policy;
pub mod resnet;
pub mod rng;
pub mod store;
pub mod trainer;
pub mod vae;

/// Dimensions whose training standard deviation is below this (a gripper that never moves)
/// are standardised by 1 instead, so they stay finite.
pub const MIN_STD: f32 = 1e-6;

/// Per-dimension mean and (population) standard deviation of `vectors`, each of `n` values,
/// accumulated in f64 in order; a standard deviation under [`MIN_STD`] is reported as 1.
/// What every model stores to standardise its inputs or targets.
pub fn mean_std<'a>(vectors: impl Iterator<Item = &'a [f32]>, n: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut sum, mut sq, mut count) = (vec![0.0f64; n], vec![0.0f64; n], 0usize);
    for v in vectors {
        for (j, x) in v.iter().take(n).enumerate() {
            sum[j] += *x as f64;
            sq[j] += (*x as f64).powi(2);
        }
        count += 1;
    }
    let c = count.max(1) as f64;
    let mean = sum.iter().map(|s| (s / c) as f32).collect();
    let std = sq
        .iter()
        .zip(&sum)
        .map(|(q, s)| {
            let sd = (q / c - (s / c).powi(2)).max(0.0).sqrt() as f32;
            if sd < MIN_STD {
                1.0
            } else {
                sd
            }
        })
        .collect();
    (mean, std)
}

/// Errors of the model layer.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A configuration or a saved model that does not fit together.
    #[error("model config: {0}")]
    Config(String),
}
