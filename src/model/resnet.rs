//! The paper's VAE architecture (`--arch resnet18`), as method.md reads it from the authors'
//! code: a ResNet-18 encoder with GroupNorm (4 groups) -> mean-pool -> Dense(128) -> MLP
//! 300-400 -> `(mu, log_std)`; decoder MLP 300-400 -> Dense(512) -> a ResNet-18-shaped
//! upsampling decoder (nearest 2x upsample + basic blocks) -> the input planes.
//!
//! Written with candle's own `conv2d`, `max_pool2d` and `upsample_nearest2d` (NCHW inside; the
//! model's inputs and outputs stay NHWC like the `small` architecture's), so it runs wherever
//! candle does, accelerators included; on a CPU its cost (about 1.2 GFLOP per 64x64 sample
//! forward) makes it the accelerator choice, not the default.
//!
//! Shapes: the stem (7x7 stride 2) and a 3x3 stride-2 max-pool take the input to a quarter of
//! its side, stages 2-4 halve it again, so inputs must be divisible by 32; the bottleneck is
//! `side / 32` (with other widths lists, one halving per stage after the first). The decoder mirrors the stages from there and ends with two nearest 2x
//! upsamples (a 3x3 conv block at half resolution, a last 3x3 conv to the planes).

use candle_core::{Tensor, D};

use super::layers::Layers;
use super::vae::{ParamSpec, Vae, VaeConfig};
use super::ModelError;

/// Stage widths of ResNet-18.
pub const RESNET18_WIDTHS: [usize; 4] = [64, 128, 256, 512];
/// Basic blocks per stage in ResNet-18.
pub const BLOCKS_PER_STAGE: usize = 2;
/// GroupNorm groups of the authors' encoder (method.md: "GroupNorm, 4 groups").
pub const GROUPS: usize = 4;
/// GroupNorm's epsilon (the usual 1e-5 of PyTorch and Flax).
pub const GN_EPS: f64 = 1e-5;
/// The stem convolution's kernel side (ResNet's 7x7).
pub const STEM_KERNEL: usize = 7;
/// Width of the dense layer after the mean-pool (method.md: "Dense(128)").
pub const EMBED_WIDTH: usize = 128;
/// Hidden widths of the MLPs on both sides of the latent (method.md: "MLP 300-400").
pub const MLP_WIDTHS: [usize; 2] = [300, 400];
/// Width of the decoder's dense layer before the upsampling stages (method.md: "Dense(512)").
pub const DECODER_IN: usize = 512;

/// The parameters of the architecture, in a fixed order.
pub(super) fn specs(cfg: &VaeConfig) -> Vec<ParamSpec> {
    let mut out = Vec::new();
    let planes = cfg.in_channels();
    let widths = &cfg.channels;
    let first = widths[0];
    let cin = trunk_specs(&mut out, "enc", planes, widths);
    dense(&mut out, "enc.embed", cin, EMBED_WIDTH, false);
    dense(&mut out, "enc.mlp0", EMBED_WIDTH, MLP_WIDTHS[0], true);
    dense(&mut out, "enc.mlp1", MLP_WIDTHS[0], MLP_WIDTHS[1], true);
    dense(&mut out, "head", MLP_WIDTHS[1], 2 * cfg.latent, false);
    dense(&mut out, "dec.mlp0", cfg.latent, MLP_WIDTHS[0], true);
    dense(&mut out, "dec.mlp1", MLP_WIDTHS[0], MLP_WIDTHS[1], true);
    dense(&mut out, "dec.fc", MLP_WIDTHS[1], DECODER_IN, true);
    let mut cin = DECODER_IN;
    for (s, &c) in widths.iter().rev().enumerate() {
        for b in 0..BLOCKS_PER_STAGE {
            block(&mut out, &format!("dec.s{s}b{b}"), cin, c, false);
            cin = c;
        }
    }
    conv(&mut out, "dec.half", first, cin, 3, false);
    norm(&mut out, "dec.half.gn", first);
    conv(&mut out, "dec.out", planes, first, 3, true);
    out
}

