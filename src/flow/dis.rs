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
/// Gauss-Newton iterations per patch on the coarser levels (DIS's default 16).
pub const ITERATIONS: usize = 16;
/// Gauss-Newton iterations per patch on the finest level searched; by default as many as on
/// the coarser levels. Before [`ESCAPE_RATIO`], fewer lowered the EPE on every fixture, size
/// and preset (8: 24 of 24; README) and, with 8, kept peg world's nut at its speed (median
/// ratio 0.51), but changed the demo's flows enough that its motion VAE reconstructed held-out
/// episodes at 89% of the mean-field baseline's error instead of 42%, so the default stays at
/// [`ITERATIONS`].
pub const FINEST_ITERATIONS: usize = ITERATIONS;
/// Gauss-Newton steps without a lower SSD after which a patch stops: 0, never. OpenCV's DIS
/// stops at the first rise; on peg world that keeps the small nut at 12% of its speed (2: 27%,
/// 3: 30%, never: 43%, with [`ESCAPE_RATIO`]; tests/peg_world.rs), for 10 - 30% more speed.
pub const PATIENCE: usize = 0;
/// Share of the first minimum's SSD a later displacement must get under to replace it. A
/// patch's SSD often rises and then falls again: on a robot frame's small moving object because
/// the patch climbs out of the static background's minimum towards the object's match, on
/// FlyingChairs mostly because it drifts to a slightly better false match. Half the SSD tells
/// the two apart. Measured with the `default` preset (FlyingChairs full / 128x96 / 128x128 /
/// 256x256 EPE px; peg world nut speed ratio): 1.0 (least SSD wins) 3.43 / 1.03 / 1.13 / 2.06,
/// 0.51; 0.5: 3.02 / 0.96 / 1.06 / 1.83, 0.43; 0 (first minimum, OpenCV's choice) 2.99 / 0.94
/// / 1.07 / 1.85, 0.12.
pub const ESCAPE_RATIO: f32 = 0.5;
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
    /// Gauss-Newton iterations per patch on the coarser levels.
    pub iterations: usize,
    /// Gauss-Newton iterations per patch on the finest level searched.
    pub finest_iterations: usize,
    /// Pyramid level the search stops at (0: full resolution); the field is upsampled from it.
    pub finest_level: usize,
    /// A patch's Gauss-Newton stops after this many consecutive steps whose SSD does not fall
    /// (0: never, the default; 1 is OpenCV's DIS rule).
    pub patience: usize,
    /// A displacement found after the patch's SSD first rose replaces the one before the rise
    /// only when its SSD is below this share of that one's (1: the least SSD visited wins).
    pub escape_ratio: f32,
    /// Variational refinement after each level (`fixed_point_iterations = 0` turns it off).
    pub refinement: Refinement,
}

impl Default for Dis {
    fn default() -> Self {
        Dis {
            patch: PATCH,
            stride: STRIDE,
            iterations: ITERATIONS,
            finest_iterations: FINEST_ITERATIONS,
            finest_level: FINEST_LEVEL,
            patience: PATIENCE,
            escape_ratio: ESCAPE_RATIO,
            refinement: Refinement::default(),
        }
    }
}

crate::choice_enum! {
    /// The named settings: where the patch search stops, everything else as [`Dis::default`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Preset {
        /// Search stops two pyramid levels above full resolution.
        Fast = "fast",
        /// Search stops one level above full resolution.
        Default = "default",
        /// Search runs to full resolution.
        Accurate = "accurate",
    }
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

