//! DIS, Dense Inverse Search (Kroeger et al., ECCV 2016): coarse-to-fine, at each level a grid
//! of patches finds its displacement by inverse-compositional Gauss-Newton on mean-normalised
//! intensities, then patches are densified into a per-pixel field weighted by how well each
//! explains the pixel. Tuned for robot frames of 64 to 256 px: the pyramid goes down to a
//! coarsest level about [`COARSEST_SIDE`] pixels across (OpenCV's automatic choice stops far
//! sooner on small frames) and runs to full resolution.

use super::{FlowEstimator, FlowField, Gray};

/// Patch side (pixels), as DIS's default 8.
pub const PATCH: usize = 8;
/// Distance between patch origins: half a patch (DIS's overlap 0.5).
pub const STRIDE: usize = 4;
/// Gauss-Newton iterations per patch.
pub const ITERATIONS: usize = 16;
/// The pyramid stops once the smaller side would drop below this.
pub const COARSEST_SIDE: usize = 16;
/// Smallest Hessian determinant treated as texture; flatter patches keep their initial flow,
/// which is what keeps a uniform background at zero flow.
const MIN_DET: f32 = 1e-3;
/// A patch match needs at least this share of its samples inside the second image.
const MIN_INSIDE: f32 = 0.5;
/// Densification weight of a patch that sends a pixel outside the second image: small, so
/// patches that can see the pixel's match decide, but non-zero, so every pixel gets a flow.
const OUTSIDE_WEIGHT: f32 = 1e-3;

/// The DIS estimator with its parameters.
#[derive(Debug, Clone)]
pub struct Dis {
    pub patch: usize,
    pub stride: usize,
    pub iterations: usize,
}