/// The stem, its GroupNorm and the stages' basic blocks under `prefix`; returns the trunk's
/// output width. The policy's `resnet18` encoder is this trunk too.
pub(super) fn trunk_specs(
    out: &mut Vec<ParamSpec>,
    prefix: &str,
    planes: usize,
    widths: &[usize],
) -> usize {
    let first = widths[0];
    conv(
        out,
        &format!("{prefix}.stem"),
        first,
        planes,
        STEM_KERNEL,
        false,
    );
    norm(out, &format!("{prefix}.stem.gn"), first);
    let mut cin = first;
    for (s, &c) in widths.iter().enumerate() {
        for b in 0..BLOCKS_PER_STAGE {
            let strided = s > 0 && b == 0;
            block(out, &format!("{prefix}.s{s}b{b}"), cin, c, strided);
            cin = c;
        }
    }
    cin
}

/// A convolution's kernel `[c_out, c_in, k, k]` (He initialisation: a ReLU follows, or a
/// GroupNorm that a ReLU follows), with a bias only where no GroupNorm follows.
pub(super) fn conv(
    out: &mut Vec<ParamSpec>,
    name: &str,
    cout: usize,
    cin: usize,
    k: usize,
    bias: bool,
) {
    out.push(ParamSpec::normal(
        format!("{name}.w"),
        vec![cout, cin, k, k],
        (2.0 / (cin * k * k) as f32).sqrt(),
    ));
    if bias {
        out.push(ParamSpec::zeros(format!("{name}.b"), vec![cout]));
    }
}

/// GroupNorm's scale (ones) and shift (zeros).
fn norm(out: &mut Vec<ParamSpec>, name: &str, c: usize) {
    out.push(ParamSpec::ones(format!("{name}.g"), vec![c]));
    out.push(ParamSpec::zeros(format!("{name}.b"), vec![c]));
}

/// A dense layer `[in, out]` with its bias, initialised like the `small` architecture's.
fn dense(out: &mut Vec<ParamSpec>, name: &str, cin: usize, cout: usize, relu: bool) {
    let gain = if relu { 2.0 } else { 1.0 };
    out.push(ParamSpec::normal(
        format!("{name}.w"),
        vec![cin, cout],
        (gain / cin as f32).sqrt(),
    ));
    out.push(ParamSpec::zeros(format!("{name}.b"), vec![cout]));
}

/// A basic block: two 3x3 conv + GroupNorm, and a 1x1 conv + GroupNorm shortcut when the
/// width or the side changes.
fn block(out: &mut Vec<ParamSpec>, name: &str, cin: usize, c: usize, strided: bool) {
    conv(out, &format!("{name}.c1"), c, cin, 3, false);
    norm(out, &format!("{name}.n1"), c);
    conv(out, &format!("{name}.c2"), c, c, 3, false);
    norm(out, &format!("{name}.n2"), c);
    if cin != c || strided {
        conv(out, &format!("{name}.proj"), c, cin, 1, false);
        norm(out, &format!("{name}.projn"), c);
    }
}

impl Layers<'_> {
    fn group_norm(&self, x: &Tensor, name: &str) -> Result<Tensor, ModelError> {
        let (b, c, h, w) = x.dims4()?;
        let xg = x.reshape((b, GROUPS, (c / GROUPS) * h * w))?;
        let centred = xg.broadcast_sub(&xg.mean_keepdim(2)?)?;
        let var = centred.sqr()?.mean_keepdim(2)?;
        let xn = centred
            .broadcast_div(&(var + GN_EPS)?.sqrt()?)?
            .reshape((b, c, h, w))?;
        let g = self.p(&format!("{name}.g"))?.reshape((1, c, 1, 1))?;
        let s = self.p(&format!("{name}.b"))?.reshape((1, c, 1, 1))?;
        Ok(xn.broadcast_mul(&g)?.broadcast_add(&s)?)
    }

    fn block(&self, x: &Tensor, name: &str, stride: usize) -> Result<Tensor, ModelError> {
        let h = self
            .group_norm(
                &self.conv2d(x, &format!("{name}.c1"), stride, false)?,
                &format!("{name}.n1"),
            )?
            .relu()?;
        let h = self.group_norm(
            &self.conv2d(&h, &format!("{name}.c2"), 1, false)?,
            &format!("{name}.n2"),
        )?;
        let shortcut = if self.has(&format!("{name}.proj.w")) {
            self.group_norm(
                &self.conv2d(x, &format!("{name}.proj"), stride, false)?,
                &format!("{name}.projn"),
            )?
        } else {
            x.clone()
        };
        Ok((h + shortcut)?.relu()?)
    }

    /// The trunk of [`trunk_specs`] on NCHW `x`: stem, max-pool, `stages` stages; NCHW out,
    /// `2^(stages + 1)` times smaller.
    pub(super) fn trunk(
        &self,
        x: &Tensor,
        prefix: &str,
        stages: usize,
    ) -> Result<Tensor, ModelError> {
        let h = self
            .group_norm(
                &self.conv2d(x, &format!("{prefix}.stem"), 2, false)?,
                &format!("{prefix}.stem.gn"),
            )?
            .relu()?;
        let mut h = max_pool_3x3_stride_2(&h)?;
        for s in 0..stages {
            for b in 0..BLOCKS_PER_STAGE {
                let stride = if s > 0 && b == 0 { 2 } else { 1 };
                h = self.block(&h, &format!("{prefix}.s{s}b{b}"), stride)?;
            }
        }
        Ok(h)
    }
}