/// Central differences (one-sided at the borders), per pixel.
fn gradients(img: &Gray) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (img.width, img.height);
    let mut gx = vec![0.0; w * h];
    let mut gy = vec![0.0; w * h];
    // Whole-row slices, the borders apart, so the loops vectorise.
    for y in 0..h {
        let row = &img.data[y * w..(y + 1) * w];
        let gxr = &mut gx[y * w..(y + 1) * w];
        if w >= 2 {
            gxr[0] = row[1] - row[0];
            gxr[w - 1] = row[w - 1] - row[w - 2];
            for ((g, r), l) in gxr[1..w - 1].iter_mut().zip(&row[2..]).zip(&row[..w - 2]) {
                *g = (r - l) * 0.5;
            }
        }
        let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let scale = 1.0 / (yd - yu).max(1) as f32;
        let (up, down) = (
            &img.data[yu * w..(yu + 1) * w],
            &img.data[yd * w..(yd + 1) * w],
        );
        for ((g, d), u) in gy[y * w..(y + 1) * w].iter_mut().zip(down).zip(up) {
            *g = (d - u) * scale;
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

    /// Whether every sample of the patch at `(x0, y0)` shifted by `(u, v)` lies inside the
    /// image (the case [`Bordered::inside`] gives the whole patch, in four comparisons).
    #[inline(always)]
    fn all_inside(&self, x0: usize, y0: usize, p: usize, u: f32, v: f32) -> bool {
        let (x, y) = (x0 as f32 + u, y0 as f32 + v);
        let last = (p - 1) as f32;
        x >= 0.0 && y >= 0.0 && x + last <= (self.w - 1) as f32 && y + last <= (self.h - 1) as f32
    }

    /// Samples the patch at `(x0, y0)` shifted by `(u, v)` into `out`; returns how many samples
    /// land inside the image and whether all do. Only when some fall outside does it mark in
    /// `valid` which do (a whole patch inside needs no mask).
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
    ) -> (usize, bool) {
        if self.all_inside(x0, y0, p, u, v) && self.patch(x0, y0, p, u, v, out) {
            return (p * p, true);
        }
        if self.patch(x0, y0, p, u, v, out) {
            let [(c0, c1), (r0, r1)] = self.inside(x0, y0, p, u, v);
            for (r, row) in valid.chunks_exact_mut(p).take(p).enumerate() {
                let in_row = (r0..r1).contains(&r);
                for (c, m) in row.iter_mut().enumerate() {
                    *m = in_row && (c0..c1).contains(&c);
                }
            }
            return ((c1 - c0) * (r1 - r0), false);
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
        (k, false)
    }
}

/// Independent partial sums per reduction. Float addition is not associative, so a plain
/// `sum += ...` loop stays one serial chain (one add per add-latency, ~4 cycles) that the
/// compiler may not reorder; spelling out 8 lanes (one AVX register of f32) lets it keep 8
/// chains in one vector register. The per-patch reductions below are most of DIS's time.
const LANES: usize = 8;

/// The lanes' total, added in lane order (the arithmetic of `Iterator::sum`, whose call the
/// AVX2 copies of the loops did not inline: 4.5% of `default`'s time went to the call).
#[inline(always)]
fn lane_total(lanes: [f32; LANES]) -> f32 {
    let mut total = lanes[0];
    for x in &lanes[1..] {
        total += x;
    }
    total
}

/// `K` sums over `i in 0..n` of `term(i)`, accumulated in [`LANES`] interleaved partial sums.
#[inline(always)]
#[allow(clippy::needless_range_loop)] // `l` and `k` index the two axes of `acc` and of `t`
fn lane_sums<const K: usize>(n: usize, term: impl Fn(usize) -> [f32; K]) -> [f32; K] {
    let mut acc = [[0.0f32; LANES]; K];
    let full = n / LANES * LANES;
    for base in (0..full).step_by(LANES) {
        for l in 0..LANES {
            let t = term(base + l);
            for k in 0..K {
                acc[k][l] += t[k];
            }
        }
    }
    let mut out = acc.map(lane_total);
    for i in full..n {
        let t = term(i);
        for k in 0..K {
            out[k] += t[k];
        }
    }
    out
}

/// A patch of the second image sampled at one displacement: the samples, how many lie inside
/// the image, and (when not all do) which.
struct Warped {
    samples: Vec<f32>,
    valid: Vec<bool>,
    inside: usize,
    full: bool,
}

impl Warped {
    fn new(n: usize) -> Self {
        Warped {
            samples: vec![0.0; n],
            valid: vec![false; n],
            inside: 0,
            full: false,
        }
    }

    /// Samples `bp`'s patch at `(x0, y0)` shifted by `(u, v)`.
    #[inline(always)]
    fn sample(&mut self, bp: &Bordered, x0: usize, y0: usize, p: usize, u: f32, v: f32) {
        (self.inside, self.full) = bp.warp(x0, y0, p, u, v, &mut self.samples, &mut self.valid);
    }

    /// Whether sample `i` lies inside the image.
    #[inline(always)]
    fn is_valid(&self, i: usize) -> bool {
        self.full || self.valid[i]
    }
}

/// Mean-normalised SSD per valid sample between a template and a warped patch, with the
/// patch's and the template's means over those samples, or `None` when too few are valid.
#[inline(always)]
fn match_cost(t: &[f32], warped: &Warped) -> Option<(f32, f32, f32)> {
    let k = warped.inside;
    if (k as f32) < t.len() as f32 * MIN_INSIDE {
        return None;
    }
    let n = t.len();
    let samples = &warped.samples[..n];
    let (mb, mt, e) = if warped.full {
        let [mb, mt] = lane_sums(n, |i| [samples[i], t[i]]);
        let (mb, mt) = (mb / k as f32, mt / k as f32);
        let [e] = lane_sums(n, |i| {
            let r = (samples[i] - mb) - (t[i] - mt);
            [r * r]
        });
        (mb, mt, e)
    } else {
        let valid = &warped.valid[..n];
        let [mb, mt] = lane_sums(n, |i| {
            let m = valid[i] as u8 as f32;
            [m * samples[i], m * t[i]]
        });
        let (mb, mt) = (mb / k as f32, mt / k as f32);
        let [e] = lane_sums(n, |i| {
            let m = valid[i] as u8 as f32;
            let r = (samples[i] - mb) - (t[i] - mt);
            [m * r * r]
        });
        (mb, mt, e)
    };
    Some((e / k as f32, mb, mt))
}

/// One Gauss-Newton evaluation of a warped patch against the template: its mean-normalised SSD
/// per valid sample and the step's right-hand side (the template gradients times the
/// residual), or `None` when too few samples are valid.
#[inline(always)]
fn gauss_newton_terms(
    t: &[f32],
    tgx: &[f32],
    tgy: &[f32],
    warped: &Warped,
) -> Option<(f32, f32, f32)> {
    let n = t.len();
    let (samples, tgx, tgy) = (&warped.samples[..n], &tgx[..n], &tgy[..n]);
    if warped.full {
        let sums = lane_sums(n, |i| {
            let d = samples[i] - t[i];
            [tgx[i] * d, tgy[i] * d, d, d * d]
        });
        return Some(whole_patch_terms(sums, n));
    }
    let (cost, mb, mt) = match_cost(t, warped)?;
    let valid = &warped.valid[..n];
    let [bx, by] = lane_sums(n, |i| {
        let m = valid[i] as u8 as f32;
        let r = m * ((samples[i] - mb) - (t[i] - mt));
        [tgx[i] * r, tgy[i] * r]
    });
    Some((cost, bx, by))
}

/// [`gauss_newton_terms`] of a patch wholly inside the image from its sums of `tgx * d`,
/// `tgy * d`, `d` and `d * d` over the `n` samples, `d` = warped - template. The template
/// gradients sum to zero, so both means drop out of the step; the SSD of the mean-normalised
/// residual is `sum(d^2) - sum(d)^2 / n`.
#[inline(always)]
fn whole_patch_terms([bx, by, sd, sdd]: [f32; 4], n: usize) -> (f32, f32, f32) {
    let nf = n as f32;
    ((sdd - sd * sd / nf) / nf, bx, by)
}

impl Bordered<'_> {
    /// The sums [`whole_patch_terms`] takes, for the 8x8 patch at `(x0, y0)` shifted by
    /// `(u, v)`, or `None` unless every sample lies inside the image. The bilinear samples feed
    /// the sums directly instead of going through a buffer (the Gauss-Newton loop's hot path);
    /// the arithmetic, and its order, are [`Bordered::patch`]'s and [`lane_sums`]'.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn whole_patch_sums(
        &self,
        x0: usize,
        y0: usize,
        u: f32,
        v: f32,
        t: &[f32],
        tgx: &[f32],
        tgy: &[f32],
    ) -> Option<[f32; 4]> {
        const P: usize = LANES;
        if !self.all_inside(x0, y0, P, u, v) {
            return None;
        }
        let (fx, fy) = (u.floor(), v.floor());
        let (ax, ay) = (u - fx, v - fy);
        // Inside the image, the patch and its right and lower neighbours lie within the
        // border: x0 + floor(u) >= 0 and x0 + floor(u) + P <= w - 1 + 1.
        let ix = (x0 as i64 + fx as i64) as usize + self.pad;
        let iy = (y0 as i64 + fy as i64) as usize + self.pad;
        let (w00, w10, w01, w11) = (
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        );
        let s = self.stride;
        let block = &self.data[iy * s + ix..(iy + P) * s + ix + P + 1];
        let (t, tgx, tgy) = (&t[..P * P], &tgx[..P * P], &tgy[..P * P]);
        let mut acc = [[0.0f32; LANES]; 4];
        for r in 0..P {
            let (top, bottom) = (
                &block[r * s..r * s + P + 1],
                &block[(r + 1) * s..(r + 1) * s + P + 1],
            );
            let (t, tgx, tgy) = (
                &t[r * P..(r + 1) * P],
                &tgx[r * P..(r + 1) * P],
                &tgy[r * P..(r + 1) * P],
            );
            for c in 0..P {
                let sample =
                    w00 * top[c] + w10 * top[c + 1] + w01 * bottom[c] + w11 * bottom[c + 1];
                let d = sample - t[c];
                acc[0][c] += tgx[c] * d;
                acc[1][c] += tgy[c] * d;
                acc[2][c] += d;
                acc[3][c] += d * d;
            }
        }
        Some(acc.map(lane_total))
    }
}

