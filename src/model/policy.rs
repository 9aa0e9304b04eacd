//! The co-training policy of FlowRetrieval (method.md stage 3): a visual encoder `phi_enc`, an
//! action head `phi_BC` predicting the action chunk `a_{t:t+k}`, and the auxiliary flow decoder
//! `phi_aux` on the encoder's bottleneck, trained with `L = L_BC + lambda * L_flow`.
//!
//! The CPU default is the VAE's building blocks at policy sizes: four stride-2 3x3
//! convolutions ([`Conv3x3`], the fused op with its own backward) from a 64x64 RGB picture to
//! a 4x4 bottleneck; an MLP head (the flattened bottleneck, optionally the normalised state,
//! two ReLU layers) regressing the normalised chunk (MSE); and an upsample+conv decoder from
//! the bottleneck to the flow field at `flow_side`. The authors' diffusion head and ResNet-34
//! encoder are for accelerators; the MLP head is the stated starting point.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor, Var, D};
use serde::{Deserialize, Serialize};

use super::conv::{forward_flops, Conv3x3};
use super::trainer::Parameterised;
use super::vae::{init_params, load_params, push_layer, ParamSpec, COLOUR_PLANES, PIXEL_OFFSET};
use super::ModelError;

/// Encoder widths of the CPU default (one stride-2 layer each: 64 px in, 4x4 bottleneck out).
pub const DEFAULT_CHANNELS: [usize; 4] = [16, 32, 64, 128];
/// Width of the action head's hidden layers.
pub const DEFAULT_HIDDEN: usize = 256;
/// Actions predicted per observation: the authors' chunk of 8 (method.md stage 3, *code*).
pub const DEFAULT_CHUNK: usize = 8;
/// Side the camera picture is resized to.
pub const DEFAULT_IMAGE_SIDE: usize = 64;
/// Side of the flow field the auxiliary decoder predicts (the stored field average-pooled).
pub const DEFAULT_FLOW_SIDE: usize = 32;

/// Everything that defines the network and how it reads its inputs; stored with the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// The frames camera the policy reads.
    pub camera: String,
    /// The camera's stored picture size (height, width): what an environment renders.
    pub camera_height: usize,
    pub camera_width: usize,
    /// Side the picture is resized to (bilinear) before the encoder.
    pub image_side: usize,
    /// Encoder widths; the flow decoder mirrors them.
    pub channels: Vec<usize>,
    pub hidden: usize,
    /// Actions per prediction.
    pub chunk: usize,
    pub action_dim: usize,
    /// Width of the state vector the head reads (0: pictures only).
    pub state_dim: usize,
    /// Side of the predicted flow field.
    pub flow_side: usize,
    /// Flow values (pixels of the stored field) are multiplied by this for the loss: 1 / RMS of
    /// the training flows.
    pub flow_scale: f32,
    /// Per-dimension action statistics of the training data: the head predicts
    /// `(a - mean) / std`.
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    /// Per-dimension state statistics (empty without state input).
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
}

impl PolicyConfig {
    /// Side of the encoder's bottleneck.
    pub fn bottleneck_side(&self) -> usize {
        self.image_side >> self.channels.len()
    }

    /// Upsampling layers from the bottleneck to the flow field.
    fn flow_ups(&self) -> usize {
        (self.flow_side / self.bottleneck_side().max(1)).trailing_zeros() as usize
    }

    fn bottleneck_len(&self) -> usize {
        self.bottleneck_side().pow(2) * self.channels.last().copied().unwrap_or(0)
    }

    /// Values of one predicted chunk.
    pub fn chunk_len(&self) -> usize {
        self.chunk * self.action_dim
    }

