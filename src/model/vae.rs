//! The motion VAE: flow field -> `(mu, log_std)` -> reparameterised sample -> flow field.
//!
//! The `small` architecture is the one of `scripts/peers/flax_vae.py` (so the benchmark runs
//! the same network in both frameworks): four stride-2 3x3 convolutions with ReLU, a dense
//! layer to `2 x latent`; a dense layer back to the bottleneck grid, three (nearest 2x
//! upsample, 3x3 conv, ReLU) blocks, and a last upsample + 3x3 conv to the two flow channels.
//! Tensors are NHWC; every convolution is the fused [`Conv3x3`] op.
//!
//! Loss: `MSE(recon, x) + beta * KL(N(mu, std) || N(0, 1))` with the KL written in `log_std`
//! (`0.5 (mu^2 + exp(2 log_std) - 1) - log_std` summed over the latent, averaged over the batch).
//! The authors' code clips a quantity it names `log_std` to `[-4, 15]` but feeds it to a KL
//! written for a log-variance; we keep one meaning, `log_std`, in both places, which is the
//! KL of the distribution the reparameterisation actually samples (`z = mu + exp(log_std) e`).

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var, D};
use serde::{Deserialize, Serialize};

use super::conv::{stack_flops, Conv3x3};
use super::layers::Layers;
use super::rng;
use super::ModelError;

/// The authors' KL weight (method.md stage 1: beta = 1e-4).
pub const DEFAULT_BETA: f64 = 1e-4;
/// The authors' clip of `log_std` (method.md stage 1).
pub const LOG_STD_RANGE: (f32, f32) = (-4.0, 15.0);
/// Encoder widths of the `small` architecture (those of the JAX peer).
pub const SMALL_CHANNELS: [usize; 4] = [32, 64, 128, 256];

/// What a model reads, and so how many channels its input planes have.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum VaeInput {
    /// Optical flow fields from the `flows` table: two planes `(u, v)` in pixels (FlowRetrieval).
    #[default]
    Flow,
    /// Behavior Retrieval's (image, action) pairs from the `frames` table: the RGB picture of
    /// `camera` (`None`: each frames file's primary camera, the flow stage's rule, so datasets
    /// whose cameras are named differently train together) resized to the model input, values in `[0, 1]` less 0.5, followed by the action
    /// broadcast to `action_dim` constant planes, each dimension standardised with the training
    /// data's mean and standard deviation. The decoder reconstructs every plane, so the latent
    /// codes what the scene looks like and what the robot does in it.
    ImageAction {
        camera: Option<String>,
        action_dim: usize,
        action_mean: Vec<f32>,
        action_std: Vec<f32>,
    },
}

/// Offset subtracted from `[0, 1]` pixel values, so image planes are centred like flows.
pub const PIXEL_OFFSET: f32 = 0.5;
/// Colour planes of an image-action input.
pub const COLOUR_PLANES: usize = 3;

impl VaeInput {
    /// True for flow models (the default, left out of stored configs so their ids stay put).
    pub fn is_flow(&self) -> bool {
        matches!(self, VaeInput::Flow)
    }

    /// The name used on the command line and in pipeline files.
    pub fn kind(&self) -> InputKind {
        match self {
            VaeInput::Flow => InputKind::Flow,
            VaeInput::ImageAction { .. } => InputKind::ImageAction,
        }
    }

    /// Planes of one model input.
    pub fn channels(&self) -> usize {
        match self {
            VaeInput::Flow => 2,
            VaeInput::ImageAction { action_dim, .. } => COLOUR_PLANES + action_dim,
        }
    }
}

crate::choice_enum! {
    /// The kinds of [`VaeInput`], as users name them.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum InputKind {
        /// Optical flow (FlowRetrieval's motion VAE).
        Flow = "flow",
        /// (image, action) pairs (Behavior Retrieval's state-action VAE).
        ImageAction = "image-action",
    }
    default Flow;
}

impl InputKind {
    /// The label used in messages and file names.
    pub fn name(self) -> &'static str {
        match self {
            InputKind::Flow => "flow",
            InputKind::ImageAction => "image-action",
        }
    }
}

