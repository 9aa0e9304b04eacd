//! DIS, Dense Inverse Search (Kroeger et al., ECCV 2016): coarse-to-fine, at each level a grid
//! of patches finds its displacement by inverse-compositional Gauss-Newton on mean-normalised
//! intensities (starting from the coarser level's field), patches are densified into a per-pixel field weighted by how well each explains
//! the pixel, and a variational refinement ([`super::variational`]) smooths it edge-aware.
//!
//! Tuned for robot frames of 64 to 256 px: the pyramid goes down to a coarsest level about
//! [`COARSEST_SIDE`] pixels across (OpenCV's automatic choice stops far sooner on small
//! frames), and the search stops [`FINEST_LEVEL`] levels above full resolution, from where the
//! field is upsampled bilinearly: at these sizes the finest level costs three quarters of the
//! time and, after refinement, buys little accuracy (see the README's flow figures).

use super::variational::Refinement;
use super::{FlowEstimator, FlowField, Gray};

/// Patch side (pixels), as DIS's default 8.
pub const PATCH: usize = 8;
/// Distance between patch origins: 3 px (overlap 5/8, denser than DIS's default of half a
/// patch): measured more accurate on every fixture and at every size, for ~20% more time.
pub const STRIDE: usize = 3;
/// Gauss-Newton iterations per patch (DIS's default 16).
pub const ITERATIONS: usize = 16;
/// The pyramid stops once the smaller side would drop below this.
pub const COARSEST_SIDE: usize = 24;
/// Pyramid level the search stops at by default (0 is full resolution).
pub const FINEST_LEVEL: usize = 1;
/// Finest level of [`Preset::Fast`].
pub const FAST_FINEST_LEVEL: usize = 2;
/// Smallest Hessian determinant treated as texture; flatter patches keep their initial flow,
/// which is what keeps a uniform background at zero flow.
const MIN_DET: f32 = 1e-3;
/// A patch match needs at least this share of its samples inside the second image.
const MIN_INSIDE: f32 = 0.5;
/// Densification weight of a patch that sends a pixel outside the second image: small, so
/// patches that can see the pixel's match decide, but non-zero, so every pixel gets a flow.
const OUTSIDE_WEIGHT: f32 = 1e-3;
/// Border around each level's second image beyond one patch, in pixels: displacements that
/// leave the image by up to a patch and this much are still sampled by the fast loop.
const BORDER_MARGIN: usize = 4;
/// Gauss-Newton stops once a step is shorter than this (pixels, squared).
const CONVERGED_STEP2: f32 = 1e-4;

/// The DIS estimator with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Dis {
    /// Patch side, pixels.
    pub patch: usize,
    /// Distance between patch origins, pixels.
    pub stride: usize,
    /// Gauss-Newton iterations per patch.
    pub iterations: usize,
    /// Pyramid level the search stops at (0: full resolution); the field is upsampled from it.
    pub finest_level: usize,
    /// Variational refinement after each level (`fixed_point_iterations = 0` turns it off).
    pub refinement: Refinement,
}

impl Default for Dis {
    fn default() -> Self {
        Dis {
            patch: PATCH,
            stride: STRIDE,
            iterations: ITERATIONS,
            finest_level: FINEST_LEVEL,
            refinement: Refinement::default(),
        }
    }
}

/// The named settings: where the patch search stops, everything else as [`Dis::default`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Search stops two pyramid levels above full resolution.
    Fast,
    /// Search stops one level above full resolution.
    Default,
    /// Search runs to full resolution.
    Accurate,
}

impl Preset {
    /// Every preset, fastest first.
    pub const ALL: [Preset; 3] = [Preset::Fast, Preset::Default, Preset::Accurate];

    /// The preset's name as the command line and pipeline files spell it.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Fast => "fast",
            Preset::Default => "default",
            Preset::Accurate => "accurate",
        }
    }

    /// The estimator of this preset.
    pub fn dis(self) -> Dis {
        let finest_level = match self {
            Preset::Fast => FAST_FINEST_LEVEL,
            Preset::Default => FINEST_LEVEL,
            Preset::Accurate => 0,
        };
        Dis {
            finest_level,
            ..Dis::default()
        }
    }
}

