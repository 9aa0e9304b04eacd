//! Learned models on candle: the motion VAE ([`vae`]; the authors' ResNet-18 variant in
//! [`resnet`]), its fused convolution ([`conv`]), the
//! optimiser ([`adam`]), counter-based random numbers ([`rng`]) and trained models in a root
//! ([`store`]).

pub mod adam;
pub mod checkpoint;
pub mod conv;
pub mod policy;
pub mod resnet;
pub mod rng;
pub mod store;
pub mod trainer;
pub mod vae;

/// Errors of the model layer.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A configuration or a saved model that does not fit together.
    #[error("model config: {0}")]
    Config(String),
}