impl Vae {
    /// `(mu, log_std)` before the clip, of NHWC inputs.
    pub(super) fn resnet_encode(&self, x: &Tensor) -> Result<Tensor, ModelError> {
        let l = Layers(&self.params);
        let x = x.permute((0, 3, 1, 2))?.contiguous()?;
        let h = l.trunk(&x, "enc", self.config.channels.len())?;
        let pooled = h.flatten_from(2)?.mean(D::Minus1)?;
        let e = l.dense(&pooled, "enc.embed")?;
        let e = l.dense(&e, "enc.mlp0")?.relu()?;
        let e = l.dense(&e, "enc.mlp1")?.relu()?;
        l.dense(&e, "head")
    }

    /// NHWC reconstructions of latents `[B, latent]`.
    pub(super) fn resnet_decode(&self, z: &Tensor) -> Result<Tensor, ModelError> {
        let (ih, iw) = self.config.input_size();
        let f = self.config.downsampling();
        let (bh, bw) = (ih / f, iw / f);
        let l = Layers(&self.params);
        let b = z.dim(0)?;
        let h = l.dense(z, "dec.mlp0")?.relu()?;
        let h = l.dense(&h, "dec.mlp1")?.relu()?;
        let h = l.dense(&h, "dec.fc")?.relu()?;
        let mut h = h
            .reshape((b, DECODER_IN, 1, 1))?
            .upsample_nearest2d(bh, bw)?;
        let stages = self.config.channels.len();
        for s in 0..stages {
            if s > 0 {
                let (_, _, hh, ww) = h.dims4()?;
                h = h.upsample_nearest2d(2 * hh, 2 * ww)?;
            }
            for b in 0..BLOCKS_PER_STAGE {
                h = l.block(&h, &format!("dec.s{s}b{b}"), 1)?;
            }
        }
        let h = h.upsample_nearest2d(ih / 2, iw / 2)?;
        let h = l
            .group_norm(&l.conv2d(&h, "dec.half", 1, false)?, "dec.half.gn")?
            .relu()?;
        let h = h.upsample_nearest2d(ih, iw)?;
        let y = l.conv2d(&h, "dec.out", 1, true)?;
        Ok(y.permute((0, 2, 3, 1))?.contiguous()?)
    }
}

/// ResNet's 3x3 stride-2 max-pool with padding 1 on even sides, as the maximum of the nine
/// window offsets each sampled every other pixel: candle 0.11 differentiates its own max-pool
/// only when the window equals the stride. Zero padding equals -inf padding here: the input is
/// a ReLU's output.
fn max_pool_3x3_stride_2(x: &Tensor) -> Result<Tensor, ModelError> {
    let (b, c, h, w) = x.dims4()?;
    let padded = x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        for dx in 0..3 {
            let window = padded
                .narrow(2, dy, h)?
                .narrow(3, dx, w)?
                .reshape((b, c, h / 2, 2, w / 2, 2))?
                .narrow(3, 0, 1)?
                .narrow(5, 0, 1)?
                .reshape((b, c, h / 2, w / 2))?;
            out = Some(match out {
                None => window,
                Some(m) => m.maximum(&window)?,
            });
        }
    }
    out.ok_or_else(|| ModelError::Config("empty pooling window".into()))
}