fn gradients(img: &Gray) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (img.width, img.height);
    let mut gx = vec![0.0; w * h];
    let mut gy = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
            gx[y * w + x] = (img.data[y * w + xr] - img.data[y * w + xl]) / (xr - xl).max(1) as f32;
            gy[y * w + x] = (img.data[yd * w + x] - img.data[yu * w + x]) / (yd - yu).max(1) as f32;
        }
    }
    (gx, gy)
}

fn origins(len: usize, patch: usize, stride: usize) -> Vec<usize> {
    if len <= patch {
        return vec![0];
    }
    let mut v: Vec<usize> = (0..=len - patch).step_by(stride).collect();
    if *v.last().expect("non-empty") != len - patch {
        v.push(len - patch);
    }
    v
}

/// A level's second image with a border of replicated pixels, so patches displaced across the
/// edge are still sampled by the branch-free loop; which samples fall inside the image proper
/// is a rectangle of the patch, computed rather than tested per pixel.
struct Bordered<'a> {
    src: &'a Gray,
    w: usize,
    h: usize,
    pad: usize,
    stride: usize,
    rows: usize,
    data: Vec<f32>,
}

impl<'a> Bordered<'a> {
    fn new(b: &'a Gray, pad: usize) -> Self {
        let (stride, rows) = (b.width + 2 * pad, b.height + 2 * pad);
        let mut data = Vec::with_capacity(stride * rows);
        for y in 0..rows {
            let sy = y.saturating_sub(pad).min(b.height - 1);
            let row = &b.data[sy * b.width..(sy + 1) * b.width];
            data.extend(std::iter::repeat_n(row[0], pad));
            data.extend_from_slice(row);
            data.extend(std::iter::repeat_n(row[b.width - 1], pad));
        }
        Bordered {
            src: b,
            w: b.width,
            h: b.height,
            pad,
            stride,
            rows,
            data,
        }
    }

    /// Bilinear samples of the patch at `(x0, y0)` shifted by `(u, v)` into `out`; false
    /// (nothing written) when the shift leaves even the border. One weight set serves the whole
    /// patch, since the shift is the same for every pixel.
    #[inline(always)]
    fn patch(&self, x0: usize, y0: usize, p: usize, u: f32, v: f32, out: &mut [f32]) -> bool {
        let (fx, fy) = (u.floor(), v.floor());
        let (ax, ay) = (u - fx, v - fy);
        let pad = self.pad as i64;
        let (ix, iy) = (x0 as i64 + fx as i64 + pad, y0 as i64 + fy as i64 + pad);
        if ix < 0
            || iy < 0
            || ix + p as i64 >= self.stride as i64
            || iy + p as i64 >= self.rows as i64
        {
            return false;
        }
        let (w00, w10, w01, w11) = (
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        );
        let (ix, iy, s) = (ix as usize, iy as usize, self.stride);
        for (r, o) in out.chunks_exact_mut(p).take(p).enumerate() {
            let top = &self.data[(iy + r) * s + ix..(iy + r) * s + ix + p + 1];
            let bottom = &self.data[(iy + r + 1) * s + ix..(iy + r + 1) * s + ix + p + 1];
            for c in 0..p {
                o[c] = w00 * top[c] + w10 * top[c + 1] + w01 * bottom[c] + w11 * bottom[c + 1];
            }
        }
        true
    }

    /// The half-open column and row ranges of the patch whose samples lie inside the image.
    #[inline(always)]
    fn inside(&self, x0: usize, y0: usize, p: usize, u: f32, v: f32) -> [(usize, usize); 2] {
        let range = |o: usize, d: f32, len: usize| {
            // Sample i sits at o + i + d, inside when 0 <= o + i + d <= len - 1; negative
            // bounds saturate to 0 in the casts.
            let lo = (-(o as f32) - d).ceil().max(0.0) as usize;
            let hi = (((len - 1) as f32 - o as f32 - d).floor() + 1.0).max(0.0) as usize;
            (lo.min(p), hi.min(p).max(lo.min(p)))
        };
        [range(x0, u, self.w), range(y0, v, self.h)]
    }