impl Default for Dis {
    fn default() -> Self {
        Dis {
            patch: PATCH,
            stride: STRIDE,
            iterations: ITERATIONS,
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

/// Samples `b` at the patch `(x0, y0)` shifted by `(u, v)` into `out`, marking in `valid` the
/// samples that land inside `b`; returns how many do. One bilinear weight set serves the whole
/// patch (the shift is the same for every pixel), and a patch fully inside takes a branch-free
/// path.
fn warp(
    b: &Gray,
    x0: usize,
    y0: usize,
    p: usize,
    u: f32,
    v: f32,
    out: &mut [f32],
    valid: &mut [bool],
) -> usize {
    let (w, h) = (b.width, b.height);
    let (fx, fy) = (u.floor(), v.floor());
    let (ax, ay) = (u - fx, v - fy);
    let (ix, iy) = (x0 as i64 + fx as i64, y0 as i64 + fy as i64);
    if ix >= 0 && iy >= 0 && ix + (p as i64) < w as i64 && iy + (p as i64) < h as i64 {
        let (w00, w10, w01, w11) = (
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        );
        let (ix, iy) = (ix as usize, iy as usize);
        for r in 0..p {
            let top = &b.data[(iy + r) * w + ix..(iy + r) * w + ix + p + 1];
            let bottom = &b.data[(iy + r + 1) * w + ix..(iy + r + 1) * w + ix + p + 1];
            let o = &mut out[r * p..(r + 1) * p];
            for c in 0..p {
                o[c] = w00 * top[c] + w10 * top[c + 1] + w01 * bottom[c] + w11 * bottom[c + 1];
            }
        }
        valid.iter_mut().for_each(|x| *x = true);
        return p * p;
    }
    let mut k = 0;
    for r in 0..p {
        for c in 0..p {
            let (sx, sy) = ((x0 + c) as f32 + u, (y0 + r) as f32 + v);
            let inside = sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32;
            valid[r * p + c] = inside;
            out[r * p + c] = b.sample(sx, sy);
            k += inside as usize;
        }
    }
    k
}

/// Mean-normalised SSD per valid sample between a template and a warped patch, or `None`
/// when too few samples are valid.
fn match_cost(t: &[f32], warped: &[f32], valid: &[bool], k: usize) -> Option<(f32, f32, f32)> {
    if (k as f32) < t.len() as f32 * MIN_INSIDE {
        return None;
    }
    let (mut mb, mut mt) = (0.0f32, 0.0f32);
    for i in 0..t.len() {
        if valid[i] {
            mb += warped[i];
            mt += t[i];
        }
    }
    let (mb, mt) = (mb / k as f32, mt / k as f32);
    let mut e = 0.0;
    for i in 0..t.len() {
        if valid[i] {
            let r = (warped[i] - mb) - (t[i] - mt);
            e += r * r;
        }
    }
    Some((e / k as f32, mb, mt))
}

impl Dis {
    /// One pyramid level: refine `init` (a dense field at this level) and densify.
    fn level(&self, a: &Gray, b: &Gray, init: &FlowField) -> FlowField {
        let (w, h) = (a.width, a.height);
        let p = self.patch.min(w).min(h);
        let (gx, gy) = gradients(a);
        let xs = origins(w, p, self.stride);
        let ys = origins(h, p, self.stride);
        let n = (p * p) as f32;
        let mut patches = Vec::with_capacity(xs.len() * ys.len());
        let (mut t, mut tgx, mut tgy) = (
            vec![0.0f32; p * p],
            vec![0.0f32; p * p],
            vec![0.0f32; p * p],
        );
        let (mut warped, mut valid) = (vec![0.0f32; p * p], vec![false; p * p]);
        for &y0 in &ys {
            for &x0 in &xs {
                let c = 2 * ((y0 + p / 2).min(h - 1) * w + (x0 + p / 2).min(w - 1));
                let (mut u, mut v) = (init.uv[c], init.uv[c + 1]);
                // Template and its mean-normalised gradients; the 2x2 Hessian.
                for r in 0..p {
                    for q in 0..p {
                        let i = (y0 + r) * w + x0 + q;
                        t[r * p + q] = a.data[i];
                        tgx[r * p + q] = gx[i];
                        tgy[r * p + q] = gy[i];
                    }
                }
                let gxm = tgx.iter().sum::<f32>() / n;
                let gym = tgy.iter().sum::<f32>() / n;
                tgx.iter_mut().for_each(|g| *g -= gxm);
                tgy.iter_mut().for_each(|g| *g -= gym);
                let (mut hxx, mut hxy, mut hyy) = (0.0f32, 0.0f32, 0.0f32);
                for i in 0..p * p {
                    hxx += tgx[i] * tgx[i];
                    hxy += tgx[i] * tgy[i];
                    hyy += tgy[i] * tgy[i];
                }
                let det = hxx * hyy - hxy * hxy;
                if det > MIN_DET * n * n {
                    let (u0, v0) = (u, v);
                    let mut start = None;
                    for _ in 0..self.iterations {
                        let k = warp(b, x0, y0, p, u, v, &mut warped, &mut valid);
                        let Some((e, mb, mt)) = match_cost(&t, &warped, &valid, k) else {
                            break;
                        };
                        start.get_or_insert(e);
                        let (mut bx, mut by) = (0.0f32, 0.0f32);
                        for i in 0..p * p {
                            if valid[i] {
                                let r = (warped[i] - mb) - (t[i] - mt);
                                bx += tgx[i] * r;
                                by += tgy[i] * r;
                            }
                        }
                        let du = (hyy * bx - hxy * by) / det;
                        let dv = (hxx * by - hxy * bx) / det;
                        u -= du;
                        v -= dv;
                        if du * du + dv * dv < 1e-4 {
                            break;
                        }
                    }
                    // Keep the initial guess when the search made the match worse.
                    let k = warp(b, x0, y0, p, u, v, &mut warped, &mut valid);
                    let end = match_cost(&t, &warped, &valid, k)
                        .map(|c| c.0)
                        .unwrap_or(f32::INFINITY);
                    if end > start.unwrap_or(f32::INFINITY) {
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
            warp(b, x0, y0, p, u, v, &mut warped, &mut valid);
            for r in 0..p {
                for q in 0..p {
                    let i = (y0 + r) * w + x0 + q;
                    let j = r * p + q;
                    let wt = if valid[j] {
                        1.0 / (warped[j] - a.data[i]).abs().max(1.0)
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
}

impl FlowEstimator for Dis {
    fn name(&self) -> &str {
        "dis"
    }

    fn estimate(&self, a: &Gray, b: &Gray) -> FlowField {
        let mut pa = vec![a.clone()];
        let mut pb = vec![b.clone()];
        while pa
            .last()
            .expect("level")
            .width
            .min(pa.last().expect("level").height)
            / 2
            >= COARSEST_SIDE
        {
            let (na, nb) = (
                pa.last().expect("level").half(),
                pb.last().expect("level").half(),
            );
            pa.push(na);
            pb.push(nb);
        }
        let top = pa.last().expect("level");
        let mut flow = FlowField::zeros(top.width, top.height);
        for (la, lb) in pa.iter().zip(&pb).rev() {
            if flow.width != la.width || flow.height != la.height {
                flow = flow.resized(la.width, la.height);
            }
            flow = self.level(la, lb, &flow);
        }
        flow
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
            eprintln!(
                "translation ({dx}, {dy}): EPE {epe:.3}, where the match exists {inner_epe:.3}"
            );
            assert!(
                inner_epe < 0.3,
                "translation ({dx}, {dy}): EPE {inner_epe} where the match exists"
            );
            assert!(epe < 1.5, "translation ({dx}, {dy}): EPE {epe} overall");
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