/// Forward (encoder, decoder) FLOPs of one sample (multiply-adds count 2; normalisation,
/// pooling and activations left out, as for the `small` architecture).
pub(super) fn flops(cfg: &VaeConfig) -> (u64, u64) {
    let (h0, w0) = cfg.input_size();
    let conv = |h: usize, w: usize, cin: usize, cout: usize, k: usize| {
        2 * (h * w * cin * cout * k * k) as u64
    };
    let widths = &cfg.channels;
    let first = widths[0];
    let (mut enc, (mut h, mut w)) = trunk_flops(h0, w0, cfg.in_channels(), widths);
    let cin = *widths.last().unwrap_or(&first);
    let dense = |i: usize, o: usize| 2 * (i * o) as u64;
    enc += dense(cin, EMBED_WIDTH)
        + dense(EMBED_WIDTH, MLP_WIDTHS[0])
        + dense(MLP_WIDTHS[0], MLP_WIDTHS[1])
        + dense(MLP_WIDTHS[1], 2 * cfg.latent);
    let mut dec = dense(cfg.latent, MLP_WIDTHS[0])
        + dense(MLP_WIDTHS[0], MLP_WIDTHS[1])
        + dense(MLP_WIDTHS[1], DECODER_IN);
    let mut cin = DECODER_IN;
    for (s, &c) in widths.iter().rev().enumerate() {
        if s > 0 {
            (h, w) = (2 * h, 2 * w);
        }
        for _ in 0..BLOCKS_PER_STAGE {
            dec += conv(h, w, cin, c, 3) + conv(h, w, c, c, 3);
            if cin != c {
                dec += conv(h, w, cin, c, 1);
            }
            cin = c;
        }
    }
    dec += conv(h0 / 2, w0 / 2, cin, first, 3) + conv(h0, w0, first, cfg.in_channels(), 3);
    (enc, dec)
}