    /// The patch sampled into `out` when every sample lies inside the image.
    #[inline(always)]
    fn patch_inside(
        &self,
        x0: usize,
        y0: usize,
        p: usize,
        u: f32,
        v: f32,
        out: &mut [f32],
    ) -> bool {
        self.inside(x0, y0, p, u, v) == [(0, p), (0, p)] && self.patch(x0, y0, p, u, v, out)
    }

    /// Samples the patch at `(x0, y0)` shifted by `(u, v)` into `out`, marking in `valid` the
    /// samples that land inside the image; returns how many do.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn warp(
        &self,
        x0: usize,
        y0: usize,
        p: usize,
        u: f32,
        v: f32,
        out: &mut [f32],
        valid: &mut [bool],
    ) -> usize {
        if self.patch(x0, y0, p, u, v, out) {
            let [(c0, c1), (r0, r1)] = self.inside(x0, y0, p, u, v);
            for (r, row) in valid.chunks_exact_mut(p).take(p).enumerate() {
                let in_row = (r0..r1).contains(&r);
                for (c, m) in row.iter_mut().enumerate() {
                    *m = in_row && (c0..c1).contains(&c);
                }
            }
            return (c1 - c0) * (r1 - r0);
        }
        let (w, h) = (self.w, self.h);
        let mut k = 0;
        for r in 0..p {
            for c in 0..p {
                let (sx, sy) = ((x0 + c) as f32 + u, (y0 + r) as f32 + v);
                let inside = sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32;
                valid[r * p + c] = inside;
                out[r * p + c] = self.src.sample(sx, sy);
                k += inside as usize;
            }
        }
        k
    }
}

/// Mean-normalised SSD per valid sample between a template and a warped patch, or `None`
/// when too few samples are valid.
#[inline(always)]
fn match_cost(t: &[f32], warped: &[f32], valid: &[bool], k: usize) -> Option<(f32, f32, f32)> {
    if (k as f32) < t.len() as f32 * MIN_INSIDE {
        return None;
    }
    let (mut mb, mut mt) = (0.0f32, 0.0f32);
    for i in 0..t.len() {
        let m = valid[i] as u8 as f32;
        mb += m * warped[i];
        mt += m * t[i];
    }
    let (mb, mt) = (mb / k as f32, mt / k as f32);
    let mut e = 0.0;
    for i in 0..t.len() {
        let m = valid[i] as u8 as f32;
        let r = (warped[i] - mb) - (t[i] - mt);
        e += m * r * r;
    }
    Some((e / k as f32, mb, mt))
}

/// Reusable per-patch buffers (one set per level, never per pixel).
struct Scratch {
    t: Vec<f32>,
    tgx: Vec<f32>,
    tgy: Vec<f32>,
    warped: Vec<f32>,
    valid: Vec<bool>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Scratch {
            t: vec![0.0; n],
            tgx: vec![0.0; n],
            tgy: vec![0.0; n],
            warped: vec![0.0; n],
            valid: vec![false; n],
        }
    }

    /// Cost of displacement `(u, v)` for the patch whose template is loaded.
    #[inline(always)]
    fn cost(&mut self, bp: &Bordered, x0: usize, y0: usize, p: usize, u: f32, v: f32) -> f32 {
        let k = bp.warp(x0, y0, p, u, v, &mut self.warped, &mut self.valid);
        match_cost(&self.t, &self.warped, &self.valid, k)
            .map(|c| c.0)
            .unwrap_or(f32::INFINITY)
    }
}

impl Dis {
    /// One pyramid level: refine `init` (a dense field at this level) by patch search, densify.
    #[inline(always)]
    fn level(&self, a: &Gray, b: &Gray, init: &FlowField) -> FlowField {
        // The default patch gets its own copy with the side a constant, so every per-patch loop
        // has a known trip count and is unrolled and vectorised whole.
        if self.patch.min(a.width).min(a.height) == PATCH {
            self.level_with::<PATCH>(a, b, init)
        } else {
            self.level_with::<0>(a, b, init)
        }
    }

