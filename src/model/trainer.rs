//! One optimisation step of the VAE: loss, gradients (candle's autograd over the fused ops),
//! Adam on the f32 master copy of the weights, and the weights written back.

use candle_core::{Device, Tensor};

use super::adam::Adam;
use super::vae::{LossParts, Vae};
use super::ModelError;

/// A model with its optimiser.
pub struct Trainer {
    pub vae: Vae,
    pub adam: Adam,
    /// The parameters as plain vectors, in `vae.params` order (what Adam updates).
    master: Vec<Vec<f32>>,
}

impl Trainer {
    /// Pairs a model with an optimiser whose moments match its parameters.
    pub fn new(vae: Vae, adam: Adam) -> Result<Self, ModelError> {
        let master = vae
            .params
            .values()
            .map(|v| v.flatten_all().and_then(|t| t.to_vec1::<f32>()))
            .collect::<Result<Vec<_>, _>>()?;
        if adam.moments.len() != master.len()
            || adam
                .moments
                .iter()
                .zip(&master)
                .any(|(m, p)| m.m.len() != p.len())
        {
            return Err(ModelError::Config(
                "optimiser state does not match the model's parameters".into(),
            ));
        }
        Ok(Trainer { vae, adam, master })
    }

    /// One step on inputs `x` (`[B, h, w, 2]`, scaled) with noise `eps` (`[B, latent]`); returns
    /// the loss parts (before the update) and the learning rate used.
    pub fn step(&mut self, x: &Tensor, eps: &Tensor) -> Result<(LossParts, f64), ModelError> {
        let parts = self.vae.loss(x, eps)?;
        let grads = parts.loss.backward()?;
        let g: Vec<Vec<f32>> = self
            .vae
            .params
            .values()
            .map(|v| match grads.get(v) {
                Some(g) => g.flatten_all().and_then(|t| t.to_vec1::<f32>()),
                None => Ok(vec![0.0; v.elem_count()]),
            })
            .collect::<Result<_, _>>()?;
        let lr = self.adam.update(&mut self.master, &g);
        for (v, p) in self.vae.params.values().zip(&self.master) {
            v.set(&Tensor::from_slice(p, v.dims(), &Device::Cpu)?)?;
        }
        Ok((parts, lr))
    }
}