crate::choice_enum! {
    /// Network architecture.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Arch {
        /// Four-level conv encoder / upsample+conv decoder, sized for CPUs (the JAX peer's).
        Small = "small",
        /// The authors' ResNet-18 / GroupNorm encoder and upsampling decoder
        /// ([`super::resnet`]), for accelerators.
        Resnet18 = "resnet18",
    }
}

impl Arch {
    /// The encoder widths used when the config names none.
    pub fn default_channels(self) -> Vec<usize> {
        match self {
            Arch::Small => SMALL_CHANNELS.to_vec(),
            Arch::Resnet18 => super::resnet::RESNET18_WIDTHS.to_vec(),
        }
    }
}

/// Everything that defines the network and how it reads a flow field. Stored with the weights;
/// part of the model id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VaeConfig {
    pub arch: Arch,
    /// What the model reads (flows unless the stored config says otherwise).
    #[serde(default, skip_serializing_if = "VaeInput::is_flow")]
    pub input: VaeInput,
    /// Resolution of the stored flow fields the model reads (height, width); for image-action
    /// models, the side the pictures are resized to (with `pool` 1).
    pub flow_height: usize,
    pub flow_width: usize,
    /// Average-pooling factor from the stored field to the model input (1 = none): the model
    /// sees `(flow_height / pool) x (flow_width / pool)` fields, each value the mean of a
    /// `pool x pool` block, still in pixels of the stored resolution.
    pub pool: usize,
    /// Values are multiplied by this before the encoder (and the decoder's output divided by
    /// it to give pixels): 1 / RMS of the training flows unless set.
    pub input_scale: f32,
    pub latent: usize,
    /// Encoder widths; the decoder mirrors them.
    pub channels: Vec<usize>,
    pub log_std_min: f32,
    pub log_std_max: f32,
    pub beta: f64,
}

impl VaeConfig {
    /// The model input's (height, width).
    pub fn input_size(&self) -> (usize, usize) {
        (self.flow_height / self.pool, self.flow_width / self.pool)
    }

    /// Planes of one model input.
    pub fn in_channels(&self) -> usize {
        self.input.channels()
    }

    /// Values of one model input.
    pub fn input_len(&self) -> usize {
        let (h, w) = self.input_size();
        h * w * self.in_channels()
    }

    /// Turns raw inputs (flows in pixels; pixels in `[0, 1]` and raw actions) into the values
    /// the encoder reads, in place. Training, validation and embedding all go through here.
    pub fn normalise(&self, x: &mut [f32]) {
        match &self.input {
            VaeInput::Flow => x.iter_mut().for_each(|v| *v *= self.input_scale),
            VaeInput::ImageAction {
                action_mean,
                action_std,
                ..
            } => {
                for px in x.chunks_exact_mut(self.in_channels()) {
                    let (rgb, act) = px.split_at_mut(COLOUR_PLANES);
                    rgb.iter_mut().for_each(|v| *v -= PIXEL_OFFSET);
                    for ((v, m), s) in act.iter_mut().zip(action_mean).zip(action_std) {
                        *v = (*v - m) / s;
                    }
                }
            }
        }
    }

    /// Raw inputs (whole rows of [`VaeConfig::input_len`] values) normalised and shaped as the
    /// encoder's `[B, h, w, in_channels]` batch.
    pub fn input_tensor(&self, mut raw: Vec<f32>) -> Result<Tensor, ModelError> {
        self.normalise(&mut raw);
        let (h, w) = self.input_size();
        let rows = raw.len() / self.input_len().max(1);
        Ok(Tensor::from_vec(
            raw,
            (rows, h, w, self.in_channels()),
            &Device::Cpu,
        )?)
    }