    /// [`Dis::level`] for patch side `P`, or for the configured side when `P` is 0.
    #[inline(always)]
    fn level_with<const P: usize>(&self, a: &Gray, b: &Gray, init: &FlowField) -> FlowField {
        let (w, h) = (a.width, a.height);
        let p = if P > 0 { P } else { self.patch.min(w).min(h) };
        let (gx, gy) = gradients(a);
        let bp = Bordered::new(b, p + BORDER_MARGIN);
        let xs = origins(w, p, self.stride);
        let ys = origins(h, p, self.stride);
        let n = (p * p) as f32;
        let mut patches: Vec<(usize, usize, f32, f32)> = Vec::with_capacity(xs.len() * ys.len());
        let mut s = Scratch::new(p * p);
        for &y0 in &ys {
            for &x0 in &xs {
                let c = 2 * ((y0 + p / 2).min(h - 1) * w + (x0 + p / 2).min(w - 1));
                // Template and its mean-normalised gradients; the 2x2 Hessian.
                for r in 0..p {
                    let i = (y0 + r) * w + x0;
                    s.t[r * p..(r + 1) * p].copy_from_slice(&a.data[i..i + p]);
                    s.tgx[r * p..(r + 1) * p].copy_from_slice(&gx[i..i + p]);
                    s.tgy[r * p..(r + 1) * p].copy_from_slice(&gy[i..i + p]);
                }
                let gxm = s.tgx.iter().sum::<f32>() / n;
                let gym = s.tgy.iter().sum::<f32>() / n;
                s.tgx.iter_mut().for_each(|g| *g -= gxm);
                s.tgy.iter_mut().for_each(|g| *g -= gym);
                let (mut hxx, mut hxy, mut hyy) = (0.0f32, 0.0f32, 0.0f32);
                for i in 0..p * p {
                    hxx += s.tgx[i] * s.tgx[i];
                    hxy += s.tgx[i] * s.tgy[i];
                    hyy += s.tgy[i] * s.tgy[i];
                }
                let det = hxx * hyy - hxy * hxy;
                let (mut u, mut v) = (init.uv[c], init.uv[c + 1]);
                if det > MIN_DET * n * n {
                    let best = s.cost(&bp, x0, y0, p, u, v);
                    let (u0, v0) = (u, v);
                    for _ in 0..self.iterations {
                        // The template gradients sum to zero, so both means drop out of the
                        // step wherever the whole patch is inside `b`.
                        let (bx, by) = if bp.patch_inside(x0, y0, p, u, v, &mut s.warped) {
                            let (mut bx, mut by) = (0.0f32, 0.0f32);
                            for i in 0..p * p {
                                let r = s.warped[i] - s.t[i];
                                bx += s.tgx[i] * r;
                                by += s.tgy[i] * r;
                            }
                            (bx, by)
                        } else {
                            let k = bp.warp(x0, y0, p, u, v, &mut s.warped, &mut s.valid);
                            let Some((_, mb, mt)) = match_cost(&s.t, &s.warped, &s.valid, k) else {
                                break;
                            };
                            let (mut bx, mut by) = (0.0f32, 0.0f32);
                            for i in 0..p * p {
                                let m = s.valid[i] as u8 as f32;
                                let r = m * ((s.warped[i] - mb) - (s.t[i] - mt));
                                bx += s.tgx[i] * r;
                                by += s.tgy[i] * r;
                            }
                            (bx, by)
                        };
                        let du = (hyy * bx - hxy * by) / det;
                        let dv = (hxx * by - hxy * bx) / det;
                        u -= du;
                        v -= dv;
                        if du * du + dv * dv < CONVERGED_STEP2 {
                            break;
                        }
                    }
                    // Keep the starting point when the search made the match worse.
                    if s.cost(&bp, x0, y0, p, u, v) > best {
                        u = u0;
                        v = v0;
                    }
                }
                patches.push((x0, y0, u, v));
            }
        }
        // Densify: each pixel averages the patches covering it, weighted by 1/max(1, |error|);
        // a patch whose displacement sends the pixel out of `b` says little about it.
        let mut acc = vec![0.0f32; w * h * 2];
        let mut wsum = vec![0.0f32; w * h];
        for &(x0, y0, u, v) in &patches {
            bp.warp(x0, y0, p, u, v, &mut s.warped, &mut s.valid);
            for r in 0..p {
                for q in 0..p {
                    let i = (y0 + r) * w + x0 + q;
                    let j = r * p + q;
                    let wt = if s.valid[j] {
                        1.0 / (s.warped[j] - a.data[i]).abs().max(1.0)
                    } else {
                        OUTSIDE_WEIGHT
                    };
                    acc[2 * i] += wt * u;
                    acc[2 * i + 1] += wt * v;
                    wsum[i] += wt;
                }
            }
        }
        let mut out = FlowField::zeros(w, h);
        for i in 0..w * h {
            if wsum[i] > 0.0 {
                out.uv[2 * i] = acc[2 * i] / wsum[i];
                out.uv[2 * i + 1] = acc[2 * i + 1] / wsum[i];
            }
        }
        out
    }

