//! The co-training policy of FlowRetrieval (method.md stage 3): a visual encoder `phi_enc`, an
//! action head `phi_BC` predicting the action chunk `a_{t:t+k}`, and the auxiliary flow decoder
//! `phi_aux` on the encoder's bottleneck, trained with `L = L_BC + lambda * L_flow`.
//!
//! The CPU default is the VAE's building blocks at policy sizes: four stride-2 3x3
//! convolutions ([`Conv3x3`], the fused op with its own backward) from a 64x64 RGB picture to
//! a 4x4 bottleneck; an MLP head (the flattened bottleneck, optionally the normalised state,
//! two ReLU layers) regressing the normalised chunk (MSE); and an upsample+conv decoder from
//! the bottleneck to the flow field at `flow_side`.
//!
//! `head = diffusion` swaps the regression head for the authors' choice, a DDPM over the chunk
//! ([`super::diffusion`]: 20 steps, cosine schedule) whose noise predictor is an MLP-ResNet
//! conditioned on the same observation features and a timestep embedding. Its `L_BC` is the
//! noise-prediction MSE; acting runs the 20 reverse steps (the encoder once).

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor, Var, D};
use serde::{Deserialize, Serialize};

use super::conv::{stack_flops, Conv3x3};
use super::diffusion::{time_embedding, NoiseSchedule, DEFAULT_DIFFUSION_STEPS, TIME_EMBED_DIM};
use super::layers::Layers;
use super::resnet::{conv as resnet_conv, trunk_flops, trunk_specs, GROUPS};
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
/// Residual blocks of the diffusion head's noise predictor (an MLP-ResNet, method.md stage 3).
pub const DIFFUSION_BLOCKS: usize = 3;

crate::choice_enum! {
    /// How the action head turns observation features into a chunk.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum HeadKind {
        /// Two ReLU layers regressing the standardised chunk (MSE): cheap, the CPU default.
        Mlp = "mlp",
        /// A DDPM over the standardised chunk with an MLP-ResNet noise predictor (the authors').
        Diffusion = "diffusion",
    }
    default Mlp;
}

crate::choice_enum! {
    /// The visual encoder `phi_enc`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum EncoderKind {
        /// One fused stride-2 3x3 convolution per width (CPU only): the CPU default.
        Small = "small",
        /// ResNet-18 with GroupNorm (the VAE's trunk, [`super::resnet`]: Diffusion Policy's
        /// BatchNorm-free ResNet), on candle's own convolutions so it runs on accelerators; its
        /// flow decoder is candle's nearest upsample + conv too.
        Resnet18 = "resnet18",
    }
    default Small;
}