    /// Checks the shape constraints, naming what is wrong.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Config(m));
        let levels = 1usize << self.channels.len();
        if self.channels.is_empty()
            || self.channels.contains(&0)
            || !self.image_side.is_multiple_of(levels)
        {
            return bad(format!(
                "the picture side {} must be divisible by {levels} for {} encoder levels",
                self.image_side,
                self.channels.len()
            ));
        }
        let b = self.bottleneck_side();
        let ups = self.flow_ups();
        if self.flow_side < 2 * b || b << ups != self.flow_side || ups > self.channels.len() {
            return bad(format!(
                "the flow side {} must be the {b}-pixel bottleneck doubled 1 to {} times",
                self.flow_side,
                self.channels.len()
            ));
        }
        let stats_ok = |mean: &[f32], std: &[f32], n: usize| {
            mean.len() == n
                && std.len() == n
                && mean.iter().all(|m| m.is_finite())
                && std.iter().all(|s| s.is_finite() && *s > 0.0)
        };
        if self.chunk == 0
            || self.action_dim == 0
            || self.hidden == 0
            || !stats_ok(&self.action_mean, &self.action_std, self.action_dim)
            || !stats_ok(&self.state_mean, &self.state_std, self.state_dim)
            || !(self.flow_scale.is_finite() && self.flow_scale > 0.0)
        {
            return bad(format!(
                "chunk {}, {} action and {} state dimensions need positive sizes, finite means and positive standard deviations, and a positive flow scale ({})",
                self.chunk, self.action_dim, self.state_dim, self.flow_scale
            ));
        }
        Ok(())
    }

    /// Forward FLOPs of one sample through the encoder, the head and the flow decoder
    /// (multiply-adds count 2).
    pub fn forward_flops(&self) -> u64 {
        let mut f = 0u64;
        let (mut s, mut cin) = (self.image_side, COLOUR_PLANES);
        let down = Conv3x3 {
            stride: 2,
            upsample: false,
            relu: true,
        };
        for &c in &self.channels {
            f += forward_flops(&down, s, s, cin, c);
            (s, cin) = (down.out_side(s), c);
        }
        let dense = |a: usize, b: usize| 2 * (a * b) as u64;
        f += dense(self.bottleneck_len(), self.hidden)
            + dense(self.hidden + self.state_dim, self.hidden)
            + dense(self.hidden, self.chunk_len());
        let up = Conv3x3 {
            stride: 1,
            upsample: true,
            relu: true,
        };
        for c in self.decoder_widths() {
            f += forward_flops(&up, s, s, cin, c);
            (s, cin) = (up.out_side(s), c);
        }
        f
    }

    /// Output widths of the flow decoder's layers, the last the two flow planes.
    fn decoder_widths(&self) -> Vec<usize> {
        let ups = self.flow_ups();
        let mut w: Vec<usize> = self
            .channels
            .iter()
            .rev()
            .skip(1)
            .take(ups - 1)
            .copied()
            .collect();
        w.push(2);
        w
    }
}

fn specs(cfg: &PolicyConfig) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let mut layer = |name: String, dims: Vec<usize>, fan_in: usize, relu: bool| {
        push_layer(&mut out, name, dims, fan_in, relu)
    };
    let mut cin = COLOUR_PLANES;
    for (i, &c) in cfg.channels.iter().enumerate() {
        layer(format!("enc{i}"), vec![3, 3, cin, c], 9 * cin, true);
        cin = c;
    }
    let flat = cfg.bottleneck_len();
    layer("head0".into(), vec![flat, cfg.hidden], flat, true);
    let h1 = cfg.hidden + cfg.state_dim;
    layer("head1".into(), vec![h1, cfg.hidden], h1, true);
    layer(
        "action".into(),
        vec![cfg.hidden, cfg.chunk_len()],
        cfg.hidden,
        false,
    );
    let widths = cfg.decoder_widths();
    let last = widths.len() - 1;
    for (i, c) in widths.into_iter().enumerate() {
        layer(format!("flow{i}"), vec![3, 3, cin, c], 9 * cin, i < last);
        cin = c;
    }
    out
}

/// A normalised training batch.
pub struct PolicyBatch {
    /// `[B, side, side, 3]`, pixels less 0.5.
    pub pictures: Tensor,
    /// `[B, state_dim]` standardised (absent without state input).
    pub state: Option<Tensor>,
    /// `[B, chunk * action_dim]` standardised.
    pub actions: Tensor,
    /// `[B]`: 1 where the sample's actions enter the action loss, else 0.
    pub action_weight: Tensor,
    /// `[B, flow_side, flow_side, 2]`, scaled by `flow_scale`.
    pub flow: Tensor,
}

/// What one training forward pass returns.
pub struct PolicyLoss {
    /// `bc + lambda * flow`, the scalar to differentiate.
    pub loss: Tensor,
    /// Weighted mean squared error of the normalised chunk.
    pub bc: Tensor,
    /// Mean squared error of the scaled flow field (computed even at lambda = 0, for the log).
    pub flow: Tensor,
}

/// A policy with its parameters.
pub struct Policy {
    pub config: PolicyConfig,
    pub params: BTreeMap<String, Var>,
}

impl Parameterised for Policy {
    fn params(&self) -> &BTreeMap<String, Var> {
        &self.params
    }
}

impl Policy {
    /// A freshly initialised policy; weights are a function of `seed` alone.
    pub fn new(config: PolicyConfig, seed: u64) -> Result<Self, ModelError> {
        config.validate()?;
        let params = init_params(specs(&config), seed)?;
        Ok(Policy { config, params })
    }