    #[inline(always)]
    fn estimate_portable(&self, a: &Gray, b: &Gray) -> FlowField {
        let mut pa = vec![a.clone()];
        let mut pb = vec![b.clone()];
        loop {
            let last = pa.last().expect("level");
            if last.width.min(last.height) / 2 < COARSEST_SIDE {
                break;
            }
            let (na, nb) = (last.half(), pb.last().expect("level").half());
            pa.push(na);
            pb.push(nb);
        }
        let finest = self.finest_level.min(pa.len() - 1);
        let top = pa.last().expect("level");
        let mut flow = FlowField::zeros(top.width, top.height);
        for (la, lb) in pa.iter().zip(&pb).skip(finest).rev() {
            if flow.width != la.width || flow.height != la.height {
                flow = flow.resized(la.width, la.height);
            }
            flow = self.level(la, lb, &flow);
            self.refinement.refine(la, lb, &mut flow);
        }
        if finest > 0 {
            flow = flow.resized(a.width, a.height);
        }
        flow
    }

    /// The same code compiled for AVX2 + FMA, chosen at run time (the shipped build targets
    /// baseline x86-64, where the inner loops get only SSE2).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn estimate_avx2(&self, a: &Gray, b: &Gray) -> FlowField {
        self.estimate_portable(a, b)
    }
}

impl FlowEstimator for Dis {
    fn name(&self) -> &str {
        "dis"
    }

    fn config(&self) -> String {
        format!("{self:?}")
    }

