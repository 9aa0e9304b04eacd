//! 3x3 convolution over NHWC tensors as a candle custom op with its own backward pass.
//!
//! candle 0.11's CPU `conv2d` backward goes through `conv_transpose2d` and a second
//! convolution, which made the VAE train at ~9 samples/s. Here a convolution is
//! im2col + one GEMM per tile of output pixels (the `gemm` crate, candle's own matmul engine),
//! and the backward pass is two GEMMs: `dW = colsᵀ · g` and `dcols = g · Wᵀ` scattered back
//! by col2im. Bias, ReLU and the decoder's nearest 2x upsampling are fused into the same op
//! (the upsampled input is never materialised: im2col reads the low-resolution pixel).
//!
//! Layouts: input `[B, H, W, C]`, weight `[3, 3, C, Cout]` (HWIO, as Flax stores it, so the
//! im2col row of one output pixel is `(ky, kx, c)` with `c` fastest), bias `[Cout]`, output
//! `[B, Ho, Wo, Cout]`. Padding is 1 on every side.
//!
//! Determinism: the weight gradient is accumulated per fixed chunk of samples and the chunks
//! are summed in order, so the result does not depend on the number of threads.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Rows (output pixels) per im2col block: bounds the per-thread buffer (512 x 9C floats) while
/// keeping each GEMM large enough to run at full speed (measured against 256 and 1024).
const TILE_PIXELS: usize = 512;
/// Output channels up to which the op runs as direct loops instead of GEMM: a GEMM two
/// columns wide runs far below peak, and its im2col buffer (9C values per pixel) costs more
/// traffic than the arithmetic (the decoder's last layer: 2 channels at full resolution).
const DIRECT_MAX_COUT: usize = 4;
/// Input channels up to which the op runs as direct loops vectorised over the output
/// channels: with 9C = 18 the GEMM's inner dimension is too short to amortise its packing
/// (the encoder's first layer, reading the two flow channels, ran at 9 GFLOP/s as a GEMM).
const DIRECT_MAX_CIN: usize = 4;
/// Lanes of the direct loops' dot products: one AVX2 register of f32.
const LANES: usize = 8;
/// Samples whose weight gradients one task accumulates before the ordered reduction; fixed so
/// the sum's order, hence its rounding, is the same for any thread count.
const GRAD_CHUNK: usize = 8;

/// A fused `relu?(conv3x3(upsample2x?(x), w) + b)` with stride 1 or 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv3x3 {
    /// 1 or 2.
    pub stride: usize,
    /// Nearest-neighbour 2x upsampling of the input before the convolution.
    pub upsample: bool,
    /// ReLU after the bias.
    pub relu: bool,
}

/// Geometry of one application.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    batch: usize,
    /// Input as stored.
    h: usize,
    w: usize,
    c: usize,
    /// Input as convolved (after upsampling).
    hi: usize,
    wi: usize,
    ho: usize,
    wo: usize,
    cout: usize,
    stride: usize,
    up_shift: u32,
}

impl Geometry {
    fn k(&self) -> usize {
        9 * self.c
    }
    fn in_len(&self) -> usize {
        self.h * self.w * self.c
    }
    fn out_pixels(&self) -> usize {
        self.ho * self.wo
    }
}

impl Conv3x3 {
    /// The encoders' step: stride 2 and ReLU, halving each side.
    pub const DOWN: Conv3x3 = Conv3x3 {
        stride: 2,
        upsample: false,
        relu: true,
    };
    /// The decoders' step: nearest 2x upsampling, stride 1 and ReLU, doubling each side.
    pub const UP: Conv3x3 = Conv3x3 {
        stride: 1,
        upsample: true,
        relu: true,
    };

    /// Output height or width for an input side of `n` (before upsampling).
    pub fn out_side(&self, n: usize) -> usize {
        let n = if self.upsample { 2 * n } else { n };
        (n - 1) / self.stride + 1
    }

