//! Layers applied by parameter name: what every model's forward pass reads from its map of
//! `Var`s (the VAE's, the policy's), so the lookups and their error are written once. The
//! ResNet's blocks add their own methods in [`super::resnet`].

use std::collections::BTreeMap;

use candle_core::{Tensor, Var};

use super::conv::Conv3x3;
use super::ModelError;

/// A model's parameters by name, borrowed for one forward pass.
pub(super) struct Layers<'a>(pub(super) &'a BTreeMap<String, Var>);

impl Layers<'_> {
    /// The parameter `name`, or an error naming it.
    pub(super) fn p(&self, name: &str) -> Result<&Var, ModelError> {
        self.0
            .get(name)
            .ok_or_else(|| ModelError::Config(format!("missing parameter {name}")))
    }

    /// Whether the model has the parameter `name`.
    pub(super) fn has(&self, name: &str) -> bool {
        self.0.contains_key(name)
    }

    /// `x W + b` of the dense layer `name` (`name.w` `[in, out]`, `name.b` `[out]`).
    pub(super) fn dense(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        Ok(x.matmul(self.p(&format!("{name}.w"))?)?
            .broadcast_add(self.p(&format!("{name}.b"))?)?)
    }

    /// The fused NHWC 3x3 convolution `op` with kernel `name.w` `[3, 3, in, out]` and bias.
    pub(super) fn conv3x3(
        &self,
        x: &Tensor,
        name: &str,
        op: Conv3x3,
    ) -> Result<Tensor, ModelError> {
        Ok(op.apply(
            x,
            self.p(&format!("{name}.w"))?,
            self.p(&format!("{name}.b"))?,
        )?)
    }

    /// Candle's NCHW convolution `name` (`[out, in, k, k]`, padding `k / 2`), plus its bias
    /// when `bias`.
    pub(super) fn conv2d(
        &self,
        x: &Tensor,
        name: &str,
        stride: usize,
        bias: bool,
    ) -> Result<Tensor, ModelError> {
        let w = self.p(&format!("{name}.w"))?;
        let pad = w.dim(3)? / 2;
        let y = x.conv2d(w, pad, stride, 1, 1)?;
        if !bias {
            return Ok(y);
        }
        let b = self.p(&format!("{name}.b"))?;
        Ok(y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?)
    }
}
