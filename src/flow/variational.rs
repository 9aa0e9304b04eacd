//! Variational refinement of a dense flow field (the last step of each DIS level, after
//! Brox et al., ECCV 2004, as DIS uses it): minimise, around the current field,
//!
//! `E = δ Ψ(brightness constancy) + γ Ψ(gradient constancy) + α Ψ(|∇u|² + |∇v|²)`
//!
//! with the robust penaliser `Ψ(s²) = sqrt(s² + ε²)`, each data term normalised by its image
//! gradient (so it measures displacement, not contrast), by fixed-point iterations that each
//! linearise the warp and solve for the increment with a few SOR sweeps.
//!
//! The weights and iteration counts are the defaults of DIS's reference implementation
//! (OpenCV's `VariationalRefinement`: α = 20, δ = 5, γ = 10, ω = 1.6, ζ = 0.1, ε = 0.001,
//! 5 fixed-point by 5 SOR iterations), on intensities in `[0, 255]`.

use super::{FlowField, Gray};

/// Parameters of the refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// Fixed-point (outer) iterations; 0 turns refinement off.
    pub fixed_point_iterations: usize,
    /// SOR sweeps per fixed-point iteration.
    pub sor_iterations: usize,
    /// Smoothness weight α.
    pub alpha: f32,
    /// Brightness-constancy weight δ.
    pub delta: f32,
    /// Gradient-constancy weight γ.
    pub gamma: f32,
    /// SOR relaxation factor ω.
    pub omega: f32,
}

impl Default for Refinement {
    fn default() -> Self {
        Refinement {
            fixed_point_iterations: 5,
            sor_iterations: 5,
            alpha: 20.0,
            delta: 5.0,
            gamma: 10.0,
            omega: 1.6,
        }
    }
}

/// Regulariser of the gradient normalisation, and the diagonal term that keeps the per-pixel
/// system solvable where the image is flat (ζ² in the reference implementation).
const ZETA: f32 = 0.1;
/// Smoothing constant of the robust penaliser.
const EPSILON: f32 = 0.001;

/// Central differences with the unnormalised [-1, 0, 1] kernel (the reference implementation's
/// size-1 Sobel), borders replicated.
fn gradients(data: &[f32], w: usize, h: usize, gx: &mut [f32], gy: &mut [f32]) {
    for y in 0..h {
        let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let row = &data[y * w..(y + 1) * w];
        let gxr = &mut gx[y * w..(y + 1) * w];
        // Whole-row slices, the borders apart, so both loops vectorise.
        if w >= 2 {
            gxr[0] = row[1] - row[0];
            gxr[w - 1] = row[w - 1] - row[w - 2];
            for ((g, r), l) in gxr[1..w - 1].iter_mut().zip(&row[2..]).zip(&row[..w - 2]) {
                *g = r - l;
            }
        } else {
            gxr.fill(0.0);
        }
        let (up, down) = (&data[yu * w..(yu + 1) * w], &data[yd * w..(yd + 1) * w]);
        for ((g, d), u) in gy[y * w..(y + 1) * w].iter_mut().zip(down).zip(up) {
            *g = d - u;
        }
    }
}

/// Per-pixel image terms of one linearisation.
struct Derivatives {
    ix: Vec<f32>,
    iy: Vec<f32>,
    iz: Vec<f32>,
    ixx: Vec<f32>,
    ixy: Vec<f32>,
    iyy: Vec<f32>,
    ixz: Vec<f32>,
    iyz: Vec<f32>,
}

impl Derivatives {
    #[inline(always)]
    /// Derivatives of the average of `a` and `b` warped by `flow`, and of their difference.
    fn new(a: &Gray, b: &Gray, flow: &FlowField) -> Self {
        let (w, h) = (a.width, a.height);
        let n = w * h;
        let mut avg = vec![0.0f32; n];
        let mut iz = vec![0.0f32; n];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let warped = b.sample(x as f32 + flow.uv[2 * i], y as f32 + flow.uv[2 * i + 1]);
                avg[i] = 0.5 * (a.data[i] + warped);
                iz[i] = warped - a.data[i];
            }
        }
        let z = || vec![0.0f32; n];
        let mut d = Derivatives {
            ix: z(),
            iy: z(),
            iz,
            ixx: z(),
            ixy: z(),
            iyy: z(),
            ixz: z(),
            iyz: z(),
        };
        gradients(&avg, w, h, &mut d.ix, &mut d.iy);
        gradients(&d.iz, w, h, &mut d.ixz, &mut d.iyz);
        let mut scratch = z();
        gradients(&d.ix, w, h, &mut d.ixx, &mut d.ixy);
        gradients(&d.iy, w, h, &mut scratch, &mut d.iyy);
        d
    }
}

