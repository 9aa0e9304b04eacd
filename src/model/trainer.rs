//! One optimisation step of a model: loss, gradients (candle's autograd over the fused ops),
//! Adam on the f32 master copy of the weights, and the weights written back.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};

use super::adam::Adam;
use super::vae::{LossParts, Vae};
use super::ModelError;

/// A model whose trainable parameters are candle `Var`s by name, in a fixed order.
pub trait Parameterised {
    /// The parameters, in the order the optimiser's moments follow.
    fn params(&self) -> &BTreeMap<String, Var>;
}

impl Parameterised for Vae {
    fn params(&self) -> &BTreeMap<String, Var> {
        &self.params
    }
}

/// A model with its optimiser.
pub struct Trainer<M> {
    pub model: M,
    pub adam: Adam,
    /// The parameters as plain vectors, in `model.params()` order (what Adam updates).
    master: Vec<Vec<f32>>,
}

impl<M: Parameterised> Trainer<M> {
    /// Pairs a model with an optimiser whose moments match its parameters.
    pub fn new(model: M, adam: Adam) -> Result<Self, ModelError> {
        let master = model
            .params()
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
        Ok(Trainer {
            model,
            adam,
            master,
        })
    }

    /// Differentiates the scalar `loss` (computed from `self.model`'s parameters) and takes one
    /// Adam step; parameters the loss does not reach get a zero gradient. Returns the learning
    /// rate used.
    pub fn minimise(&mut self, loss: &Tensor) -> Result<f64, ModelError> {
        let grads = loss.backward()?;
        let g: Vec<Vec<f32>> = self
            .model
            .params()
            .values()
            .map(|v| match grads.get(v) {
                Some(g) => g.flatten_all().and_then(|t| t.to_vec1::<f32>()),
                None => Ok(vec![0.0; v.elem_count()]),
            })
            .collect::<Result<_, _>>()?;
        let lr = self.adam.update(&mut self.master, &g);
        for (v, p) in self.model.params().values().zip(&self.master) {
            v.set(&Tensor::from_slice(p, v.dims(), &Device::Cpu)?)?;
        }
        Ok(lr)
    }
}

impl Trainer<Vae> {
    /// One step on inputs `x` (`[B, h, w, planes]`, normalised) with noise `eps`
    /// (`[B, latent]`); returns the loss parts (before the update) and the learning rate used.
    pub fn step(&mut self, x: &Tensor, eps: &Tensor) -> Result<(LossParts, f64), ModelError> {
        let parts = self.model.loss(x, eps)?;
        let lr = self.minimise(&parts.loss)?;
        Ok((parts, lr))
    }
}