    fn estimate(&self, a: &Gray, b: &Gray) -> FlowField {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function was compiled for.
            return unsafe { self.estimate_avx2(a, b) };
        }
        self.estimate_portable(a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(x: f32, y: f32) -> f32 {
        128.0
            + 50.0 * ((x * 0.21).sin() * (y * 0.17).cos())
            + 30.0 * ((x * 0.05 + y * 0.09).sin())
            + 20.0 * ((x * 0.37 - y * 0.29).cos())
    }

    /// EPE where the match lies inside the frame.
    fn inner_epe(f: &FlowField, truth: &FlowField) -> f64 {
        let mut inner = truth.clone();
        for y in 0..truth.height {
            for x in 0..truth.width {
                let i = 2 * (y * truth.width + x);
                let (mx, my) = (x as f32 + truth.uv[i], y as f32 + truth.uv[i + 1]);
                if mx < 0.0
                    || my < 0.0
                    || mx > (truth.width - 1) as f32
                    || my > (truth.height - 1) as f32
                {
                    inner.uv[i] = 2e9;
                }
            }
        }
        f.mean_epe(&inner)
    }

    #[test]
    fn recovers_a_rotation_of_a_textured_image_with_every_preset() {
        let (w, h) = (128usize, 96usize);
        let (cx, cy) = (63.5f32, 47.5f32);
        let angle = 4f32.to_radians();
        let (sin, cos) = angle.sin_cos();
        let a = Gray {
            width: w,
            height: h,
            data: (0..h)
                .flat_map(|y| (0..w).map(move |x| pattern(x as f32, y as f32)))
                .collect(),
        };
        // b(q) = a(R^-1 (q - c) + c): every point p of `a` moves to R (p - c) + c.
        let b = Gray {
            width: w,
            height: h,
            data: (0..h)
                .flat_map(|y| {
                    (0..w).map(move |x| {
                        let (qx, qy) = (x as f32 - cx, y as f32 - cy);
                        pattern(cos * qx + sin * qy + cx, -sin * qx + cos * qy + cy)
                    })
                })
                .collect(),
        };
        let truth = FlowField {
            width: w,
            height: h,
            uv: (0..h)
                .flat_map(|y| {
                    (0..w).flat_map(move |x| {
                        let (px, py) = (x as f32 - cx, y as f32 - cy);
                        [cos * px - sin * py - px, sin * px + cos * py - py]
                    })
                })
                .collect(),
        };
        // The fast preset searches at a quarter of the resolution, so it sees the rotation's
        // gradient of displacement more coarsely.
        for (name, dis, bound) in [
            ("fast", Preset::Fast.dis(), 0.5),
            ("default", Preset::Default.dis(), 0.3),
            ("accurate", Preset::Accurate.dis(), 0.3),
        ] {
            let f = dis.estimate(&a, &b);
            let epe = inner_epe(&f, &truth);
            eprintln!("rotation 4 deg, {name}: EPE {epe:.3} where the match exists");
            assert!(epe < bound, "rotation, {name}: EPE {epe}");
        }
    }

    fn texture(w: usize, h: usize, dx: f32, dy: f32) -> Gray {
        let f = |x: f32, y: f32| {
            128.0
                + 50.0 * ((x * 0.21).sin() * (y * 0.17).cos())
                + 30.0 * ((x * 0.05 + y * 0.09).sin())
                + 20.0 * ((x * 0.37 - y * 0.29).cos())
        };
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| f(x as f32 - dx, y as f32 - dy)))
            .collect();
        Gray {
            width: w,
            height: h,
            data,
        }
    }

    #[test]
    fn recovers_a_translation_of_a_textured_image() {
        for (dx, dy) in [(2.5f32, -1.25f32), (9.0, 6.0)] {
            let a = texture(128, 96, 0.0, 0.0);
            let b = texture(128, 96, dx, dy);
            let f = Dis::default().estimate(&a, &b);
            let truth = FlowField {
                width: 128,
                height: 96,
                uv: (0..128 * 96).flat_map(|_| [dx, dy]).collect(),
            };
            let epe = f.mean_epe(&truth);
            // Pixels whose match falls inside the second image (elsewhere the truth is
            // unknowable; the estimate there only has to stay sane).
            let mut inner = truth.clone();
            for y in 0..96 {
                for x in 0..128 {
                    let (mx, my) = (x as f32 + dx, y as f32 + dy);
                    if mx < 0.0 || my < 0.0 || mx > 127.0 || my > 95.0 {
                        inner.uv[2 * (y * 128 + x)] = 2e9;
                    }
                }
            }
            let inner_epe = f.mean_epe(&inner);
            assert!((inner_epe - super::tests::inner_epe(&f, &truth)).abs() < 1e-9);
            eprintln!(
                "translation ({dx}, {dy}): EPE {epe:.3}, where the match exists {inner_epe:.3}"
            );
            assert!(
                inner_epe < 0.1,
                "translation ({dx}, {dy}): EPE {inner_epe} where the match exists"
            );
            assert!(epe < 0.5, "translation ({dx}, {dy}): EPE {epe} overall");
        }
    }

    #[test]
    fn a_uniform_background_gives_zero_flow() {
        let a = Gray {
            width: 64,
            height: 64,
            data: vec![90.0; 64 * 64],
        };
        let f = Dis::default().estimate(&a, &a.clone());
        assert!(f.uv.iter().all(|v| v.abs() < 1e-6));
    }
}