/// Forward FLOPs of [`trunk_specs`]'s trunk on an `h x w` input of `planes`, and the side
/// (height, width) it ends at.
pub(super) fn trunk_flops(
    h0: usize,
    w0: usize,
    planes: usize,
    widths: &[usize],
) -> (u64, (usize, usize)) {
    let conv = |h: usize, w: usize, cin: usize, cout: usize, k: usize| {
        2 * (h * w * cin * cout * k * k) as u64
    };
    let first = widths[0];
    let (mut h, mut w) = (h0 / 2, w0 / 2);
    let mut f = conv(h, w, planes, first, STEM_KERNEL);
    (h, w) = (h / 2, w / 2);
    let mut cin = first;
    for (s, &c) in widths.iter().enumerate() {
        for b in 0..BLOCKS_PER_STAGE {
            if s > 0 && b == 0 {
                (h, w) = (h / 2, w / 2);
            }
            f += conv(h, w, cin, c, 3) + conv(h, w, c, c, 3);
            if cin != c || (s > 0 && b == 0) {
                f += conv(h, w, cin, c, 1);
            }
            cin = c;
        }
    }
    (f, (h, w))
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use super::*;
    use crate::model::adam::{Adam, AdamConfig};
    use crate::model::rng;
    use crate::model::trainer::Trainer;
    use crate::model::vae::{Arch, VaeInput, DEFAULT_BETA, LOG_STD_RANGE};

    fn small_resnet(side: usize) -> VaeConfig {
        VaeConfig {
            arch: Arch::Resnet18,
            input: VaeInput::Flow,
            flow_height: side,
            flow_width: side,
            pool: 1,
            input_scale: 1.0,
            latent: 8,
            channels: vec![8, 8, 16, 16],
            log_std_min: LOG_STD_RANGE.0,
            log_std_max: LOG_STD_RANGE.1,
            beta: DEFAULT_BETA,
        }
    }

    #[test]
    fn shapes_follow_the_resnet18_layout() {
        let vae = Vae::new(small_resnet(64), 0).expect("vae");
        let x = Tensor::zeros((2, 64, 64, 2), DType::F32, &Device::Cpu).expect("x");
        let (mu, log_std) = vae.encode(&x).expect("encode");
        assert_eq!(mu.dims(), &[2, 8]);
        assert_eq!(log_std.dims(), &[2, 8]);
        assert_eq!(vae.decode(&mu).expect("decode").dims(), &[2, 64, 64, 2]);
        // Two blocks per stage on each side, projections where the width changes.
        for name in [
            "enc.s3b1.c2.w",
            "enc.s2b0.proj.w",
            "dec.s3b1.n2.g",
            "dec.out.b",
        ] {
            assert!(vae.params.contains_key(name), "{name}");
        }
        assert!(!vae.params.contains_key("enc.s0b0.proj.w"));
        // Inputs must be divisible by 32 and widths by the GroupNorm groups.
        let err = Vae::new(small_resnet(48), 0).err().expect("48");
        assert!(err.to_string().contains("divisible by 32"), "{err}");
        let err = Vae::new(
            VaeConfig {
                channels: vec![6, 8, 16, 16],
                ..small_resnet(64)
            },
            0,
        )
        .err()
        .expect("6");
        assert!(err.to_string().contains("GroupNorm"), "{err}");
    }

    #[test]
    fn the_max_pool_takes_each_windows_maximum() {
        // 4x4 input, values 0..16: windows centred on even pixels, padding 1.
        let x = Tensor::arange(0f32, 16.0, &Device::Cpu)
            .and_then(|t| t.reshape((1, 1, 4, 4)))
            .expect("x");
        let y = max_pool_3x3_stride_2(&x).expect("pool");
        let v = y.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
        // Window rows/cols {-1,0,1} and {1,2,3}: maxima at (1,1)=5, (1,3)=7, (3,1)=13, (3,3)=15.
        assert_eq!(v, vec![5.0, 7.0, 13.0, 15.0]);
    }

    #[test]
    fn the_papers_widths_count_resnet18_flops() {
        // ResNet-18's encoder on 224x224 RGB is the well-known 1.8 G multiply-adds (3.6 GFLOP);
        // the stages and the stem dominate, so our count (no classifier) lands just under it.
        let cfg = VaeConfig {
            input: VaeInput::ImageAction {
                camera: None,
                action_dim: 0,
                action_mean: vec![],
                action_std: vec![],
            },
            flow_height: 224,
            flow_width: 224,
            channels: RESNET18_WIDTHS.to_vec(),
            latent: 128,
            ..small_resnet(224)
        };
        let enc = cfg.encode_flops() as f64 / 1e9;
        assert!((3.55..3.7).contains(&enc), "{enc} GFLOP");
    }

    #[test]
    fn training_steps_lower_the_loss() {
        let cfg = small_resnet(32);
        let vae = Vae::new(cfg, 3).expect("vae");
        let sizes: Vec<usize> = vae.params.values().map(|v| v.elem_count()).collect();
        let adam = Adam::new(
            AdamConfig {
                lr: 3e-3,
                warmup_steps: 1,
                total_steps: 40,
                ..AdamConfig::default()
            },
            &sizes,
        );
        let mut trainer = Trainer::new(vae, adam).expect("trainer");
        // A smooth field: a gradient in x plus a constant in y, per sample.
        let b = 4;
        let mut x = Vec::new();
        for i in 0..b {
            for _y in 0..32 {
                for xx in 0..32 {
                    x.extend([xx as f32 / 16.0 - 1.0, i as f32 * 0.5 - 0.75]);
                }
            }
        }
        let x = Tensor::from_vec(x, (b, 32, 32, 2), &Device::Cpu).expect("x");
        let eps: Vec<f32> = (0..(b * 8) as u64).map(|i| rng::normal(1, 0, i)).collect();
        let eps = Tensor::from_vec(eps, (b, 8), &Device::Cpu).expect("eps");
        let mut first = None;
        let mut last = 0.0;
        for _ in 0..40 {
            let (parts, _) = trainer.step(&x, &eps).expect("step");
            last = parts.mse.to_scalar::<f32>().expect("mse");
            first.get_or_insert(last);
        }
        let first = first.expect("a step");
        assert!(last < 0.5 * first, "mse {first} -> {last}");
    }
}