/// Inputs of one row of an SOR half-sweep; `u[0]`/`v[0]` are the row's increments, then its
/// left, right, upper and lower neighbours'.
struct SorRow<'a> {
    wr: &'a [f32],
    wl: &'a [f32],
    wd: &'a [f32],
    wu: &'a [f32],
    u: [&'a [f32]; 5],
    v: [&'a [f32]; 5],
    inv1: &'a [f32],
    inv2: &'a [f32],
    c1: &'a [f32],
    c2: &'a [f32],
    a12: &'a [f32],
}

/// One SOR half-sweep over a run of pixels into `out_u`/`out_v`: pixels where `mask` is 1
/// take their update, the others keep their value, so the output is the whole next field.
/// A separate function with exclusive output slices, so the compiler knows they alias no
/// input and vectorises.
#[inline(always)]
fn sor_row(out_u: &mut [f32], out_v: &mut [f32], r: &SorRow<'_>, mask: &[f32], omega: f32) {
    let n = out_u.len();
    let (out_v, mask) = (&mut out_v[..n], &mask[..n]);
    let (wr, wl, wd, wu) = (&r.wr[..n], &r.wl[..n], &r.wd[..n], &r.wu[..n]);
    let [cu, cul, cur, cuu, cud] = r.u.map(|s| &s[..n]);
    let [cv, cvl, cvr, cvu, cvd] = r.v.map(|s| &s[..n]);
    let (i1, i2, k1, k2, m12) = (
        &r.inv1[..n],
        &r.inv2[..n],
        &r.c1[..n],
        &r.c2[..n],
        &r.a12[..n],
    );
    for x in 0..n {
        let su = wr[x] * cur[x] + wl[x] * cul[x] + wd[x] * cud[x] + wu[x] * cuu[x];
        let sv = wr[x] * cvr[x] + wl[x] * cvl[x] + wd[x] * cvd[x] + wu[x] * cvu[x];
        let nu = cu[x] + omega * ((k1[x] + su - m12[x] * cv[x]) * i1[x] - cu[x]);
        let nv = cv[x] + omega * ((k2[x] + sv - m12[x] * nu) * i2[x] - cv[x]);
        out_u[x] = cu[x] + mask[x] * (nu - cu[x]);
        out_v[x] = cv[x] + mask[x] * (nv - cv[x]);
    }
}

/// The plane's values `start + d .. end + d`: a whole-plane view shifted by `d` pixels.
#[inline(always)]
fn shifted(start: usize, end: usize, p: &Padded, d: isize) -> &[f32] {
    let (a, b) = ((start as isize + d) as usize, (end as isize + d) as usize);
    &p.data[a..b]
}

/// The linearised data terms of one row (pixels `row` of `d`) into `[a11, a12, a22, b1, b2]`.
#[inline(always)]
fn data_row(
    out: [&mut [f32]; 5],
    d: &Derivatives,
    row: std::ops::Range<usize>,
    du: &[f32],
    dv: &[f32],
    [delta2, gamma2, zeta2, eps2]: [f32; 4],
) {
    let [a11, a12, a22, b1, b2] = out;
    let n = a11.len();
    let (a12, a22, b1, b2) = (&mut a12[..n], &mut a22[..n], &mut b1[..n], &mut b2[..n]);
    let (du, dv) = (&du[..n], &dv[..n]);
    let (ix, iy, iz) = (&d.ix[row.clone()], &d.iy[row.clone()], &d.iz[row.clone()]);
    let (ixx, ixy, iyy) = (
        &d.ixx[row.clone()],
        &d.ixy[row.clone()],
        &d.iyy[row.clone()],
    );
    let (ixz, iyz) = (&d.ixz[row.clone()], &d.iyz[row]);
    let (ix, iy, iz, ixx, ixy, iyy, ixz, iyz) = (
        &ix[..n],
        &iy[..n],
        &iz[..n],
        &ixx[..n],
        &ixy[..n],
        &iyy[..n],
        &ixz[..n],
        &iyz[..n],
    );
    for x in 0..n {
        let norm = ix[x] * ix[x] + iy[x] * iy[x] + zeta2;
        let r = iz[x] + ix[x] * du[x] + iy[x] * dv[x];
        let wt = delta2 / (r * r / norm + eps2).sqrt() / norm;
        let nx = 1.0 / (ixx[x] * ixx[x] + ixy[x] * ixy[x] + zeta2);
        let ny = 1.0 / (iyy[x] * iyy[x] + ixy[x] * ixy[x] + zeta2);
        let rx = ixz[x] + ixx[x] * du[x] + ixy[x] * dv[x];
        let ry = iyz[x] + ixy[x] * du[x] + iyy[x] * dv[x];
        let wg = gamma2 / (rx * rx * nx + ry * ry * ny + eps2).sqrt();
        a11[x] = wt * ix[x] * ix[x] + zeta2 + wg * (ixx[x] * ixx[x] * nx + ixy[x] * ixy[x] * ny);
        a12[x] = wt * ix[x] * iy[x] + wg * (ixx[x] * ixy[x] * nx + ixy[x] * iyy[x] * ny);
        a22[x] = wt * iy[x] * iy[x] + zeta2 + wg * (ixy[x] * ixy[x] * nx + iyy[x] * iyy[x] * ny);
        b1[x] = -wt * iz[x] * ix[x] - wg * (ixx[x] * ixz[x] * nx + ixy[x] * iyz[x] * ny);
        b2[x] = -wt * iz[x] * iy[x] - wg * (ixy[x] * ixz[x] * nx + iyy[x] * iyz[x] * ny);
    }
}

/// A plane with a one-pixel border of zeros, so neighbour reads need no bounds branches.
struct Padded {
    w: usize,
    data: Vec<f32>,
}

impl Padded {
    fn new(w: usize, h: usize) -> Self {
        Padded {
            w,
            data: vec![0.0; (w + 2) * (h + 2)],
        }
    }

    /// Row `y` of the image shifted by `(dx, dy)` in `-1..=1`, `w` values.
    #[inline(always)]
    fn row(&self, y: usize, dx: isize, dy: isize) -> &[f32] {
        let start = ((y as isize + 1 + dy) as usize) * (self.w + 2) + (1 + dx) as usize;
        &self.data[start..start + self.w]
    }

    #[inline(always)]
    fn row_mut(&mut self, y: usize) -> &mut [f32] {
        let start = (y + 1) * (self.w + 2) + 1;
        &mut self.data[start..start + self.w]
    }
}

impl Refinement {
    /// Refines `flow` (from `a` to `b`, all the same size) in place.
    ///
    /// The increment is solved by red-black SOR (pixels of one checkerboard colour depend only
    /// on the other's), so each half-sweep is one data-parallel pass over the whole plane.
    #[inline(always)]
    pub fn refine(&self, a: &Gray, b: &Gray, flow: &mut FlowField) {
        if self.fixed_point_iterations == 0 || a.width < 2 || a.height < 2 {
            return;
        }
        let (w, h) = (a.width, a.height);
        let n = w * h;
        let d = Derivatives::new(a, b, flow);
        let (delta2, gamma2, alpha2) = (self.delta / 2.0, self.gamma / 2.0, self.alpha / 2.0);
        let (zeta2, eps2) = (ZETA * ZETA, EPSILON * EPSILON);
        let z = || vec![0.0f32; n];
        let (mut base_u, mut base_v) = (Padded::new(w, h), Padded::new(w, h));
        for y in 0..h {
            let src = &flow.uv[2 * y * w..2 * (y + 1) * w];
            for (x, uv) in src.chunks_exact(2).enumerate() {
                base_u.row_mut(y)[x] = uv[0];
                base_v.row_mut(y)[x] = uv[1];
            }
        }
        let (mut du, mut dv) = (Padded::new(w, h), Padded::new(w, h));
        let (mut a11, mut a22, mut b1, mut b2) = (z(), z(), z(), z());
        // Weight of the edge to the right of / below each pixel (zero at the last column/row).
        let (mut right, mut below) = (Padded::new(w, h), Padded::new(w, h));
        // The SOR's per-pixel constants (and the coupling term a12, which it reads as is) live
        // in padded planes too: zero on the border, so a half-sweep can run over the whole plane
        // in one pass and leave the border at zero.
        let pad = || Padded::new(w, h);
        let (mut inv1, mut inv2, mut c1, mut c2, mut a12) = (pad(), pad(), pad(), pad(), pad());
        let mut colour_masks = [pad(), pad()];
        for (c, mask) in colour_masks.iter_mut().enumerate() {
            for y in 0..h {
                for (x, m) in mask.row_mut(y).iter_mut().enumerate() {
                    *m = ((x + y) % 2 == c) as u8 as f32;
                }
            }
        }
        let plane = (w + 2) * (h + 2);
        let (mut tmp_u, mut tmp_v) = (vec![0.0f32; plane], vec![0.0f32; plane]);
        let mut wrow = vec![0.0f32; w];
        for _ in 0..self.fixed_point_iterations {
            // Data terms, linearised around the current increment.
            for y in 0..h {
                let row = y * w..(y + 1) * w;
                data_row(
                    [
                        &mut a11[row.clone()],
                        a12.row_mut(y),
                        &mut a22[row.clone()],
                        &mut b1[row.clone()],
                        &mut b2[row.clone()],
                    ],
                    &d,
                    row,
                    du.row(y, 0, 0),
                    dv.row(y, 0, 0),
                    [delta2, gamma2, zeta2, eps2],
                );
            }
            // Smoothness weights from forward differences of the current field.
            for y in 0..h {
                let last_row = y + 1 == h;
                {
                    let (bu, bv, cu, cv) = (
                        base_u.row(y, 0, 0),
                        base_v.row(y, 0, 0),
                        du.row(y, 0, 0),
                        dv.row(y, 0, 0),
                    );
                    let (bur, bvr, cur, cvr) = (
                        base_u.row(y, 1, 0),
                        base_v.row(y, 1, 0),
                        du.row(y, 1, 0),
                        dv.row(y, 1, 0),
                    );
                    let (bud, bvd, cud, cvd) = (
                        base_u.row(y, 0, 1),
                        base_v.row(y, 0, 1),
                        du.row(y, 0, 1),
                        dv.row(y, 0, 1),
                    );
                    // The last column has no right neighbour and the last row none below:
                    // their differences are zero. Multiplying by these flags (rather than
                    // branching per pixel) keeps the loop one vector pass.
                    let has_below = (!last_row) as u8 as f32;
                    let wrow = &mut wrow[..w];
                    let [bu, bv, cu, cv, bur, bvr, cur, cvr, bud, bvd, cud, cvd] =
                        [bu, bv, cu, cv, bur, bvr, cur, cvr, bud, bvd, cud, cvd].map(|r| &r[..w]);
                    for x in 0..w {
                        let has_right = (x + 1 < w) as u8 as f32;
                        let (u, v) = (bu[x] + cu[x], bv[x] + cv[x]);
                        let (ux, vx) = (bur[x] + cur[x] - u, bvr[x] + cvr[x] - v);
                        let (uy, vy) = (bud[x] + cud[x] - u, bvd[x] + cvd[x] - v);
                        let horizontal = has_right * (ux * ux + vx * vx);
                        let vertical = has_below * (uy * uy + vy * vy);
                        wrow[x] = alpha2 / (horizontal + vertical + eps2).sqrt();
                    }
                }
                let r = right.row_mut(y);
                r.copy_from_slice(&wrow);
                r[w - 1] = 0.0;
                let bl = below.row_mut(y);
                if last_row {
                    bl.fill(0.0);
                } else {
                    bl.copy_from_slice(&wrow);
                }
            }
            // Per-pixel constants of this linearisation: the inverse diagonals, and the
            // right-hand sides' share that does not change during the sweeps.
            for y in 0..h {
                let (wr, wl, wd, wu) = (
                    right.row(y, 0, 0),
                    right.row(y, -1, 0),
                    below.row(y, 0, 0),
                    below.row(y, 0, -1),
                );
                let (bu, bv) = (base_u.row(y, 0, 0), base_v.row(y, 0, 0));
                let (bul, bur, buu, bud) = (
                    base_u.row(y, -1, 0),
                    base_u.row(y, 1, 0),
                    base_u.row(y, 0, -1),
                    base_u.row(y, 0, 1),
                );
                let (bvl, bvr, bvu, bvd) = (
                    base_v.row(y, -1, 0),
                    base_v.row(y, 1, 0),
                    base_v.row(y, 0, -1),
                    base_v.row(y, 0, 1),
                );
                let row = y * w..(y + 1) * w;
                let (a11, a22, b1, b2) = (
                    &a11[row.clone()],
                    &a22[row.clone()],
                    &b1[row.clone()],
                    &b2[row],
                );
                let (i1, i2) = (inv1.row_mut(y), inv2.row_mut(y));
                for x in 0..w {
                    let s = wr[x] + wl[x] + wd[x] + wu[x];
                    i1[x] = 1.0 / (a11[x] + s);
                    i2[x] = 1.0 / (a22[x] + s);
                }
                let k1 = c1.row_mut(y);
                for x in 0..w {
                    let s = wr[x] + wl[x] + wd[x] + wu[x];
                    k1[x] =
                        b1[x] + wr[x] * bur[x] + wl[x] * bul[x] + wd[x] * bud[x] + wu[x] * buu[x]
                            - s * bu[x];
                }
                let k2 = c2.row_mut(y);
                for x in 0..w {
                    let s = wr[x] + wl[x] + wd[x] + wu[x];
                    k2[x] =
                        b2[x] + wr[x] * bvr[x] + wl[x] * bvl[x] + wd[x] * bvd[x] + wu[x] * bvu[x]
                            - s * bv[x];
                }
            }
            // Red-black SOR: every pixel's update from the current field, of which only this
            // colour's pixels keep theirs, into `tmp`; one pass over the whole padded plane.
            let (start, end, pw) = (w + 2, (w + 2) * (h + 1), w + 2);
            for _ in 0..self.sor_iterations {
                for mask in &colour_masks {
                    let pwi = pw as isize;
                    sor_row(
                        &mut tmp_u[start..end],
                        &mut tmp_v[start..end],
                        &SorRow {
                            wr: shifted(start, end, &right, 0),
                            wl: shifted(start, end, &right, -1),
                            wd: shifted(start, end, &below, 0),
                            wu: shifted(start, end, &below, -pwi),
                            u: [0, -1, 1, -pwi, pwi].map(|d| shifted(start, end, &du, d)),
                            v: [0, -1, 1, -pwi, pwi].map(|d| shifted(start, end, &dv, d)),
                            inv1: shifted(start, end, &inv1, 0),
                            inv2: shifted(start, end, &inv2, 0),
                            c1: shifted(start, end, &c1, 0),
                            c2: shifted(start, end, &c2, 0),
                            a12: shifted(start, end, &a12, 0),
                        },
                        &mask.data[start..end],
                        self.omega,
                    );
                    // `tmp` now holds the whole next field (its border stays zero, as it is
                    // never written): it becomes the field, and the old field the scratch.
                    std::mem::swap(&mut du.data, &mut tmp_u);
                    std::mem::swap(&mut dv.data, &mut tmp_v);
                }
            }
        }
        for y in 0..h {
            let (bu, bv, cu, cv) = (
                base_u.row(y, 0, 0),
                base_v.row(y, 0, 0),
                du.row(y, 0, 0),
                dv.row(y, 0, 0),
            );
            for x in 0..w {
                let i = y * w + x;
                flow.uv[2 * i] = bu[x] + cu[x];
                flow.uv[2 * i + 1] = bv[x] + cv[x];
            }
        }
    }
}
