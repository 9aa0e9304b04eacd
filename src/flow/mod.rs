//! Dense optical flow: the field type, the estimator trait, DIS (Dense Inverse Search), `.flo`
//! files and the Middlebury visualisation.

pub mod color;
pub mod dis;
pub mod eval;
pub mod flo;
pub mod pool;
pub mod variational;
pub mod vis;

/// A dense flow field: `uv[2 * (y * width + x)]` is u (x displacement, pixels), the next v.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowField {
    pub width: usize,
    pub height: usize,
    pub uv: Vec<f32>,
}

impl FlowField {
    /// A zero field.
    pub fn zeros(width: usize, height: usize) -> Self {
        FlowField {
            width,
            height,
            uv: vec![0.0; width * height * 2],
        }
    }

    /// Mean end-point error against `truth`, over pixels whose truth is known.
    pub fn mean_epe(&self, truth: &FlowField) -> f64 {
        let (mut sum, mut n) = (0.0f64, 0usize);
        for (a, b) in self.uv.chunks_exact(2).zip(truth.uv.chunks_exact(2)) {
            if b[0].abs() >= flo::UNKNOWN_FLOW || b[1].abs() >= flo::UNKNOWN_FLOW {
                continue;
            }
            sum += (((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)) as f64).sqrt();
            n += 1;
        }
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }

    /// The field resampled bilinearly (pixel centres aligned, borders replicated) to `w` x `h`,
    /// values scaled to the new pixel size. A sample touching an unknown value is unknown.
    pub fn resized(&self, w: usize, h: usize) -> FlowField {
        let (sx, sy) = (w as f32 / self.width as f32, h as f32 / self.height as f32);
        let xt = resample_taps(w, self.width);
        let yt = resample_taps(h, self.height);
        let mut out = FlowField::zeros(w, h);
        let known = |u: f32| u.abs() < flo::UNKNOWN_FLOW;
        // Estimates never hold unknown values; only ground truth pays for the tap checks.
        // A fold, not `all`: no early exit, so it vectorises.
        let all_known = self.uv.iter().fold(true, |k, &u| k & known(u));
        if all_known {
            // Each source row interpolated along x once (a row serves several output rows),
            // then output rows interpolated along y in one vector pass: the same arithmetic,
            // in the same order, as the per-sample path below.
            let rows: Vec<Vec<f32>> = (0..self.height)
                .map(|y| {
                    let r = &self.uv[2 * y * self.width..2 * (y + 1) * self.width];
                    xt.iter()
                        .flat_map(|&(x0, x1, fx)| {
                            [0, 1].map(|c| r[2 * x0 + c] + fx * (r[2 * x1 + c] - r[2 * x0 + c]))
                        })
                        .collect()
                })
                .collect();
            let scale: Vec<f32> = (0..2 * w)
                .map(|i| if i % 2 == 0 { sx } else { sy })
                .collect();
            for (y, &(y0, y1, fy)) in yt.iter().enumerate() {
                let (top, bottom) = (&rows[y0][..2 * w], &rows[y1][..2 * w]);
                let row = &mut out.uv[2 * y * w..2 * (y + 1) * w];
                for (i, o) in row.iter_mut().enumerate() {
                    *o = (top[i] + fy * (bottom[i] - top[i])) * scale[i];
                }
            }
            return out;
        }
        for (y, &(y0, y1, fy)) in yt.iter().enumerate() {
            let (r0, r1) = (
                &self.uv[2 * y0 * self.width..],
                &self.uv[2 * y1 * self.width..],
            );
            let row = &mut out.uv[2 * y * w..2 * (y + 1) * w];
            for (o, &(x0, x1, fx)) in row.chunks_exact_mut(2).zip(&xt) {
                for c in 0..2 {
                    let taps = [
                        r0[2 * x0 + c],
                        r0[2 * x1 + c],
                        r1[2 * x0 + c],
                        r1[2 * x1 + c],
                    ];
                    let top = taps[0] + fx * (taps[1] - taps[0]);
                    let bottom = taps[2] + fx * (taps[3] - taps[2]);
                    o[c] = (top + fy * (bottom - top)) * if c == 0 { sx } else { sy };
                }
                // Unknown truth stays unknown: any tap that carries weight marks the sample.
                let tap = |r: &[f32], x: usize, wt: f32| {
                    wt > 0.0 && (!known(r[2 * x]) || !known(r[2 * x + 1]))
                };
                if tap(r0, x0, (1.0 - fx) * (1.0 - fy))
                    || tap(r0, x1, fx * (1.0 - fy))
                    || tap(r1, x0, (1.0 - fx) * fy)
                    || tap(r1, x1, fx * fy)
                {
                    o.fill(UNKNOWN_VALUE);
                }
            }
        }
        out
    }
}

/// For each of `dst` samples over `src` pixels (centres aligned, borders replicated): the
/// two source indices and the weight of the second.
fn resample_taps(dst: usize, src: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|d| {
            let s = ((d as f32 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f32);
            // Non-negative after the clamp, so truncation is the floor.
            let i0 = s as usize;
            (i0, (i0 + 1).min(src - 1), s - i0 as f32)
        })
        .collect()
}

/// What [`FlowField::resized`] writes where the flow is unknown (above [`flo::UNKNOWN_FLOW`],
/// as the Middlebury format's own unknown marker is).
const UNKNOWN_VALUE: f32 = 1e10;