    /// Checks the shape constraints, naming what is wrong.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.pool == 0
            || !self.flow_height.is_multiple_of(self.pool)
            || !self.flow_width.is_multiple_of(self.pool)
        {
            return bad(format!(
                "pool {} does not divide the {}x{} flow fields",
                self.pool, self.flow_width, self.flow_height
            ));
        }
        let (h, w) = self.input_size();
        let levels = self.downsampling();
        if self.channels.is_empty() || !h.is_multiple_of(levels) || !w.is_multiple_of(levels) {
            return bad(format!(
                "the model input {w}x{h} (flows {}x{} pooled by {}) must be divisible by {levels} for {} encoder levels",
                self.flow_width, self.flow_height, self.pool, self.channels.len()
            ));
        }
        if self.arch == Arch::Resnet18
            && self
                .channels
                .iter()
                .any(|c| *c == 0 || !c.is_multiple_of(super::resnet::GROUPS))
        {
            return bad(format!(
                "resnet18 widths {:?} must be multiples of its {} GroupNorm groups",
                self.channels,
                super::resnet::GROUPS
            ));
        }
        if let VaeInput::ImageAction {
            action_dim,
            action_mean,
            action_std,
            ..
        } = &self.input
        {
            if action_mean.len() != *action_dim
                || action_std.len() != *action_dim
                || action_std.iter().any(|s| !(s.is_finite() && *s > 0.0))
                || action_mean.iter().any(|m| !m.is_finite())
            {
                return bad(format!(
                    "image-action input: {action_dim} action dimensions need as many finite means and positive standard deviations (have {} and {})",
                    action_mean.len(),
                    action_std.len()
                ));
            }
        }
        if self.latent == 0 || !(self.input_scale.is_finite() && self.input_scale > 0.0) {
            return bad(format!(
                "latent {} and input scale {} must be positive",
                self.latent, self.input_scale
            ));
        }
        Ok(())
    }

    /// Side reduction from the model input to the bottleneck: one stride-2 layer per width for
    /// `small`; the stem, the max-pool and every stage after the first for `resnet18`.
    pub fn downsampling(&self) -> usize {
        match self.arch {
            Arch::Small => 1 << self.channels.len(),
            Arch::Resnet18 => 1 << (self.channels.len() + 1),
        }
    }

    fn bottleneck(&self) -> (usize, usize, usize) {
        let (h, w) = self.input_size();
        let f = 1 << self.channels.len();
        (h / f, w / f, *self.channels.last().unwrap_or(&1))
    }

    /// Forward FLOPs of one sample (multiply-adds count 2), counted from the layer shapes like
    /// the JAX peer does.
    pub fn forward_flops(&self) -> u64 {
        self.flops().0 + self.flops().1
    }

    /// FLOPs of encoding one sample (to `mu` and `log_std`).
    pub fn encode_flops(&self) -> u64 {
        self.flops().0
    }

    /// (encoder, decoder) FLOPs of one sample.
    fn flops(&self) -> (u64, u64) {
        if self.arch == Arch::Resnet18 {
            return super::resnet::flops(self);
        }
        let (h, w) = self.input_size();
        let (convs, bottleneck) = stack_flops(
            &Conv3x3::DOWN,
            (h, w, self.in_channels()),
            self.channels.iter().copied(),
        );
        let cells = (bottleneck.0 * bottleneck.1 * bottleneck.2) as u64;
        let enc = convs + 2 * cells * 2 * self.latent as u64;
        let widths = self.channels.iter().rev().skip(1).copied();
        let (convs, _) = stack_flops(&Conv3x3::UP, bottleneck, widths.chain([self.in_channels()]));
        (enc, 2 * self.latent as u64 * cells + convs)
    }
}

/// How a parameter starts.
#[derive(Debug, Clone, Copy)]
pub(super) enum Fill {
    /// Normal with this standard deviation (0: zeros).
    Normal(f32),
    /// Ones (normalisation scales).
    Ones,
}

/// One parameter's name, shape and initial values.
pub(super) struct ParamSpec {
    pub name: String,
    pub dims: Vec<usize>,
    pub fill: Fill,
}

impl ParamSpec {
    pub(super) fn normal(name: String, dims: Vec<usize>, std: f32) -> Self {
        ParamSpec {
            name,
            dims,
            fill: Fill::Normal(std),
        }
    }

    pub(super) fn zeros(name: String, dims: Vec<usize>) -> Self {
        Self::normal(name, dims, 0.0)
    }

    pub(super) fn ones(name: String, dims: Vec<usize>) -> Self {
        ParamSpec {
            name,
            dims,
            fill: Fill::Ones,
        }
    }
}

fn specs(cfg: &VaeConfig) -> Vec<ParamSpec> {
    match cfg.arch {
        Arch::Small => small_specs(cfg),
        Arch::Resnet18 => super::resnet::specs(cfg),
    }
}

