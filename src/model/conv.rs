//! 3x3 convolution over NHWC tensors as a candle custom op with its own backward pass.
//!
//! candle 0.11's CPU `conv2d` backward goes through `conv_transpose2d` and a second
//! convolution, which made the VAE train at ~9 samples/s (issue 5). Here a convolution is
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

/// Output pixels per im2col tile: bounds the per-thread buffer (tile x 9C floats, ≤ 1.2 MB for
/// C = 32) while keeping each GEMM large enough to run at full speed.
const TILE_PIXELS: usize = 1024;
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

/// im2col of output pixels `[p0, p0 + n)` of one sample into `cols` (`n x 9C`).
fn im2col(g: &Geometry, x: &[f32], p0: usize, n: usize, cols: &mut [f32]) {
    let c = g.c;
    for (r, row) in cols.chunks_exact_mut(g.k()).take(n).enumerate() {
        let (oy, ox) = ((p0 + r) / g.wo, (p0 + r) % g.wo);
        for ky in 0..3 {
            for kx in 0..3 {
                let dst = &mut row[(ky * 3 + kx) * c..][..c];
                match source(g, oy, ox, ky, kx) {
                    Some((y, xx)) => dst.copy_from_slice(&x[(y * g.w + xx) * c..][..c]),
                    None => dst.fill(0.0),
                }
            }
        }
    }
}

/// Adds `cols` (`n x 9C`, pixels `[p0, p0 + n)`) back into the input gradient of one sample.
fn col2im(g: &Geometry, cols: &[f32], p0: usize, n: usize, dx: &mut [f32]) {
    let c = g.c;
    for (r, row) in cols.chunks_exact(g.k()).take(n).enumerate() {
        let (oy, ox) = ((p0 + r) / g.wo, (p0 + r) % g.wo);
        for ky in 0..3 {
            for kx in 0..3 {
                if let Some((y, xx)) = source(g, oy, ox, ky, kx) {
                    let src = &row[(ky * 3 + kx) * c..][..c];
                    for (d, s) in dx[(y * g.w + xx) * c..][..c].iter_mut().zip(src) {
                        *d += s;
                    }
                }
            }
        }
    }
}

fn forward(g: &Geometry, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> Vec<f32> {
    let out_len = g.out_pixels() * g.cout;
    let mut out = vec![0.0f32; g.batch * out_len];
    out.par_chunks_mut(out_len)
        .zip(x.par_chunks(g.in_len()))
        .for_each(|(out, x)| {
            let mut cols = vec![0.0f32; TILE_PIXELS.min(g.out_pixels()) * g.k()];
            for p0 in (0..g.out_pixels()).step_by(TILE_PIXELS) {
                let n = TILE_PIXELS.min(g.out_pixels() - p0);
                im2col(g, x, p0, n, &mut cols);
                let dst = &mut out[p0 * g.cout..(p0 + n) * g.cout];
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
    let chunks = g.batch.div_ceil(GRAD_CHUNK);
    let mut dx = if input_grad {
        vec![0.0f32; g.batch * g.in_len()]
    } else {
        Vec::new()
    };
    let dx_chunk = if input_grad {
        GRAD_CHUNK * g.in_len()
    } else {
        0
    };
    let mut dx_parts: Vec<&mut [f32]> = if input_grad {
        dx.chunks_mut(dx_chunk).collect()
    } else {
        (0..chunks).map(|_| <&mut [f32]>::default()).collect()
    };
    let partial: Vec<(Vec<f32>, Vec<f32>)> = dx_parts
        .par_iter_mut()
        .enumerate()
        .map(|(ci, dx)| {
            let mut dw = vec![0.0f32; k * g.cout];
            let mut db = vec![0.0f32; g.cout];
            let tile = TILE_PIXELS.min(g.out_pixels());
            let mut cols = vec![0.0f32; tile * k];
            let mut dcols = vec![0.0f32; if input_grad { tile * k } else { 0 }];
            let first = ci * GRAD_CHUNK;
            for s in first..(first + GRAD_CHUNK).min(g.batch) {
                let xs = &x[s * g.in_len()..][..g.in_len()];
                let gs = &grad[s * out_len..][..out_len];
                for row in gs.chunks_exact(g.cout) {
                    for (d, v) in db.iter_mut().zip(row) {
                        *d += v;
                    }
                }
                for p0 in (0..g.out_pixels()).step_by(TILE_PIXELS) {
                    let n = TILE_PIXELS.min(g.out_pixels() - p0);
                    let gt = &gs[p0 * g.cout..(p0 + n) * g.cout];
                    im2col(g, xs, p0, n, &mut cols);
                    // dW (9C x Cout) += colsᵀ (9C x n) · g (n x Cout)
                    matmul(k, g.cout, n, &mut dw, true, &cols, true, gt, false);
                    if input_grad {
                        // dcols (n x 9C) = g (n x Cout) · Wᵀ (Cout x 9C)
                        matmul(n, k, g.cout, &mut dcols, false, gt, false, w, true);
                        let local = (s - first) * g.in_len();
                        col2im(g, &dcols, p0, n, &mut dx[local..local + g.in_len()]);
                    }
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
        for (i, op) in ops.iter().enumerate() {
            // 11 samples: more than one gradient chunk, the last one partial; an odd side.
            // (Odd sides at stride 2 break candle's own conv2d backward, the reference.)
            let (h, w) = if op.stride == 2 { (10, 6) } else { (5, 6) };
            let x = Var::from_tensor(&tensor(1 + i as u64, &[11, h, w, 3])).expect("x");
            let wt = Var::from_tensor(&(tensor(50 + i as u64, &[3, 3, 3, 5]) * 0.3).expect("w"))
                .expect("w");
            let b = Var::from_tensor(&tensor(90 + i as u64, &[5])).expect("b");
            let probe = tensor(7, &[11, op.out_side(h), op.out_side(w), 5]);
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