/// A grayscale image with float intensities in `[0, 255]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Gray {
    /// Luma (Rec. 601) of interleaved RGB bytes.
    pub fn from_rgb(rgb: &[u8], width: usize, height: usize) -> Self {
        let data = rgb
            .chunks_exact(3)
            .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
            .collect();
        Gray {
            width,
            height,
            data,
        }
    }

    #[inline(always)]
    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Bilinear sample with clamping at the borders.
    #[inline(always)]
    pub fn sample(&self, x: f32, y: f32) -> f32 {
        let x = x.clamp(0.0, (self.width - 1) as f32);
        let y = y.clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x1, y0) * fx;
        let bottom = self.at(x0, y1) * (1.0 - fx) + self.at(x1, y1) * fx;
        top * (1.0 - fy) + bottom * fy
    }

    /// Resampled to `w` x `h`: area averaging along an axis that shrinks (every source pixel
    /// counts by how much of it an output pixel covers, as OpenCV's `INTER_AREA`), bilinear
    /// along one that grows.
    pub fn resampled(&self, w: usize, h: usize) -> Gray {
        if (w, h) == (self.width, self.height) {
            return self.clone();
        }
        let xw = axis_weights(self.width, w);
        let yw = axis_weights(self.height, h);
        let mut rows = vec![0.0f32; w * self.height];
        for y in 0..self.height {
            let src = &self.data[y * self.width..(y + 1) * self.width];
            for (x, taps) in xw.iter().enumerate() {
                rows[y * w + x] = taps.iter().map(|&(i, wt)| wt * src[i]).sum();
            }
        }
        let mut data = vec![0.0f32; w * h];
        for (y, taps) in yw.iter().enumerate() {
            let out = &mut data[y * w..(y + 1) * w];
            for &(i, wt) in taps {
                let src = &rows[i * w..(i + 1) * w];
                out.iter_mut().zip(src).for_each(|(o, s)| *o += wt * s);
            }
        }
        Gray {
            width: w,
            height: h,
            data,
        }
    }

    /// Half resolution by 2x2 averaging (odd edges clamped).
    pub fn half(&self) -> Gray {
        let (w, h) = (self.width.div_ceil(2), self.height.div_ceil(2));
        let mut data = Vec::with_capacity(w * h);
        // Whole rows and pairs of columns, the odd last column apart, so the loop vectorises
        // (per-pixel `at` calls with clamped indices did not: 10% of the `fast` preset's time).
        let pairs = self.width / 2;
        for y in 0..h {
            let (y0, y1) = (2 * y, (2 * y + 1).min(self.height - 1));
            let top = &self.data[y0 * self.width..(y0 + 1) * self.width];
            let bottom = &self.data[y1 * self.width..(y1 + 1) * self.width];
            data.extend(
                top.chunks_exact(2)
                    .zip(bottom.chunks_exact(2))
                    .map(|(t, b)| 0.25 * (t[0] + t[1] + b[0] + b[1])),
            );
            if w > pairs {
                let x = self.width - 1;
                data.push(0.25 * (top[x] + top[x] + bottom[x] + bottom[x]));
            }
        }
        Gray {
            width: w,
            height: h,
            data,
        }
    }
}

/// For each of `dst` output pixels along an axis of `src` pixels, the source pixels and weights
/// (summing to 1) that make it: the covered share of each source pixel when shrinking, the two
/// bilinear neighbours (centres aligned) when growing.
fn axis_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    if dst >= src {
        return resample_taps(dst, src)
            .into_iter()
            .map(|(i0, i1, f)| vec![(i0, 1.0 - f), (i1, f)])
            .collect();
    }
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let (start, end) = (d as f64 * scale, (d + 1) as f64 * scale);
            let mut taps = Vec::new();
            let mut i = start.floor() as usize;
            while (i as f64) < end && i < src {
                let cover = (end.min(i as f64 + 1.0) - start.max(i as f64)) / scale;
                if cover > 0.0 {
                    taps.push((i, cover as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

/// An optical-flow estimator: a learned one can sit behind the same trait.
pub trait FlowEstimator: Sync {
    /// Name for reports.
    fn name(&self) -> &str;
    /// Every parameter that changes the estimates, as text: what the flow stage hashes to
    /// decide that stored flows are out of date, and records in each file.
    fn config(&self) -> String;
    /// Flow from `a` to `b` (same size), in pixels of that size.
    fn estimate(&self, a: &Gray, b: &Gray) -> FlowField;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_averages_each_2x2_block_and_clamps_odd_edges() {
        for (w, h) in [(5usize, 3usize), (4, 4), (1, 1), (6, 1), (1, 7)] {
            let img = Gray {
                width: w,
                height: h,
                data: (0..w * h).map(|i| (i * 37 % 101) as f32 * 0.5).collect(),
            };
            let half = img.half();
            assert_eq!((half.width, half.height), (w.div_ceil(2), h.div_ceil(2)));
            for y in 0..half.height {
                for x in 0..half.width {
                    let (x0, y0) = (2 * x, 2 * y);
                    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                    let want =
                        0.25 * (img.at(x0, y0) + img.at(x1, y0) + img.at(x0, y1) + img.at(x1, y1));
                    assert_eq!(
                        half.at(x, y).to_bits(),
                        want.to_bits(),
                        "{w}x{h} at ({x}, {y})"
                    );
                }
            }
        }
    }
}