    /// A policy from saved tensors.
    pub fn from_tensors(
        config: PolicyConfig,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, ModelError> {
        config.validate()?;
        let params = load_params(specs(&config), tensors)?;
        Ok(Policy { config, params })
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }

    /// The parameters as named tensors (for saving).
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    fn p(&self, name: &str) -> Result<&Var, ModelError> {
        self.params
            .get(name)
            .ok_or_else(|| ModelError::Config(format!("missing parameter {name}")))
    }

    fn dense(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        Ok(x.matmul(self.p(&format!("{name}.w"))?)?
            .broadcast_add(self.p(&format!("{name}.b"))?)?)
    }

    fn conv(&self, x: &Tensor, name: &str, op: Conv3x3) -> Result<Tensor, ModelError> {
        Ok(op.apply(
            x,
            self.p(&format!("{name}.w"))?,
            self.p(&format!("{name}.b"))?,
        )?)
    }

    /// The encoder's bottleneck `[B, b, b, channels.last]` of pictures `[B, side, side, 3]`.
    pub fn encode(&self, pictures: &Tensor) -> Result<Tensor, ModelError> {
        let down = Conv3x3 {
            stride: 2,
            upsample: false,
            relu: true,
        };
        let mut h = pictures.clone();
        for i in 0..self.config.channels.len() {
            h = self.conv(&h, &format!("enc{i}"), down)?;
        }
        Ok(h)
    }

    /// The normalised action chunk `[B, chunk * action_dim]` from a bottleneck.
    pub fn head(&self, bottleneck: &Tensor, state: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let b = bottleneck.dim(0)?;
        let mut h = self.dense(&bottleneck.reshape((b, ()))?, "head0")?.relu()?;
        if let Some(s) = state {
            h = Tensor::cat(&[&h, s], 1)?;
        }
        let h = self.dense(&h, "head1")?.relu()?;
        self.dense(&h, "action")
    }

    /// The scaled flow field `[B, flow_side, flow_side, 2]` predicted from a bottleneck.
    pub fn decode_flow(&self, bottleneck: &Tensor) -> Result<Tensor, ModelError> {
        let up = Conv3x3 {
            stride: 1,
            upsample: true,
            relu: true,
        };
        let n = self.config.decoder_widths().len();
        let mut h = bottleneck.clone();
        for i in 0..n {
            let op = Conv3x3 {
                relu: i + 1 < n,
                ..up
            };
            h = self.conv(&h, &format!("flow{i}"), op)?;
        }
        Ok(h)
    }

    /// The training loss of a batch: `bc + flow_weight * flow`.
    pub fn loss(&self, batch: &PolicyBatch, flow_weight: f64) -> Result<PolicyLoss, ModelError> {
        let z = self.encode(&batch.pictures)?;
        let pred = self.head(&z, batch.state.as_ref())?;
        let per_sample = (pred - &batch.actions)?.sqr()?.mean(D::Minus1)?;
        let weight_sum = batch.action_weight.sum_all()?.to_scalar::<f32>()?.max(1.0);
        let bc = ((per_sample * &batch.action_weight)?.sum_all()? / weight_sum as f64)?;
        let flow = (self.decode_flow(&z)? - &batch.flow)?.sqr()?.mean_all()?;
        let loss = if flow_weight == 0.0 {
            // No gradient reaches the decoder (its parameters stay as initialised).
            bc.clone()
        } else {
            (&bc + (&flow * flow_weight)?)?
        };
        Ok(PolicyLoss { loss, bc, flow })
    }

    /// The action chunks (raw units, `[chunk][action_dim]` per observation) for pictures
    /// `[B, side, side, 3]` in `[0, 1]` (not yet offset) and raw states (`B * state_dim`
    /// values; empty without state input).
    pub fn act(&self, pictures: Vec<f32>, states: &[f32]) -> Result<Vec<Vec<f32>>, ModelError> {
        let c = &self.config;
        let len = c.image_side * c.image_side * COLOUR_PLANES;
        let b = pictures.len() / len.max(1);
        let px = Tensor::from_vec(
            pictures,
            (b, c.image_side, c.image_side, COLOUR_PLANES),
            &Device::Cpu,
        )?;
        let px = (px - PIXEL_OFFSET as f64)?;
        let state = if c.state_dim > 0 {
            let s = standardise(states, &c.state_mean, &c.state_std);
            Some(Tensor::from_vec(s, (b, c.state_dim), &Device::Cpu)?)
        } else {
            None
        };
        let out = self.head(&self.encode(&px)?, state.as_ref())?;
        let rows = out.to_vec2::<f32>()?;
        Ok(rows
            .into_iter()
            .map(|r| {
                r.chunks_exact(c.action_dim)
                    .flat_map(|a| {
                        a.iter()
                            .zip(&c.action_mean)
                            .zip(&c.action_std)
                            .map(|((v, m), s)| v * s + m)
                    })
                    .collect()
            })
            .collect())
    }
}

/// `(x - mean) / std` per dimension of consecutive vectors of `mean.len()` values.
pub fn standardise(x: &[f32], mean: &[f32], std: &[f32]) -> Vec<f32> {
    x.chunks_exact(mean.len().max(1))
        .flat_map(|v| v.iter().zip(mean).zip(std).map(|((v, m), s)| (v - m) / s))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn tiny(state_dim: usize) -> PolicyConfig {
        PolicyConfig {
            camera: "image".into(),
            camera_height: 32,
            camera_width: 32,
            image_side: 16,
            channels: vec![4, 8],
            hidden: 16,
            chunk: 3,
            action_dim: 2,
            state_dim,
            flow_side: 8,
            flow_scale: 1.0,
            action_mean: vec![0.0, 1.0],
            action_std: vec![1.0, 2.0],
            state_mean: vec![0.0; state_dim],
            state_std: vec![1.0; state_dim],
        }
    }

    fn batch(cfg: &PolicyConfig, b: usize, weight: [f32; 2]) -> PolicyBatch {
        let dev = &Device::Cpu;
        let s = cfg.image_side;
        let ramp = |n: usize, k: f32| (0..n).map(|i| (i as f32 * k).sin()).collect::<Vec<_>>();
        PolicyBatch {
            pictures: Tensor::from_vec(ramp(b * s * s * 3, 0.1), (b, s, s, 3), dev).unwrap(),
            state: (cfg.state_dim > 0).then(|| {
                Tensor::from_vec(ramp(b * cfg.state_dim, 0.7), (b, cfg.state_dim), dev).unwrap()
            }),
            actions: Tensor::from_vec(ramp(b * cfg.chunk_len(), 0.3), (b, cfg.chunk_len()), dev)
                .unwrap(),
            action_weight: Tensor::from_vec(weight.repeat(b / 2), b, dev).unwrap(),
            flow: Tensor::from_vec(
                ramp(b * cfg.flow_side.pow(2) * 2, 0.05),
                (b, cfg.flow_side, cfg.flow_side, 2),
                dev,
            )
            .unwrap(),
        }
    }

    #[test]
    fn shapes_flops_and_bad_configs() {
        let cfg = tiny(3);
        let p = Policy::new(cfg.clone(), 1).unwrap();
        let x = Tensor::zeros((2, 16, 16, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let z = p.encode(&x).unwrap();
        assert_eq!(z.dims(), &[2, 4, 4, 8]);
        assert_eq!(p.decode_flow(&z).unwrap().dims(), &[2, 8, 8, 2]);
        let chunks = p.act(vec![0.5; 2 * 16 * 16 * 3], &[0.0; 6]).unwrap();
        assert_eq!((chunks.len(), chunks[0].len()), (2, 6));
        assert!(cfg.forward_flops() > 0);
        let err = PolicyConfig {
            flow_side: 12,
            ..tiny(0)
        }
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("flow side 12"), "{err}");
        let err = PolicyConfig {
            action_std: vec![1.0, 0.0],
            ..tiny(0)
        }
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("standard deviations"), "{err}");
    }

    #[test]
    fn action_weights_mask_samples_and_lambda_zero_leaves_the_decoder_untouched() {
        let cfg = tiny(0);
        let p = Policy::new(cfg.clone(), 2).unwrap();
        // Weight 0 on every second sample: changing its target action does not move the loss.
        let a = batch(&cfg, 4, [1.0, 0.0]);
        let mut b = batch(&cfg, 4, [1.0, 0.0]);
        let mut acts = b.actions.to_vec2::<f32>().unwrap();
        acts[1].iter_mut().for_each(|v| *v += 5.0);
        b.actions = Tensor::new(acts, &Device::Cpu).unwrap();
        let (la, lb) = (p.loss(&a, 0.0).unwrap(), p.loss(&b, 0.0).unwrap());
        let s = |t: &Tensor| t.to_scalar::<f32>().unwrap();
        assert_eq!(s(&la.bc), s(&lb.bc));
        // With lambda = 0 the flow decoder gets no gradient; with lambda > 0 it does.
        let grads = la.loss.backward().unwrap();
        assert!(grads.get(&p.params["flow0.w"]).is_none());
        assert!(grads.get(&p.params["enc0.w"]).is_some());
        let l1 = p.loss(&a, 0.01).unwrap();
        let grads = l1.loss.backward().unwrap();
        assert!(grads.get(&p.params["flow0.w"]).is_some());
        let total = s(&l1.bc) + 0.01 * s(&l1.flow);
        assert!((s(&l1.loss) - total).abs() < 1e-6 * total.abs().max(1.0));
    }
}
