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
        for &y0 in &ys {
            for &x0 in &xs {
                let c = 2 * ((y0 + p / 2).min(h - 1) * w + (x0 + p / 2).min(w - 1));
                let (mut u, mut v) = (init.uv[c], init.uv[c + 1]);
                // Mean-normalised template gradients and the 2x2 Hessian.
                let (mut gxm, mut gym) = (0.0f32, 0.0f32);
                for y in y0..y0 + p {
                    for x in x0..x0 + p {
                        gxm += gx[y * w + x];
                        gym += gy[y * w + x];
                    }
                }
                gxm /= n;
                gym /= n;
                let (mut hxx, mut hxy, mut hyy) = (0.0f32, 0.0f32, 0.0f32);
                for y in y0..y0 + p {
                    for x in x0..x0 + p {
                        let (dx, dy) = (gx[y * w + x] - gxm, gy[y * w + x] - gym);
                        hxx += dx * dx;
                        hxy += dx * dy;
                        hyy += dy * dy;
                    }
                }
                let det = hxx * hyy - hxy * hxy;
                let inside = |x: usize, y: usize, u: f32, v: f32| {
                    let (sx, sy) = (x as f32 + u, y as f32 + v);
                    sx >= 0.0 && sy >= 0.0 && sx <= (w - 1) as f32 && sy <= (h - 1) as f32
                };
                // Mean-normalised SSD over the samples that land inside `b`, per sample (a
                // match pushed out of the image is not rewarded for seeing fewer pixels).
                let cost = |u: f32, v: f32| -> f32 {
                    let (mut m, mut t, mut k) = (0.0, 0.0, 0.0f32);
                    for y in y0..y0 + p {
                        for x in x0..x0 + p {
                            if inside(x, y, u, v) {
                                m += b.sample(x as f32 + u, y as f32 + v);
                                t += a.data[y * w + x];
                                k += 1.0;
                            }
                        }
                    }
                    if k < n * MIN_INSIDE {
                        return f32::INFINITY;
                    }
                    let (m, t) = (m / k, t / k);
                    let mut e = 0.0;
                    for y in y0..y0 + p {
                        for x in x0..x0 + p {
                            if inside(x, y, u, v) {
                                let r = (b.sample(x as f32 + u, y as f32 + v) - m)
                                    - (a.data[y * w + x] - t);
                                e += r * r;
                            }
                        }
                    }
                    e / k
                };
                if det > MIN_DET * n * n {
                    let start = (u, v, cost(u, v));
                    for _ in 0..self.iterations {
                        let (mut m, mut t, mut k) = (0.0, 0.0, 0.0f32);
                        for y in y0..y0 + p {
                            for x in x0..x0 + p {
                                if inside(x, y, u, v) {
                                    m += b.sample(x as f32 + u, y as f32 + v);
                                    t += a.data[y * w + x];
                                    k += 1.0;
                                }
                            }
                        }
                        if k < n * MIN_INSIDE {
                            break;
                        }
                        let (m, t) = (m / k, t / k);
                        let (mut bx, mut by) = (0.0f32, 0.0f32);
                        for y in y0..y0 + p {
                            for x in x0..x0 + p {
                                if inside(x, y, u, v) {
                                    let r = (b.sample(x as f32 + u, y as f32 + v) - m)
                                        - (a.data[y * w + x] - t);
                                    bx += (gx[y * w + x] - gxm) * r;
                                    by += (gy[y * w + x] - gym) * r;
                                }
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
                    if cost(u, v) > start.2 {
                        u = start.0;
                        v = start.1;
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
            for y in y0..y0 + p {
                for x in x0..x0 + p {
                    let (sx, sy) = (x as f32 + u, y as f32 + v);
                    let out = sx < 0.0 || sy < 0.0 || sx > (w - 1) as f32 || sy > (h - 1) as f32;
                    let d = (b.sample(sx, sy) - a.data[y * w + x]).abs();
                    let wt = if out {
                        OUTSIDE_WEIGHT
                    } else {
                        1.0 / d.max(1.0)
                    };
                    acc[2 * (y * w + x)] += wt * u;
                    acc[2 * (y * w + x) + 1] += wt * v;
                    wsum[y * w + x] += wt;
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

/// Upsamples a coarse field to `w` x `h`, doubling its values.
fn upsample(f: &FlowField, w: usize, h: usize) -> FlowField {
    let (sx, sy) = (w as f32 / f.width as f32, h as f32 / f.height as f32);
    let mut out = FlowField::zeros(w, h);
    for y in 0..h {
        let yy = (((y as f32 + 0.5) / sy) as usize).min(f.height - 1);
        for x in 0..w {
            let xx = (((x as f32 + 0.5) / sx) as usize).min(f.width - 1);
            out.uv[2 * (y * w + x)] = f.uv[2 * (yy * f.width + xx)] * sx;
            out.uv[2 * (y * w + x) + 1] = f.uv[2 * (yy * f.width + xx) + 1] * sy;
        }
    }
    out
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
                flow = upsample(&flow, la.width, la.height);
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