    fn geometry(&self, x: &[usize], w: &[usize], b: &[usize]) -> candle_core::Result<Geometry> {
        let bad = |what: String| candle_core::Error::Msg(format!("conv3x3: {what}"));
        let [batch, h, wd, c] = *x else {
            return Err(bad(format!("input must be [B, H, W, C], got {x:?}")));
        };
        let [3, 3, wc, cout] = *w else {
            return Err(bad(format!("weight must be [3, 3, C, Cout], got {w:?}")));
        };
        if wc != c || b != [cout] {
            return Err(bad(format!(
                "input {x:?}, weight {w:?} and bias {b:?} disagree"
            )));
        }
        if !(self.stride == 1 || self.stride == 2) || h == 0 || wd == 0 {
            return Err(bad(format!("stride {} on {x:?}", self.stride)));
        }
        let up = u32::from(self.upsample);
        let (hi, wi) = (h << up, wd << up);
        Ok(Geometry {
            batch,
            h,
            w: wd,
            c,
            hi,
            wi,
            ho: (hi - 1) / self.stride + 1,
            wo: (wi - 1) / self.stride + 1,
            cout,
            stride: self.stride,
            up_shift: up,
        })
    }

    /// Applies the op (with autograd) to contiguous copies of its arguments.
    pub fn apply(&self, x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        x.contiguous()?
            .apply_op3(&w.contiguous()?, &b.contiguous()?, *self)
    }
}

/// The contiguous f32 values of a CPU storage.
fn values<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let all = s.as_slice::<f32>()?;
    let (a, b) = l.contiguous_offsets().ok_or_else(|| {
        candle_core::Error::Msg("conv3x3: arguments must be contiguous".to_string())
    })?;
    Ok(&all[a..b])
}

/// Runs `f` on the contiguous f32 values of a CPU tensor.
fn with_values<R>(
    t: &Tensor,
    f: impl FnOnce(&[f32]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(s) => f(values(s, layout)?),
        _ => Err(candle_core::Error::Msg(
            "conv3x3: the fused convolution runs on the CPU; use the resnet18 architecture on accelerators"
                .to_string(),
        )),
    }
}