/// Appends a layer's weight (`<name>.w`, of `dims`, the last its outputs) and zero bias
/// (`<name>.b`): He initialisation before a ReLU, LeCun otherwise (the variance-preserving
/// choices).
pub(super) fn push_layer(
    out: &mut Vec<ParamSpec>,
    name: String,
    dims: Vec<usize>,
    fan_in: usize,
    relu: bool,
) {
    let gain = if relu { 2.0 } else { 1.0 };
    let bias = vec![*dims.last().unwrap_or(&1)];
    out.push(ParamSpec::normal(
        format!("{name}.w"),
        dims,
        (gain / fan_in as f32).sqrt(),
    ));
    out.push(ParamSpec::zeros(format!("{name}.b"), bias));
}

fn small_specs(cfg: &VaeConfig) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let mut layer = |name: String, dims: Vec<usize>, fan_in: usize, relu: bool| {
        push_layer(&mut out, name, dims, fan_in, relu)
    };
    let mut cin = cfg.in_channels();
    for (i, &c) in cfg.channels.iter().enumerate() {
        layer(format!("enc{i}"), vec![3, 3, cin, c], 9 * cin, true);
        cin = c;
    }
    let (bh, bw, bc) = cfg.bottleneck();
    let cells = bh * bw * bc;
    layer("head".into(), vec![cells, 2 * cfg.latent], cells, false);
    layer("fc".into(), vec![cfg.latent, cells], cfg.latent, false);
    let dec: Vec<usize> = cfg.channels.iter().rev().skip(1).copied().collect();
    for (i, &c) in dec.iter().enumerate() {
        layer(format!("dec{i}"), vec![3, 3, cin, c], 9 * cin, true);
        cin = c;
    }
    layer(
        "out".into(),
        vec![3, 3, cin, cfg.in_channels()],
        9 * cin,
        false,
    );
    out
}

/// Fresh parameters for `specs`; each parameter's values are a function of `seed` and its
/// position in `specs` alone.
pub(super) fn init_params(
    specs: Vec<ParamSpec>,
    seed: u64,
) -> Result<BTreeMap<String, Var>, ModelError> {
    let mut params = BTreeMap::new();
    for (stream, s) in specs.into_iter().enumerate() {
        let n: usize = s.dims.iter().product();
        let values: Vec<f32> = match s.fill {
            Fill::Normal(std) => (0..n)
                .map(|i| std * rng::normal(seed, stream as u64, i as u64))
                .collect(),
            Fill::Ones => vec![1.0; n],
        };
        let t = Tensor::from_vec(values, s.dims.as_slice(), &Device::Cpu)?;
        params.insert(s.name, Var::from_tensor(&t)?);
    }
    Ok(params)
}