fn default_diffusion_steps() -> usize {
    DEFAULT_DIFFUSION_STEPS
}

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
    /// The visual encoder (configs saved before the switch read as `small`).
    #[serde(default)]
    pub encoder: EncoderKind,
    /// Encoder widths (one per level, or per ResNet stage); the flow decoder mirrors them.
    pub channels: Vec<usize>,
    pub hidden: usize,
    /// Actions per prediction.
    pub chunk: usize,
    pub action_dim: usize,
    /// The action head (configs saved before the diffusion head existed read as `mlp`).
    #[serde(default)]
    pub head: HeadKind,
    /// Denoising steps of the diffusion head, for training and sampling.
    #[serde(default = "default_diffusion_steps")]
    pub diffusion_steps: usize,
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
        self.image_side / self.downsampling()
    }

    /// How many times smaller the bottleneck's side is than the picture's: a halving per
    /// level for `small`; the stem, the max-pool and every stage after the first for ResNet.
    fn downsampling(&self) -> usize {
        match self.encoder {
            EncoderKind::Small => 1 << self.channels.len(),
            EncoderKind::Resnet18 => 1 << (self.channels.len() + 1),
        }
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
        if self.channels.is_empty() || self.channels.contains(&0) {
            return bad(format!(
                "encoder widths {:?} must be positive",
                self.channels
            ));
        }
        if self.encoder == EncoderKind::Resnet18
            && self.channels.iter().any(|c| !c.is_multiple_of(GROUPS))
        {
            return bad(format!(
                "ResNet widths {:?} must be multiples of its {GROUPS} GroupNorm groups",
                self.channels
            ));
        }
        let levels = self.downsampling();
        if !self.image_side.is_multiple_of(levels) {
            return bad(format!(
                "the picture side {} must be divisible by {levels} for {} {:?} encoder levels",
                self.image_side,
                self.channels.len(),
                self.encoder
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
        if self.head == HeadKind::Diffusion && self.diffusion_steps == 0 {
            return bad("the diffusion head needs at least one denoising step".into());
        }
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
        match self.encoder {
            EncoderKind::Small => {
                let (convs, (side, _, c)) =
                    stack_flops(&Conv3x3::DOWN, (s, s, cin), self.channels.iter().copied());
                f += convs;
                (s, cin) = (side, c);
            }
            EncoderKind::Resnet18 => {
                let (trunk, (side, _)) = trunk_flops(s, s, cin, &self.channels);
                f += trunk;
                (s, cin) = (side, self.channels.last().copied().unwrap_or(cin));
            }
        }
        let dense = |a: usize, b: usize| 2 * (a * b) as u64;
        f += dense(self.bottleneck_len(), self.hidden);
        f += match self.head {
            HeadKind::Mlp => {
                dense(self.hidden + self.state_dim, self.hidden)
                    + dense(self.hidden, self.chunk_len())
            }
            // One noise prediction (training's forward pass; sampling runs `diffusion_steps`).
            HeadKind::Diffusion => {
                let c = self.condition_len();
                dense(self.chunk_len() + c, self.hidden)
                    + DIFFUSION_BLOCKS as u64
                        * (dense(self.hidden + c, self.hidden) + dense(self.hidden, self.hidden))
                    + dense(self.hidden, self.chunk_len())
            }
        };
        f + stack_flops(&Conv3x3::UP, (s, s, cin), self.decoder_widths()).0
    }

    /// Width of the diffusion head's conditioning: observation features, state, timestep.
    fn condition_len(&self) -> usize {
        self.hidden + self.state_dim + TIME_EMBED_DIM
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
    let mut cin = COLOUR_PLANES;
    match cfg.encoder {
        EncoderKind::Small => {
            for (i, &c) in cfg.channels.iter().enumerate() {
                push_layer(
                    &mut out,
                    format!("enc{i}"),
                    vec![3, 3, cin, c],
                    9 * cin,
                    true,
                );
                cin = c;
            }
        }
        EncoderKind::Resnet18 => cin = trunk_specs(&mut out, "enc", cin, &cfg.channels),
    }
    let flat = cfg.bottleneck_len();
    push_layer(&mut out, "head0".into(), vec![flat, cfg.hidden], flat, true);
    let (n, h) = (cfg.chunk_len(), cfg.hidden);
    match cfg.head {
        HeadKind::Mlp => {
            let h1 = h + cfg.state_dim;
            push_layer(&mut out, "head1".into(), vec![h1, h], h1, true);
            push_layer(&mut out, "action".into(), vec![h, n], h, false);
        }
        HeadKind::Diffusion => {
            let c = cfg.condition_len();
            push_layer(&mut out, "dif_in".into(), vec![n + c, h], n + c, true);
            for i in 0..DIFFUSION_BLOCKS {
                push_layer(&mut out, format!("dif{i}a"), vec![h + c, h], h + c, true);
                // Each block starts as the identity (its output layer zero), so the residual
                // stack trains stably from the first step.
                out.push(ParamSpec::zeros(format!("dif{i}b.w"), vec![h, h]));
                out.push(ParamSpec::zeros(format!("dif{i}b.b"), vec![h]));
            }
            push_layer(&mut out, "dif_out".into(), vec![h, n], h, false);
        }
    }
    let widths = cfg.decoder_widths();
    let last = widths.len() - 1;
    for (i, c) in widths.into_iter().enumerate() {
        let name = format!("flow{i}");
        match cfg.encoder {
            EncoderKind::Small => push_layer(&mut out, name, vec![3, 3, cin, c], 9 * cin, i < last),
            // Candle's `conv2d` kernels are `[out, in, 3, 3]`.
            EncoderKind::Resnet18 => resnet_conv(&mut out, &name, c, cin, 3, true),
        }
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
    /// Seeds the diffusion head's timestep and noise draws for this batch (the MLP head draws
    /// nothing); training passes a function of (run seed, step), so a resumed run draws the same.
    pub noise_seed: u64,
}

/// What one training forward pass returns.
pub struct PolicyLoss {
    /// `bc + lambda * flow`, the scalar to differentiate.
    pub loss: Tensor,
    /// Weighted mean squared error of the normalised chunk (MLP head) or of the predicted
    /// noise (diffusion head).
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

    fn dense(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        Layers(&self.params).dense(x, name)
    }

    fn conv(&self, x: &Tensor, name: &str, op: Conv3x3) -> Result<Tensor, ModelError> {
        Layers(&self.params).conv3x3(x, name, op)
    }

    /// The encoder's bottleneck `[B, b, b, channels.last]` of pictures `[B, side, side, 3]`.
    pub fn encode(&self, pictures: &Tensor) -> Result<Tensor, ModelError> {
        if self.config.encoder == EncoderKind::Resnet18 {
            let x = pictures.permute((0, 3, 1, 2))?.contiguous()?;
            let h = Layers(&self.params).trunk(&x, "enc", self.config.channels.len())?;
            return Ok(h.permute((0, 2, 3, 1))?.contiguous()?);
        }
        let mut h = pictures.clone();
        for i in 0..self.config.channels.len() {
            h = self.conv(&h, &format!("enc{i}"), Conv3x3::DOWN)?;
        }
        Ok(h)
    }

    /// The observation features both heads read: the first dense layer on the flattened
    /// bottleneck, then the standardised state when the policy reads one.
    fn features(&self, bottleneck: &Tensor, state: Option<&Tensor>) -> Result<Tensor, ModelError> {
        let b = bottleneck.dim(0)?;
        let h = self.dense(&bottleneck.reshape((b, ()))?, "head0")?.relu()?;
        Ok(match state {
            Some(s) => Tensor::cat(&[&h, s], 1)?,
            None => h,
        })
    }

    /// The MLP head's normalised chunk `[B, chunk * action_dim]` from the features.
    fn regress(&self, features: &Tensor) -> Result<Tensor, ModelError> {
        let h = self.dense(features, "head1")?.relu()?;
        self.dense(&h, "action")
    }

    /// The diffusion head's noise prediction for noisy chunks `x_t` `[B, chunk_len]`, each at
    /// its timestep, from the features.
    fn denoise(&self, x_t: &Tensor, t: &[usize], features: &Tensor) -> Result<Tensor, ModelError> {
        let emb: Vec<f32> = t.iter().flat_map(|&t| time_embedding(t)).collect();
        let emb = Tensor::from_vec(emb, (t.len(), TIME_EMBED_DIM), x_t.device())?;
        let cond = Tensor::cat(&[features, &emb], 1)?;
        let mut h = self
            .dense(&Tensor::cat(&[x_t, &cond], 1)?, "dif_in")?
            .relu()?;
        for i in 0..DIFFUSION_BLOCKS {
            let r = self
                .dense(&Tensor::cat(&[&h, &cond], 1)?, &format!("dif{i}a"))?
                .relu()?;
            h = (h + self.dense(&r, &format!("dif{i}b"))?)?;
        }
        self.dense(&h, "dif_out")
    }

    fn schedule(&self) -> NoiseSchedule {
        NoiseSchedule::cosine(self.config.diffusion_steps)
    }

    /// The normalised action chunk `[B, chunk * action_dim]` from a bottleneck: the MLP's
    /// regression, or the diffusion head's reverse chain from `x_T` drawn under `noise_seed`.
    pub fn head(
        &self,
        bottleneck: &Tensor,
        state: Option<&Tensor>,
        noise_seed: u64,
    ) -> Result<Tensor, ModelError> {
        let features = self.features(bottleneck, state)?;
        match self.config.head {
            HeadKind::Mlp => self.regress(&features),
            HeadKind::Diffusion => {
                let (b, n) = (bottleneck.dim(0)?, self.config.chunk_len());
                let schedule = self.schedule();
                let mut x = schedule.start(noise_seed, b * n);
                for t in (0..schedule.steps()).rev() {
                    let xt = Tensor::from_vec(x.clone(), (b, n), bottleneck.device())?;
                    let eps = self.denoise(&xt, &vec![t; b], &features)?;
                    let eps = eps.flatten_all()?.to_vec1::<f32>()?;
                    schedule.reverse_step(t, &mut x, &eps, noise_seed);
                }
                Ok(Tensor::from_vec(x, (b, n), bottleneck.device())?)
            }
        }
    }

    /// The scaled flow field `[B, flow_side, flow_side, 2]` predicted from a bottleneck.
    pub fn decode_flow(&self, bottleneck: &Tensor) -> Result<Tensor, ModelError> {
        if self.config.encoder == EncoderKind::Resnet18 {
            return self.decode_flow_nchw(bottleneck);
        }
        let n = self.config.decoder_widths().len();
        let mut h = bottleneck.clone();
        for i in 0..n {
            let op = Conv3x3 {
                relu: i + 1 < n,
                ..Conv3x3::UP
            };
            h = self.conv(&h, &format!("flow{i}"), op)?;
        }
        Ok(h)
    }

    /// [`Self::decode_flow`] on candle's own ops (nearest 2x upsample, 3x3 conv, ReLU but
    /// last), for the ResNet encoder: it runs wherever candle does.
    fn decode_flow_nchw(&self, bottleneck: &Tensor) -> Result<Tensor, ModelError> {
        let l = Layers(&self.params);
        let n = self.config.decoder_widths().len();
        let mut h = bottleneck.permute((0, 3, 1, 2))?.contiguous()?;
        for i in 0..n {
            let (_, _, hh, ww) = h.dims4()?;
            h = l.conv2d(
                &h.upsample_nearest2d(2 * hh, 2 * ww)?,
                &format!("flow{i}"),
                1,
                true,
            )?;
            if i + 1 < n {
                h = h.relu()?;
            }
        }
        Ok(h.permute((0, 2, 3, 1))?.contiguous()?)
    }

    /// The training loss of a batch: `bc + flow_weight * flow`.
    pub fn loss(&self, batch: &PolicyBatch, flow_weight: f64) -> Result<PolicyLoss, ModelError> {
        let z = self.encode(&batch.pictures)?;
        let features = self.features(&z, batch.state.as_ref())?;
        let (pred, target) = match self.config.head {
            HeadKind::Mlp => (self.regress(&features)?, batch.actions.clone()),
            HeadKind::Diffusion => {
                let (b, n) = batch.actions.dims2()?;
                let schedule = self.schedule();
                let (t, eps) = schedule.training_draws(batch.noise_seed, b, n);
                let x0 = batch.actions.flatten_all()?.to_vec1::<f32>()?;
                let xt = schedule.add_noise(&x0, &eps, &t, n);
                let dev = batch.actions.device();
                let xt = Tensor::from_vec(xt, (b, n), dev)?;
                (
                    self.denoise(&xt, &t, &features)?,
                    Tensor::from_vec(eps, (b, n), dev)?,
                )
            }
        };
        let per_sample = (pred - target)?.sqr()?.mean(D::Minus1)?;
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
    /// values; empty without state input). `noise_seed` keys the diffusion head's draws, so
    /// the same call gives the same chunk.
    pub fn act(
        &self,
        pictures: Vec<f32>,
        states: &[f32],
        noise_seed: u64,
    ) -> Result<Vec<Vec<f32>>, ModelError> {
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
        let out = self.head(&self.encode(&px)?, state.as_ref(), noise_seed)?;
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
            encoder: EncoderKind::Small,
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
            head: HeadKind::Mlp,
            diffusion_steps: DEFAULT_DIFFUSION_STEPS,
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
            noise_seed: 5,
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
        let chunks = p.act(vec![0.5; 2 * 16 * 16 * 3], &[0.0; 6], 0).unwrap();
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

    #[test]
    fn the_diffusion_head_learns_distinct_chunks_and_samples_deterministically() {
        use crate::model::adam::{Adam, AdamConfig};
        use crate::model::trainer::Trainer;
        let cfg = PolicyConfig {
            head: HeadKind::Diffusion,
            ..tiny(0)
        };
        let p = Policy::new(cfg.clone(), 3).unwrap();
        assert!(p.params.contains_key("dif0a.w") && !p.params.contains_key("head1.w"));
        assert!(cfg.forward_flops() > tiny(0).forward_flops() / 2);
        // Two pictures (dark, bright), each with its own chunk, four copies each.
        let (s, n, b) = (cfg.image_side, cfg.chunk_len(), 8);
        let dev = &Device::Cpu;
        let px: Vec<f32> = (0..b)
            .flat_map(|i: usize| vec![if i.is_multiple_of(2) { -0.4 } else { 0.4 }; s * s * 3])
            .collect();
        let chunk = |i: usize| -> Vec<f32> {
            (0..n)
                .map(|j| if i.is_multiple_of(2) { 1.0 } else { -1.0 } * (j as f32 / n as f32 + 0.5))
                .collect()
        };
        let acts: Vec<f32> = (0..b).flat_map(chunk).collect();
        let mut batch = batch(&cfg, b, [1.0, 1.0]);
        batch.pictures = Tensor::from_vec(px, (b, s, s, 3), dev).unwrap();
        batch.actions = Tensor::from_vec(acts, (b, n), dev).unwrap();
        let sizes: Vec<usize> = p.params.values().map(|v| v.elem_count()).collect();
        let steps = 1500;
        let adam = AdamConfig {
            lr: 3e-3,
            warmup_steps: 10,
            total_steps: steps,
            ..AdamConfig::default()
        };
        let mut trainer = Trainer::new(p, Adam::new(adam, &sizes)).unwrap();
        let first = trainer.model.loss(&batch, 0.0).unwrap().bc;
        let first = first.to_scalar::<f32>().unwrap();
        for step in 0..steps {
            batch.noise_seed = step;
            let loss = trainer.model.loss(&batch, 0.0).unwrap().loss;
            trainer.minimise(&loss).unwrap();
        }
        let last = trainer.model.loss(&batch, 0.0).unwrap().bc;
        let last = last.to_scalar::<f32>().unwrap();
        let p = trainer.model;
        // The sampled chunks (raw units: mean + std * standardised) match each picture's.
        let pictures: Vec<f32> = [0.1f32, 0.9]
            .iter()
            .flat_map(|v| vec![*v; s * s * 3])
            .collect();
        let out = p.act(pictures.clone(), &[], 11).unwrap();
        assert_eq!(out, p.act(pictures, &[], 11).unwrap());
        for (i, got) in out.iter().enumerate() {
            let want: Vec<f32> = chunk(i)
                .chunks_exact(cfg.action_dim)
                .flat_map(|a| [a[0] * 1.0 + 0.0, a[1] * 2.0 + 1.0])
                .collect();
            let err = got
                .iter()
                .zip(&want)
                .map(|(g, w)| (g - w).abs())
                .fold(0.0f32, f32::max);
            assert!(
                err < 0.5,
                "picture {i}: {got:?} vs {want:?} (noise MSE {first} -> {last})"
            );
        }
    }

    #[test]
    fn the_resnet_encoder_runs_on_candle_ops_and_trains() {
        use crate::model::adam::{Adam, AdamConfig};
        use crate::model::trainer::Trainer;
        // 32 px through the stem, the max-pool and three strided stages: a 1x1 bottleneck,
        // doubled three times to the 8x8 flow.
        let cfg = PolicyConfig {
            encoder: EncoderKind::Resnet18,
            channels: vec![8, 8, 16, 16],
            image_side: 32,
            ..tiny(2)
        };
        let p = Policy::new(cfg.clone(), 4).unwrap();
        assert!(p.params.contains_key("enc.stem.w") && p.params.contains_key("enc.s3b1.c2.w"));
        assert_eq!(p.params["flow0.w"].dims(), &[16, 16, 3, 3]);
        let x = Tensor::zeros((2, 32, 32, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let z = p.encode(&x).unwrap();
        assert_eq!(z.dims(), &[2, 1, 1, 16]);
        assert_eq!(p.decode_flow(&z).unwrap().dims(), &[2, 8, 8, 2]);
        let chunks = p.act(vec![0.5; 32 * 32 * 3], &[0.0; 2], 0).unwrap();
        assert_eq!((chunks.len(), chunks[0].len()), (1, 6));
        assert!(cfg.forward_flops() > tiny(2).forward_flops());

        let batch = batch(&cfg, 4, [1.0, 1.0]);
        let sizes: Vec<usize> = p.params.values().map(|v| v.elem_count()).collect();
        let adam = AdamConfig {
            lr: 1e-3,
            warmup_steps: 1,
            total_steps: 40,
            ..AdamConfig::default()
        };
        let mut trainer = Trainer::new(p, Adam::new(adam, &sizes)).unwrap();
        let s = |t: &Tensor| t.to_scalar::<f32>().unwrap();
        let first = s(&trainer.model.loss(&batch, 0.01).unwrap().loss);
        for _ in 0..40 {
            let l = trainer.model.loss(&batch, 0.01).unwrap();
            let grads = l.loss.backward().unwrap();
            assert!(grads.get(&trainer.model.params["enc.stem.w"]).is_some());
            trainer.minimise(&l.loss).unwrap();
        }
        let last = s(&trainer.model.loss(&batch, 0.01).unwrap().loss);
        assert!(last < 0.5 * first, "{first} -> {last}");

        let err = PolicyConfig {
            channels: vec![6, 8, 16, 16],
            ..cfg
        }
        .validate()
        .unwrap_err();
        assert!(err.to_string().contains("GroupNorm groups"), "{err}");
    }
}