/// Row-major `dst (m x n) (+)= a (m x k) · b (k x n)`; `a_t` / `b_t` say the operand is stored
/// transposed (`k x m` / `n x k`).
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
) {
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    let (a_cs, a_rs) = if a_t {
        (m as isize, 1)
    } else {
        (1, k as isize)
    };
    let (b_cs, b_rs) = if b_t {
        (k as isize, 1)
    } else {
        (1, n as isize)
    };
    // SAFETY: the asserts above bound every index the strides reach: element (i, j) of an
    // r x c operand is read at i * rs + j * cs < r * c.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Source pixel of output `(oy, ox)` and tap `(ky, kx)`, in stored input coordinates.
#[inline]
fn source(g: &Geometry, oy: usize, ox: usize, ky: usize, kx: usize) -> Option<(usize, usize)> {
    let iy = (oy * g.stride + ky).checked_sub(1)?;
    let ix = (ox * g.stride + kx).checked_sub(1)?;
    (iy < g.hi && ix < g.wi).then_some((iy >> g.up_shift, ix >> g.up_shift))
}

/// im2col of `n` output rows starting at row `r0` of a run of samples (row `r` is pixel
/// `r % P` of sample `r / P`, `x` holding those samples' inputs) into `cols` (`n x 9C`).
fn im2col(g: &Geometry, x: &[f32], r0: usize, n: usize, cols: &mut [f32]) {
    let (c, pixels) = (g.c, g.out_pixels());
    for (i, row) in cols.chunks_exact_mut(g.k()).take(n).enumerate() {
        let (s, p) = ((r0 + i) / pixels, (r0 + i) % pixels);
        let xs = &x[s * g.in_len()..][..g.in_len()];
        let (oy, ox) = (p / g.wo, p % g.wo);
        for ky in 0..3 {
            for kx in 0..3 {
                let dst = &mut row[(ky * 3 + kx) * c..][..c];
                match source(g, oy, ox, ky, kx) {
                    Some((y, xx)) => dst.copy_from_slice(&xs[(y * g.w + xx) * c..][..c]),
                    None => dst.fill(0.0),
                }
            }
        }
    }
}

/// Adds `cols` (`n x 9C`, rows from `r0` as in [`im2col`]) back into the input gradient `dx`
/// of the same run of samples.
fn col2im(g: &Geometry, cols: &[f32], r0: usize, n: usize, dx: &mut [f32]) {
    let (c, pixels, in_len) = (g.c, g.out_pixels(), g.in_len());
    for (i, row) in cols.chunks_exact(g.k()).take(n).enumerate() {
        let (s, p) = ((r0 + i) / pixels, (r0 + i) % pixels);
        let (oy, ox) = (p / g.wo, p % g.wo);
        for ky in 0..3 {
            for kx in 0..3 {
                if let Some((y, xx)) = source(g, oy, ox, ky, kx) {
                    let src = &row[(ky * 3 + kx) * c..][..c];
                    let at = s * in_len + (y * g.w + xx) * c;
                    for (d, v) in dx[at..at + c].iter_mut().zip(src) {
                        *d += v;
                    }
                }
            }
        }
    }
}

/// How the batch is cut for the GEMMs: `chunk` samples per parallel task, and within a task
/// GEMM blocks of about [`TILE_PIXELS`] rows: several whole samples when a sample has fewer
/// output pixels (the encoder's last layers have 16 to 64), a tile of one sample otherwise.
/// A function of the geometry alone, so the gradient's summation order is too.
struct Blocking {
    chunk: usize,
    samples_per_block: usize,
}

impl Blocking {
    fn of(g: &Geometry) -> Self {
        let samples_per_block = (TILE_PIXELS / g.out_pixels()).max(1);
        Blocking {
            chunk: GRAD_CHUNK.div_ceil(samples_per_block) * samples_per_block,
            samples_per_block,
        }
    }

    /// `(first row, rows)` of the GEMM blocks of a run of `samples` samples.
    fn blocks(&self, g: &Geometry, samples: usize) -> Vec<(usize, usize)> {
        let pixels = g.out_pixels();
        if self.samples_per_block > 1 {
            (0..samples)
                .step_by(self.samples_per_block)
                .map(|s| (s * pixels, self.samples_per_block.min(samples - s) * pixels))
                .collect()
        } else {
            (0..samples)
                .flat_map(|s| {
                    (0..pixels)
                        .step_by(TILE_PIXELS)
                        .map(move |p| (s * pixels + p, TILE_PIXELS.min(pixels - p)))
                })
                .collect()
        }
    }

    /// Rows of the largest block.
    fn max_rows(&self, g: &Geometry) -> usize {
        (self.samples_per_block * g.out_pixels()).min(TILE_PIXELS.max(g.out_pixels()))
    }
}

fn forward(g: &Geometry, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
    let out_len = g.out_pixels() * g.cout;
    let mut out = vec![0.0f32; g.batch * out_len];
    if g.cout <= DIRECT_MAX_COUT {
        let wt = per_output_channel(g, w);
        out.par_chunks_mut(out_len)
            .zip(x.par_chunks(g.in_len()))
            .for_each(|(out, x)| direct::forward(g, x, &wt, b, relu, out));
        return out;
    }
    if g.c <= DIRECT_MAX_CIN {
        out.par_chunks_mut(out_len)
            .zip(x.par_chunks(g.in_len()))
            .for_each(|(out, x)| direct::forward_narrow(g, x, w, b, relu, out));
        return out;
    }
    let blocking = Blocking::of(g);
    out.par_chunks_mut(blocking.chunk * out_len)
        .zip(x.par_chunks(blocking.chunk * g.in_len()))
        .for_each(|(out, x)| {
            let samples = x.len() / g.in_len();
            let mut cols = vec![0.0f32; blocking.max_rows(g) * g.k()];
            for (r0, n) in blocking.blocks(g, samples) {
                im2col(g, x, r0, n, &mut cols);
                let dst = &mut out[r0 * g.cout..(r0 + n) * g.cout];
                for row in dst.chunks_exact_mut(g.cout) {
                    row.copy_from_slice(b);
                }
                matmul(n, g.cout, g.k(), dst, true, &cols, false, w, false);
                if relu {
                    for v in dst.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
            }
        });
    out
}

/// Gradients `(dx, dw, db)` from the output gradient `grad` (already masked by the ReLU).
fn backward(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    grad: &[f32],
    input_grad: bool,
) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
    let out_len = g.out_pixels() * g.cout;
    let k = g.k();
    let direct = g.cout <= DIRECT_MAX_COUT;
    let narrow = !direct && g.c <= DIRECT_MAX_CIN;
    let blocking = Blocking::of(g);
    let chunk = if direct || narrow {
        GRAD_CHUNK
    } else {
        blocking.chunk
    };
    let chunks = g.batch.div_ceil(chunk);
    let mut dx = if input_grad {
        vec![0.0f32; g.batch * g.in_len()]
    } else {
        Vec::new()
    };
    let mut dx_parts: Vec<&mut [f32]> = if input_grad {
        dx.chunks_mut(chunk * g.in_len()).collect()
    } else {
        (0..chunks).map(|_| <&mut [f32]>::default()).collect()
    };
    let wt = direct.then(|| per_output_channel(g, w));
    let partial: Vec<(Vec<f32>, Vec<f32>)> = dx_parts
        .par_iter_mut()
        .enumerate()
        .map(|(ci, dx)| {
            let mut dw = vec![0.0f32; k * g.cout];
            let mut db = vec![0.0f32; g.cout];
            let first = ci * chunk;
            let samples = chunk.min(g.batch - first);
            let xs = &x[first * g.in_len()..(first + samples) * g.in_len()];
            let gs = &grad[first * out_len..(first + samples) * out_len];
            for row in gs.chunks_exact(g.cout) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
            if let Some(wt) = &wt {
                // dW accumulates per output channel ([co][tap][c]), transposed back below.
                let mut dwt = vec![0.0f32; k * g.cout];
                for s in 0..samples {
                    let dxs = input_grad.then(|| &mut dx[s * g.in_len()..(s + 1) * g.in_len()]);
                    direct::backward(
                        g,
                        &xs[s * g.in_len()..][..g.in_len()],
                        wt,
                        &gs[s * out_len..][..out_len],
                        &mut dwt,
                        dxs,
                    );
                }
                for co in 0..g.cout {
                    for kk in 0..k {
                        dw[kk * g.cout + co] = dwt[co * k + kk];
                    }
                }
                return (dw, db);
            }
            if narrow {
                for s in 0..samples {
                    let dxs = input_grad.then(|| &mut dx[s * g.in_len()..(s + 1) * g.in_len()]);
                    direct::backward_narrow(
                        g,
                        &xs[s * g.in_len()..][..g.in_len()],
                        w,
                        &gs[s * out_len..][..out_len],
                        &mut dw,
                        dxs,
                    );
                }
                return (dw, db);
            }
            let rows = blocking.max_rows(g);
            let mut cols = vec![0.0f32; rows * k];
            let mut dcols = vec![0.0f32; if input_grad { rows * k } else { 0 }];
            for (r0, n) in blocking.blocks(g, samples) {
                let gt = &gs[r0 * g.cout..(r0 + n) * g.cout];
                im2col(g, xs, r0, n, &mut cols);
                // dW (9C x Cout) += colsᵀ (9C x n) · g (n x Cout)
                matmul(k, g.cout, n, &mut dw, true, &cols, true, gt, false);
                if input_grad {
                    // dcols (n x 9C) = g (n x Cout) · Wᵀ (Cout x 9C)
                    matmul(n, k, g.cout, &mut dcols, false, gt, false, w, true);
                    col2im(g, &dcols, r0, n, dx);
                }
            }
            (dw, db)
        })
        .collect();
    let mut dw = vec![0.0f32; k * g.cout];
    let mut db = vec![0.0f32; g.cout];
    for (pw, pb) in &partial {
        for (d, v) in dw.iter_mut().zip(pw) {
            *d += v;
        }
        for (d, v) in db.iter_mut().zip(pb) {
            *d += v;
        }
    }
    (input_grad.then_some(dx), dw, db)
}

/// The weights regrouped per output channel, `[co][tap][c]`, so the direct loops read each
/// tap's input channels contiguously.
fn per_output_channel(g: &Geometry, w: &[f32]) -> Vec<f32> {
    let k = g.k();
    let mut wt = vec![0.0f32; k * g.cout];
    for kk in 0..k {
        for co in 0..g.cout {
            wt[co * k + kk] = w[kk * g.cout + co];
        }
    }
    wt
}

/// The convolution as direct loops over pixels and taps, for few output channels. Each loop
/// is compiled twice (baseline x86-64 and AVX2 + FMA, picked at run time).
mod direct {
    use super::{source, Geometry, LANES};

    #[inline(always)]
    fn dot(a: &[f32], b: &[f32]) -> f32 {
        // LANES independent sums, so the compiler vectorises without reassociating.
        let mut acc = [0.0f32; LANES];
        let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for l in 0..LANES {
                acc[l] = x[l].mul_add(y[l], acc[l]);
            }
        }
        let mut s: f32 = acc.iter().sum();
        for (x, y) in ra.iter().zip(rb) {
            s = x.mul_add(*y, s);
        }
        s
    }

    #[inline(always)]
    fn axpy(dst: &mut [f32], a: f32, x: &[f32]) {
        for (d, v) in dst.iter_mut().zip(x) {
            *d = a.mul_add(*v, *d);
        }
    }

    #[inline(always)]
    fn forward_portable(
        g: &Geometry,
        x: &[f32],
        wt: &[f32],
        b: &[f32],
        relu: bool,
        out: &mut [f32],
    ) {
        let (c, k) = (g.c, g.k());
        for p in 0..g.out_pixels() {
            let (oy, ox) = (p / g.wo, p % g.wo);
            for co in 0..g.cout {
                let mut acc = b[co];
                for tap in 0..9 {
                    if let Some((y, xx)) = source(g, oy, ox, tap / 3, tap % 3) {
                        acc += dot(&x[(y * g.w + xx) * c..][..c], &wt[co * k + tap * c..][..c]);
                    }
                }
                out[p * g.cout + co] = if relu { acc.max(0.0) } else { acc };
            }
        }
    }

    #[inline(always)]
    fn backward_portable(
        g: &Geometry,
        x: &[f32],
        wt: &[f32],
        grad: &[f32],
        dwt: &mut [f32],
        mut dx: Option<&mut [f32]>,
    ) {
        let (c, k) = (g.c, g.k());
        for p in 0..g.out_pixels() {
            let (oy, ox) = (p / g.wo, p % g.wo);
            for tap in 0..9 {
                let Some((y, xx)) = source(g, oy, ox, tap / 3, tap % 3) else {
                    continue;
                };
                let src = (y * g.w + xx) * c;
                for co in 0..g.cout {
                    let gv = grad[p * g.cout + co];
                    if gv == 0.0 {
                        continue;
                    }
                    axpy(&mut dwt[co * k + tap * c..][..c], gv, &x[src..src + c]);
                    if let Some(dx) = dx.as_deref_mut() {
                        axpy(&mut dx[src..src + c], gv, &wt[co * k + tap * c..][..c]);
                    }
                }
            }
        }
    }

    /// Few input channels: per pixel and tap, one axpy over the output channels per input
    /// channel, with the HWIO weights as they are.
    #[inline(always)]
    fn forward_narrow_portable(
        g: &Geometry,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        relu: bool,
        out: &mut [f32],
    ) {
        let (c, cout) = (g.c, g.cout);
        for p in 0..g.out_pixels() {
            let (oy, ox) = (p / g.wo, p % g.wo);
            let dst = &mut out[p * cout..][..cout];
            dst.copy_from_slice(b);
            for tap in 0..9 {
                if let Some((y, xx)) = source(g, oy, ox, tap / 3, tap % 3) {
                    let src = (y * g.w + xx) * c;
                    for ci in 0..c {
                        axpy(dst, x[src + ci], &w[(tap * c + ci) * cout..][..cout]);
                    }
                }
            }
            if relu {
                for v in dst.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }

    #[inline(always)]
    fn backward_narrow_portable(
        g: &Geometry,
        x: &[f32],
        w: &[f32],
        grad: &[f32],
        dw: &mut [f32],
        mut dx: Option<&mut [f32]>,
    ) {
        let (c, cout) = (g.c, g.cout);
        for p in 0..g.out_pixels() {
            let (oy, ox) = (p / g.wo, p % g.wo);
            let gp = &grad[p * cout..][..cout];
            for tap in 0..9 {
                let Some((y, xx)) = source(g, oy, ox, tap / 3, tap % 3) else {
                    continue;
                };
                let src = (y * g.w + xx) * c;
                for ci in 0..c {
                    let row = (tap * c + ci) * cout;
                    axpy(&mut dw[row..row + cout], x[src + ci], gp);
                    if let Some(dx) = dx.as_deref_mut() {
                        dx[src + ci] += dot(&w[row..row + cout], gp);
                    }
                }
            }
        }
    }

    fn has_avx2() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// Defines `$name`, which runs `$portable` compiled for AVX2 + FMA (as `$avx`) when the
    /// CPU has them; the shipped build targets baseline x86-64, where loops get only SSE2.
    macro_rules! dispatch {
        ($(#[$doc:meta])* $name:ident, $avx:ident => $portable:ident ($($arg:ident: $ty:ty),*)) => {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn $avx($($arg: $ty),*) {
                $portable($($arg),*)
            }

            $(#[$doc])*
            pub(super) fn $name($($arg: $ty),*) {
                #[cfg(target_arch = "x86_64")]
                if has_avx2() {
                    // SAFETY: the CPU supports the features the function was compiled for.
                    return unsafe { $avx($($arg),*) };
                }
                $portable($($arg),*)
            }
        };
    }

    dispatch!(
        /// One sample's output (`out`: pixels x cout) from its input and `[co][tap][c]` weights.
        forward, forward_avx2 => forward_portable(
            g: &Geometry, x: &[f32], wt: &[f32], b: &[f32], relu: bool, out: &mut [f32]
        )
    );
    dispatch!(
        /// Adds one sample's weight gradient (`[co][tap][c]`) and, when asked, adds its input
        /// gradient into `dx` (zeroed by the caller).
        backward, backward_avx2 => backward_portable(
            g: &Geometry, x: &[f32], wt: &[f32], grad: &[f32], dwt: &mut [f32],
            dx: Option<&mut [f32]>
        )
    );
    dispatch!(
        /// One sample's output for few input channels (HWIO weights).
        forward_narrow, forward_narrow_avx2 => forward_narrow_portable(
            g: &Geometry, x: &[f32], w: &[f32], b: &[f32], relu: bool, out: &mut [f32]
        )
    );
    dispatch!(
        /// Adds one sample's weight gradient (HWIO layout) and, when asked, its input gradient.
        backward_narrow, backward_narrow_avx2 => backward_narrow_portable(
            g: &Geometry, x: &[f32], w: &[f32], grad: &[f32], dw: &mut [f32],
            dx: Option<&mut [f32]>
        )
    );
}

impl CustomOp3 for Conv3x3 {
    fn name(&self) -> &'static str {
        "flowret-conv3x3"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.geometry(lx.dims(), lw.dims(), lb.dims())?;
        let out = forward(
            &g,
            values(sx, lx)?,
            values(sw, lw)?,
            values(sb, lb)?,
            self.relu,
        );
        Ok((
            CpuStorage::F32(out),
            Shape::from((g.batch, g.ho, g.wo, g.cout)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.geometry(x.dims(), w.dims(), b.dims())?;
        // The input of the network's first layer is data: no gradient to compute for it.
        let input_grad = x.track_op();
        let (dx, dw, db) = with_values(x, |xv| {
            with_values(w, |wv| {
                with_values(grad_res, |gv| {
                    if self.relu {
                        with_values(res, |rv| {
                            let masked: Vec<f32> = gv
                                .par_iter()
                                .zip(rv.par_iter())
                                .map(|(gr, r)| if *r > 0.0 { *gr } else { 0.0 })
                                .collect();
                            Ok(backward(&g, xv, wv, &masked, input_grad))
                        })
                    } else {
                        Ok(backward(&g, xv, wv, gv, input_grad))
                    }
                })
            })
        })?;
        let dev = x.device();
        let dx = dx.map(|v| Tensor::from_vec(v, x.dims(), dev)).transpose()?;
        Ok((
            dx,
            Some(Tensor::from_vec(dw, w.dims(), dev)?),
            Some(Tensor::from_vec(db, b.dims(), dev)?),
        ))
    }
}

/// FLOPs (multiply-adds count 2) of one forward application per sample.
pub fn forward_flops(op: &Conv3x3, h: usize, w: usize, c: usize, cout: usize) -> u64 {
    let (ho, wo) = (op.out_side(h), op.out_side(w));
    2 * (ho * wo * 9 * c * cout) as u64
}

/// FLOPs per sample of a stack of `op` layers with output widths `widths` on an
/// `(h, w, c)` input, and the `(h, w, c)` the stack leaves.
pub fn stack_flops(
    op: &Conv3x3,
    (mut h, mut w, mut c): (usize, usize, usize),
    widths: impl IntoIterator<Item = usize>,
) -> (u64, (usize, usize, usize)) {
    let mut f = 0;
    for cout in widths {
        f += forward_flops(op, h, w, c, cout);
        (h, w, c) = (op.out_side(h), op.out_side(w), cout);
    }
    (f, (h, w, c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var, D};

    fn tensor(seed: u64, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| crate::model::rng::normal(seed, 0, i as u64))
            .collect();
        Tensor::from_vec(v, dims, &Device::Cpu).expect("tensor")
    }

    /// The same layer from candle's own (NCHW) ops.
    fn reference(op: &Conv3x3, x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        let mut xc = x.permute((0, 3, 1, 2)).expect("nchw");
        if op.upsample {
            let (h, wd) = (xc.dim(2).expect("h"), xc.dim(3).expect("w"));
            xc = xc.upsample_nearest2d(2 * h, 2 * wd).expect("upsample");
        }
        let wc = w.permute((3, 2, 0, 1)).expect("oihw");
        let y = xc
            .contiguous()
            .expect("c")
            .conv2d(&wc.contiguous().expect("c"), 1, op.stride, 1, 1)
            .expect("conv")
            .broadcast_add(&b.reshape((1, (), 1, 1)).expect("b"))
            .expect("bias");
        let y = if op.relu { y.relu().expect("relu") } else { y };
        y.permute((0, 2, 3, 1)).expect("nhwc")
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .expect("diff")
            .abs()
            .expect("abs")
            .flatten_all()
            .expect("flat")
            .max(D::Minus1)
            .expect("max")
            .to_scalar::<f32>()
            .expect("scalar")
    }

    #[test]
    fn forward_and_gradients_match_candles_own_layers() {
        let ops = [
            Conv3x3 {
                stride: 2,
                upsample: false,
                relu: true,
            },
            Conv3x3 {
                stride: 1,
                upsample: true,
                relu: true,
            },
            Conv3x3 {
                stride: 1,
                upsample: false,
                relu: false,
            },
            Conv3x3 {
                stride: 2,
                upsample: false,
                relu: false,
            },
        ];
        // The GEMM path (6 -> 5 channels), the direct path for few outputs (11 -> 2: a partial
        // lane block) and for few inputs (2 -> 9).
        for (i, (op, (cin, cout))) in ops
            .iter()
            .flat_map(|op| [(op, (6usize, 5usize)), (op, (11, 2)), (op, (2, 9))])
            .enumerate()
        {
            // 11 samples: more than one gradient chunk, the last one partial; an odd side.
            // (Odd sides at stride 2 break candle's own conv2d backward, the reference.)
            let (h, w) = if op.stride == 2 { (10, 6) } else { (5, 6) };
            let x = Var::from_tensor(&tensor(1 + i as u64, &[11, h, w, cin])).expect("x");
            let wt =
                Var::from_tensor(&(tensor(50 + i as u64, &[3, 3, cin, cout]) * 0.3).expect("w"))
                    .expect("w");
            let b = Var::from_tensor(&tensor(90 + i as u64, &[cout])).expect("b");
            let probe = tensor(7, &[11, op.out_side(h), op.out_side(w), cout]);
            let ours = op.apply(&x, &wt, &b).expect("ours");
            let theirs = reference(op, &x, &wt, &b);
            assert_eq!(ours.dims(), theirs.dims(), "{op:?}");
            assert!(max_diff(&ours, &theirs) < 1e-4, "{op:?} forward");
            let g1 = (ours * &probe)
                .expect("p")
                .sum_all()
                .expect("s")
                .backward()
                .expect("bw");
            let g2 = (theirs * &probe)
                .expect("p")
                .sum_all()
                .expect("s")
                .backward()
                .expect("bw");
            for (name, v) in [("x", &x), ("w", &wt), ("b", &b)] {
                let (a, c) = (g1.get(v).expect("ours"), g2.get(v).expect("theirs"));
                let d = max_diff(a, c);
                assert!(d < 1e-3, "{op:?} d{name} differs by {d}");
            }
        }
    }

    #[test]
    fn gradients_do_not_depend_on_the_thread_count() {
        let op = Conv3x3 {
            stride: 2,
            upsample: false,
            relu: true,
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let x = tensor(3, &[19, 16, 16, 4]);
                let w = Var::from_tensor(&tensor(4, &[3, 3, 4, 8])).expect("w");
                let b = Var::from_tensor(&tensor(5, &[8])).expect("b");
                let y = op.apply(&x, &w, &b).expect("y");
                let g = y
                    .sqr()
                    .expect("sq")
                    .sum_all()
                    .expect("s")
                    .backward()
                    .expect("bw");
                g.get(&w)
                    .expect("dw")
                    .flatten_all()
                    .expect("f")
                    .to_dtype(DType::F32)
                    .expect("f32")
                    .to_vec1::<f32>()
                    .expect("v")
            })
        };
        assert_eq!(run(1), run(3));
    }
}