/// The parameters of `specs` from saved tensors: every one present with its shape.
pub(super) fn load_params(
    specs: Vec<ParamSpec>,
    tensors: &HashMap<String, Tensor>,
) -> Result<BTreeMap<String, Var>, ModelError> {
    let mut params = BTreeMap::new();
    for s in specs {
        let t = tensors
            .get(&s.name)
            .ok_or_else(|| ModelError::Config(format!("missing parameter {}", s.name)))?;
        if t.dims() != s.dims.as_slice() {
            return Err(ModelError::Config(format!(
                "parameter {} has shape {:?}, the config needs {:?}",
                s.name,
                t.dims(),
                s.dims
            )));
        }
        params.insert(s.name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
    }
    Ok(params)
}

/// A VAE with its parameters (candle `Var`s, so gradients flow to them).
pub struct Vae {
    pub config: VaeConfig,
    /// Parameters by name, in a fixed order.
    pub params: BTreeMap<String, Var>,
}

/// What one training forward pass returns.
pub struct LossParts {
    /// `mse + beta * kl`, the scalar to differentiate.
    pub loss: Tensor,
    pub mse: Tensor,
    pub kl: Tensor,
}

impl Vae {
    /// A freshly initialised model; weights are a function of `seed` alone.
    pub fn new(config: VaeConfig, seed: u64) -> Result<Self, ModelError> {
        config.validate()?;
        let params = init_params(specs(&config), seed)?;
        Ok(Vae { config, params })
    }

    /// A model from saved tensors (every parameter present with its shape).
    pub fn from_tensors(
        config: VaeConfig,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<Self, ModelError> {
        config.validate()?;
        let params = load_params(specs(&config), tensors)?;
        Ok(Vae { config, params })
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.params.values().map(|v| v.elem_count()).sum()
    }

    fn dense(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        Layers(&self.params).dense(x, name)
    }

    fn conv(&self, x: &Tensor, name: &str, op: Conv3x3) -> Result<Tensor, ModelError> {
        Layers(&self.params).conv3x3(x, name, op)
    }

    /// `(mu, log_std)` of inputs `[B, h, w, in_channels]` (already pooled and normalised).
    pub fn encode(&self, x: &Tensor) -> Result<(Tensor, Tensor), ModelError> {
        let out = match self.config.arch {
            Arch::Small => self.small_encode(x)?,
            Arch::Resnet18 => self.resnet_encode(x)?,
        };
        let d = self.config.latent;
        let mu = out.narrow(1, 0, d)?;
        let log_std = out
            .narrow(1, d, d)?
            .clamp(self.config.log_std_min, self.config.log_std_max)?;
        Ok((mu, log_std))
    }

    /// The `small` encoder up to its head's output (`mu` then `log_std`, before the clip).
    fn small_encode(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let mut h = x.clone();
        for i in 0..self.config.channels.len() {
            h = self.conv(&h, &format!("enc{i}"), Conv3x3::DOWN)?;
        }
        let b = h.dim(0)?;
        self.dense(&h.reshape((b, ()))?, "head")
    }

    /// Reconstructions `[B, h, w, in_channels]` (normalised units) of latents `[B, latent]`.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor, ModelError> {
        if self.config.arch == Arch::Resnet18 {
            return self.resnet_decode(z);
        }
        let (bh, bw, bc) = self.config.bottleneck();
        let b = z.dim(0)?;
        let mut h = self.dense(z, "fc")?.reshape((b, bh, bw, bc))?;
        for i in 0..self.config.channels.len() - 1 {
            h = self.conv(&h, &format!("dec{i}"), Conv3x3::UP)?;
        }
        self.conv(
            &h,
            "out",
            Conv3x3 {
                relu: false,
                ..Conv3x3::UP
            },
        )
    }

    /// The training loss of a batch with reparameterisation noise `eps` (`[B, latent]`).
    pub fn loss(&self, x: &Tensor, eps: &Tensor) -> Result<LossParts, ModelError> {
        let (mu, log_std) = self.encode(x)?;
        let z = (&mu + log_std.exp()?.mul(eps)?)?;
        let recon = self.decode(&z)?;
        let mse = (recon - x)?.sqr()?.mean_all()?;
        let kl = Self::kl(&mu, &log_std)?.mean_all()?;
        let loss = (&mse + (&kl * self.config.beta)?)?;
        Ok(LossParts { loss, mse, kl })
    }

    /// Per sample `KL(N(mu, exp(log_std)) || N(0, I))`:
    /// `0.5 (mu² + exp(2 log_std) − 1) − log_std` summed over the latent (`[B]`).
    pub fn kl(mu: &Tensor, log_std: &Tensor) -> Result<Tensor, ModelError> {
        let terms = ((mu.sqr()? + (log_std * 2.0)?.exp()?)? - 1.0)?;
        Ok(((terms * 0.5)? - log_std)?.sum(D::Minus1)?)
    }

    /// Reconstruction from the posterior mean (no sampling), for validation.
    pub fn reconstruct(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let (mu, _) = self.encode(x)?;
        self.decode(&mu)
    }

    /// The parameters as named tensors (for saving).
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn tiny() -> VaeConfig {
        VaeConfig {
            arch: Arch::Small,
            input: VaeInput::Flow,
            flow_height: 32,
            flow_width: 32,
            pool: 2,
            input_scale: 1.0,
            latent: 8,
            channels: vec![8, 16],
            log_std_min: LOG_STD_RANGE.0,
            log_std_max: LOG_STD_RANGE.1,
            beta: DEFAULT_BETA,
        }
    }

    #[test]
    fn flops_match_the_peers_count_for_its_architecture() {
        // jax_vae.py's flops(64, 64), computed by its formula.
        let cfg = VaeConfig {
            flow_height: 64,
            flow_width: 64,
            pool: 1,
            latent: 64,
            channels: SMALL_CHANNELS.to_vec(),
            ..tiny()
        };
        let (mut f, mut s, mut cin) = (0u64, 64u64, 2u64);
        for c in [32u64, 64, 128, 256] {
            s /= 2;
            f += 2 * s * s * 9 * cin * c;
            cin = c;
        }
        f += 2 * s * s * 256 * 2 * 64 + 2 * 64 * s * s * 256;
        for c in [128u64, 64, 32] {
            s *= 2;
            f += 2 * s * s * 9 * cin * c;
            cin = c;
        }
        s *= 2;
        f += 2 * s * s * 9 * cin * 2;
        assert_eq!(cfg.forward_flops(), f);
    }

    fn image_action(action_dim: usize) -> VaeConfig {
        VaeConfig {
            input: VaeInput::ImageAction {
                camera: Some("cam".into()),
                action_dim,
                action_mean: vec![1.0; action_dim],
                action_std: vec![2.0; action_dim],
            },
            flow_height: 16,
            flow_width: 16,
            pool: 1,
            ..tiny()
        }
    }

    #[test]
    fn image_action_models_read_colour_and_action_planes() {
        let cfg = image_action(2);
        assert_eq!(cfg.in_channels(), 5);
        assert_eq!(cfg.input_len(), 16 * 16 * 5);
        let vae = Vae::new(cfg.clone(), 0).expect("vae");
        let x = Tensor::zeros((2, 16, 16, 5), DType::F32, &Device::Cpu).expect("x");
        let (mu, _) = vae.encode(&x).expect("encode");
        assert_eq!(vae.decode(&mu).expect("decode").dims(), &[2, 16, 16, 5]);
        // Pixels lose the offset, actions are standardised, at every pixel.
        let mut px = [0.5, 1.0, 0.0, 3.0, -1.0].repeat(2);
        cfg.normalise(&mut px);
        assert_eq!(px, [0.0, 0.5, -0.5, 1.0, -1.0].repeat(2));
        // A flow model's stored config has no input key, so its id does not move.
        let json = serde_json::to_value(tiny()).expect("json");
        assert!(json.get("input").is_none(), "{json}");
        let back: VaeConfig = serde_json::from_value(json).expect("parse");
        assert_eq!(back.input, VaeInput::Flow);
        let bad = Vae::new(
            VaeConfig {
                input: VaeInput::ImageAction {
                    camera: None,
                    action_dim: 2,
                    action_mean: vec![0.0; 2],
                    action_std: vec![0.0, 1.0],
                },
                ..image_action(2)
            },
            0,
        )
        .err()
        .expect("zero std");
        assert!(bad.to_string().contains("standard deviations"), "{bad}");
    }

    #[test]
    fn shapes_round_trip_and_bad_configs_are_named() {
        let vae = Vae::new(tiny(), 0).expect("vae");
        let x = Tensor::zeros((3, 16, 16, 2), DType::F32, &Device::Cpu).expect("x");
        let (mu, ls) = vae.encode(&x).expect("encode");
        assert_eq!(mu.dims(), &[3, 8]);
        assert_eq!(ls.dims(), &[3, 8]);
        assert_eq!(vae.decode(&mu).expect("decode").dims(), &[3, 16, 16, 2]);
        let err = Vae::new(
            VaeConfig {
                flow_height: 36,
                ..tiny()
            },
            0,
        )
        .err()
        .expect("bad");
        assert!(err.to_string().contains("divisible"), "{err}");
        let a = Vae::new(tiny(), 5).expect("a").tensors();
        let b = Vae::new(tiny(), 5).expect("b").tensors();
        for ((na, ta), (_, tb)) in a.iter().zip(&b) {
            let (va, vb) = (
                ta.flatten_all().expect("f").to_vec1::<f32>().expect("v"),
                tb.flatten_all().expect("f").to_vec1::<f32>().expect("v"),
            );
            assert_eq!(va, vb, "{na}");
        }
    }
}