/// Reusable per-patch buffers (one set per level, never per pixel): the template and its
/// gradients, the patch at the search's start and end, and the Gauss-Newton iterate's.
struct Scratch {
    t: Vec<f32>,
    tgx: Vec<f32>,
    tgy: Vec<f32>,
    start: Warped,
    end: Warped,
    step: Warped,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Scratch {
            t: vec![0.0; n],
            tgx: vec![0.0; n],
            tgy: vec![0.0; n],
            start: Warped::new(n),
            end: Warped::new(n),
            step: Warped::new(n),
        }
    }
}

impl Dis {
    /// One pyramid level: refine `init` (a dense field at this level) by patch search with
    /// `iterations` Gauss-Newton steps per patch, densify.
    #[inline(always)]
    fn level(&self, a: &Gray, b: &Gray, init: &FlowField, iterations: usize) -> FlowField {
        // The default patch gets its own copy with the side a constant, so every per-patch loop
        // has a known trip count and is unrolled and vectorised whole.
        if self.patch.min(a.width).min(a.height) == PATCH {
            self.level_with::<PATCH>(a, b, init, iterations)
        } else {
            self.level_with::<0>(a, b, init, iterations)
        }
    }

    /// [`Dis::level`] for patch side `P`, or for the configured side when `P` is 0.
    #[inline(always)]
    fn level_with<const P: usize>(
        &self,
        a: &Gray,
        b: &Gray,
        init: &FlowField,
        iterations: usize,
    ) -> FlowField {
        let (w, h) = (a.width, a.height);
        let p = if P > 0 { P } else { self.patch.min(w).min(h) };
        let (gx, gy) = gradients(a);
        let bp = Bordered::new(b, p + BORDER_MARGIN);
        let xs = origins(w, p, self.stride);
        let ys = origins(h, p, self.stride);
        let n = (p * p) as f32;
        let pp = p * p;
        let mut s = Scratch::new(pp);
        // Densification sums, filled patch by patch as each search ends (patches search from
        // `init`, not from each other, so the order of the sums is the only coupling).
        let (mut acc_u, mut acc_v, mut wsum) = (
            vec![0.0f32; w * h],
            vec![0.0f32; w * h],
            vec![0.0f32; w * h],
        );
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
                let (tgx, tgy) = (&mut s.tgx[..pp], &mut s.tgy[..pp]);
                let [gxm, gym] = lane_sums(pp, |i| [tgx[i], tgy[i]]);
                let (gxm, gym) = (gxm / n, gym / n);
                tgx.iter_mut().for_each(|g| *g -= gxm);
                tgy.iter_mut().for_each(|g| *g -= gym);
                let [hxx, hxy, hyy] =
                    lane_sums(pp, |i| [tgx[i] * tgx[i], tgx[i] * tgy[i], tgy[i] * tgy[i]]);
                let det = hxx * hyy - hxy * hxy;
                let (u0, v0) = (init.uv[c], init.uv[c + 1]);
                let (mut u, mut v) = (u0, v0);
                s.start.sample(&bp, x0, y0, p, u0, v0);
                // Which buffer holds the samples at the displacement the patch ends with.
                let mut at_start = true;
                if det > MIN_DET * n * n {
                    // Gauss-Newton from the coarser level's flow. The patch keeps the
                    // displacement of least mean-normalised SSD among those visited before the
                    // SSD first rose, unless a later one undercuts it by `escape_ratio`; the
                    // steps go on after a rise (OpenCV's DIS stops there) so that a small moving
                    // object's patches can climb out of the background's minimum ([`PATIENCE`]).
                    let (t, tgx, tgy) = (&s.t[..pp], &s.tgx[..pp], &s.tgy[..pp]);
                    let (mut best, mut best_uv, mut best_step) = (f32::INFINITY, (u0, v0), 0);
                    let mut unevaluated = false;
                    let (mut previous, mut rises) = (f32::INFINITY, 0);
                    // (SSD, displacement, step) of the best visited before the first rise.
                    let mut first_minimum: Option<(f32, (f32, f32), usize)> = None;
                    for step in 0..iterations {
                        // (An `if`, not `bool::then`: a closure there is not inlined into the
                        // AVX2 copy of this loop.)
                        let fused = if P == LANES && step > 0 {
                            bp.whole_patch_sums(x0, y0, u, v, t, tgx, tgy)
                        } else {
                            None
                        };
                        let terms = match fused {
                            Some(sums) => Some(whole_patch_terms(sums, pp)),
                            None if step == 0 => gauss_newton_terms(t, tgx, tgy, &s.start),
                            None => {
                                s.step.sample(&bp, x0, y0, p, u, v);
                                gauss_newton_terms(t, tgx, tgy, &s.step)
                            }
                        };
                        let Some((cost, bx, by)) = terms else {
                            break;
                        };
                        if cost < best {
                            (best, best_uv, best_step) = (cost, (u, v), step);
                        }
                        rises = if cost >= previous { rises + 1 } else { 0 };
                        previous = cost;
                        if first_minimum.is_none() && rises > 0 {
                            first_minimum = Some((best, best_uv, best_step));
                        }
                        if self.patience > 0 && rises >= self.patience {
                            break;
                        }
                        let du = (hyy * bx - hxy * by) / det;
                        let dv = (hxx * by - hxy * bx) / det;
                        u -= du;
                        v -= dv;
                        unevaluated = true;
                        if du * du + dv * dv < CONVERGED_STEP2 {
                            break;
                        }
                        unevaluated = step + 1 == iterations;
                    }
                    // The loop may end on a step it has not scored yet.
                    let mut at_end = false;
                    if unevaluated {
                        s.end.sample(&bp, x0, y0, p, u, v);
                        if let Some(c) = gauss_newton_terms(t, tgx, tgy, &s.end) {
                            if c.0 < best {
                                (best, best_uv, best_step) = (c.0, (u, v), iterations);
                                at_end = true;
                            }
                        }
                    }
                    if let Some((cost, uv, step)) = first_minimum {
                        if best >= self.escape_ratio * cost {
                            (best_uv, best_step) = (uv, step);
                            at_end = false;
                        }
                    }
                    if !at_end {
                        (u, v) = best_uv;
                        if best_step > 0 {
                            s.end.sample(&bp, x0, y0, p, u, v);
                            at_end = true;
                        }
                    }
                    at_start = !at_end;
                }
                // Densify: each pixel averages the patches covering it, weighted by
                // 1/max(1, |error|); a patch whose displacement sends the pixel out of `b`
                // says little about it.
                let warped = if at_start { &s.start } else { &s.end };
                for r in 0..p {
                    let i0 = (y0 + r) * w + x0;
                    let row = i0..i0 + p;
                    let (au, av, ws) = (
                        &mut acc_u[row.clone()],
                        &mut acc_v[row.clone()],
                        &mut wsum[row.clone()],
                    );
                    let (pixels, samples) = (&a.data[row], &warped.samples[r * p..(r + 1) * p]);
                    for q in 0..p {
                        let wt = if warped.is_valid(r * p + q) {
                            1.0 / (samples[q] - pixels[q]).abs().max(1.0)
                        } else {
                            OUTSIDE_WEIGHT
                        };
                        au[q] += wt * u;
                        av[q] += wt * v;
                        ws[q] += wt;
                    }
                }
            }
        }
        let mut out = FlowField::zeros(w, h);
        for (i, uv) in out.uv.chunks_exact_mut(2).enumerate() {
            if wsum[i] > 0.0 {
                uv[0] = acc_u[i] / wsum[i];
                uv[1] = acc_v[i] / wsum[i];
            }
        }
        out
    }

    /// Patch search of one level with the code compiled for `isa`.
    fn search(
        &self,
        isa: Isa,
        a: &Gray,
        b: &Gray,
        init: &FlowField,
        iterations: usize,
    ) -> FlowField {
        match isa {
            Isa::Baseline => self.level(a, b, init, iterations),
            // SAFETY: `Isa::Avx2` is only chosen where the CPU has AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.level_avx2(a, b, init, iterations) },
        }
    }

    /// Variational refinement of one level with the code compiled for `isa`.
    fn refine(&self, isa: Isa, a: &Gray, b: &Gray, flow: &mut FlowField) {
        match isa {
            Isa::Baseline => self.refinement.refine(a, b, flow),
            // SAFETY: as in `search`.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.refine_avx2(a, b, flow) },
        }
    }

    /// [`Dis::level`] compiled for AVX2 + FMA. Each level step is a function of its own
    /// (rather than one AVX2 copy of the whole estimator): inlined into one large function,
    /// the hot loops ran up to 20% slower (measured).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    fn level_avx2(&self, a: &Gray, b: &Gray, init: &FlowField, iterations: usize) -> FlowField {
        self.level(a, b, init, iterations)
    }

    /// [`Refinement::refine`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    fn refine_avx2(&self, a: &Gray, b: &Gray, flow: &mut FlowField) {
        self.refinement.refine(a, b, flow)
    }

    /// The whole estimate: both pyramids, then search and refinement coarse to fine, each
    /// level's steps run by the `isa` copy of their loops.
    fn estimate_with(&self, isa: Isa, a: &Gray, b: &Gray) -> FlowField {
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
        for (level, (la, lb)) in pa.iter().zip(&pb).enumerate().skip(finest).rev() {
            if flow.width != la.width || flow.height != la.height {
                flow = flow.resized(la.width, la.height);
            }
            let iterations = if level == finest {
                self.finest_iterations
            } else {
                self.iterations
            };
            flow = self.search(isa, la, lb, &flow, iterations);
            self.refine(isa, la, lb, &mut flow);
        }
        if finest > 0 {
            flow = flow.resized(a.width, a.height);
        }
        flow
    }
}

/// Which compiled copy of the inner loops runs: the shipped build targets baseline x86-64,
/// where they get only SSE2, so an AVX2 + FMA copy is chosen at run time where the CPU has it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isa {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Isa {
    fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Isa::Avx2;
        }
        Isa::Baseline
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
        self.estimate_with(Isa::detect(), a, b)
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
