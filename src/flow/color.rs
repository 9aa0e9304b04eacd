//! Flow that sees colour: a picture as luma and two opponent-colour planes, the estimator run
//! on each, and per pixel the candidate field that best explains the picture in all three.
//!
//! Why: a luma-only estimator loses an object whose edges are mostly chromatic. On peg world's
//! `textured` scene (an orange nut over brown grain of similar luma, `flowret bench scenes`)
//! OpenCV's DIS on luma moves the nut at 0.05 of its true speed, on the CIE b* plane at 0.86;
//! on the demo's own scene luma gives 0.54 and the blue plane 0.96. No single plane suits both
//! (b* gives 0.32 on the demo's scene), so every plane is searched and the fields are fused.
//! Fusion by photometric error is how DIS itself densifies its patches, and how FusionFlow
//! (Lempitsky et al., CVPR 2008) merges candidate fields.

use super::{FlowEstimator, FlowField, Gray};

/// Side of the window a candidate's error is summed over: DIS's patch side
/// ([`super::dis::PATCH`]), the scale at which each candidate was matched, so a pixel is
/// judged by the same support its flow was found from.
pub const FUSION_WINDOW: usize = super::dis::PATCH;

/// A chroma candidate replaces the luma one only where its window error is below this share of
/// luma's. Sensor noise lets every plane's search fit noise a little; without a margin the
/// fusion picks those fits. Measured with OpenCV's DIS on peg world's `lighting` scene (sensor
/// noise of 6 levels): mean flow on the static table 0.83 px on luma, 1.07 px fused with no
/// margin, 0.88 px with 0.8; the nut's speed is recovered either way (0.63 -> 0.75 / 0.80 of its
/// true speed).
pub const CHROMA_MARGIN: f32 = 0.8;

/// Offset that keeps the opponent planes inside `[0, 255]` like luma (each opponent value of
/// 8-bit RGB lies within +-128 after its normalisation).
const CHROMA_OFFSET: f32 = 128.0;

crate::choice_enum! {
    /// What of a picture the flow estimator sees.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum ColorMode {
        /// Luma only (Rec. 601), one search per pair.
        Luma = "luma",
        /// Luma and two opponent-colour planes, one search each, fused per pixel by the error
        /// of each field's warp in all three planes.
        Fuse = "fuse",
    }
    default Luma;
}

/// A picture as the estimator sees it: luma, and for [`ColorMode::Fuse`] the two opponent
/// planes `(R - G) / sqrt 2` and `(R + G - 2B) / sqrt 6` (orthonormal to each other and to
/// grey, so a change of brightness moves neither), each offset by 128.
#[derive(Debug, Clone, PartialEq)]
pub struct Planes {
    pub luma: Gray,
    pub chroma: Option<[Gray; 2]>,
}

impl Planes {
    /// The planes `mode` needs of interleaved RGB bytes.
    pub fn from_rgb(rgb: &[u8], width: usize, height: usize, mode: ColorMode) -> Self {
        let luma = Gray::from_rgb(rgb, width, height);
        let chroma = (mode == ColorMode::Fuse).then(|| {
            let plane = |f: fn(f32, f32, f32) -> f32| Gray {
                width,
                height,
                data: rgb
                    .chunks_exact(3)
                    .map(|p| f(p[0] as f32, p[1] as f32, p[2] as f32) + CHROMA_OFFSET)
                    .collect(),
            };
            [
                plane(|r, g, _| (r - g) * std::f32::consts::FRAC_1_SQRT_2),
                plane(|r, g, b| (r + g - 2.0 * b) / 6f32.sqrt()),
            ]
        });
        Planes { luma, chroma }
    }

    /// The planes of a decoded picture, each resized to `size` (width, height) by
    /// [`Gray::resampled`] (area averaging where it shrinks).
    pub fn from_image(
        img: &image::DynamicImage,
        size: Option<(usize, usize)>,
        mode: ColorMode,
    ) -> Self {
        let rgb = img.to_rgb8();
        let p = Planes::from_rgb(
            rgb.as_raw(),
            rgb.width() as usize,
            rgb.height() as usize,
            mode,
        );
        match size {
            Some((w, h)) => Planes {
                luma: p.luma.resampled(w, h),
                chroma: p
                    .chroma
                    .map(|[a, b]| [a.resampled(w, h), b.resampled(w, h)]),
            },
            None => p,
        }
    }

    /// Every plane, luma first.
    fn all(&self) -> impl Iterator<Item = &Gray> {
        std::iter::once(&self.luma).chain(self.chroma.iter().flatten())
    }
}

/// Flow from `a` to `b`: `estimator` on luma alone when the planes carry no chroma; otherwise on
/// every plane, fused by [`fuse`]. Deterministic: the same planes give the same bytes.
pub fn estimate<E: FlowEstimator + ?Sized>(estimator: &E, a: &Planes, b: &Planes) -> FlowField {
    match (&a.chroma, &b.chroma) {
        (Some(_), Some(_)) => {
            let candidates: Vec<FlowField> = a
                .all()
                .zip(b.all())
                .map(|(pa, pb)| estimator.estimate(pa, pb))
                .collect();
            fuse(a, b, candidates)
        }
        _ => estimator.estimate(&a.luma, &b.luma),
    }
}

/// Per pixel, the candidate (the first is luma's) whose warp of `b` explains `a` best over the
/// [`FUSION_WINDOW`] around it: the squared difference summed over every plane and the window;
/// a later candidate wins only below [`CHROMA_MARGIN`] of the first's error, and ties keep the
/// earlier one.
pub fn fuse(a: &Planes, b: &Planes, mut candidates: Vec<FlowField>) -> FlowField {
    let (w, h) = (a.luma.width, a.luma.height);
    if candidates.len() < 2 {
        return candidates.pop().unwrap_or_else(|| FlowField::zeros(w, h));
    }
    let errors: Vec<Vec<f32>> = candidates
        .iter()
        .map(|f| box_sum(&warp_error(a, b, f), w, h, FUSION_WINDOW))
        .collect();
    let mut out = candidates[0].clone();
    for i in 0..w * h {
        let mut best = (0usize, errors[0][i]);
        for (c, e) in errors.iter().enumerate().skip(1) {
            if e[i] < CHROMA_MARGIN * errors[0][i] && e[i] < best.1 {
                best = (c, e[i]);
            }
        }
        if best.0 > 0 {
            out.uv[2 * i..2 * i + 2].copy_from_slice(&candidates[best.0].uv[2 * i..2 * i + 2]);
        }
    }
    out
}

/// Per pixel, the squared difference between `a` and `b` sampled where `flow` sends the pixel,
/// summed over the planes.
fn warp_error(a: &Planes, b: &Planes, flow: &FlowField) -> Vec<f32> {
    let (w, h) = (a.luma.width, a.luma.height);
    let mut err = vec![0.0f32; w * h];
    for (pa, pb) in a.all().zip(b.all()) {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let (u, v) = (flow.uv[2 * i], flow.uv[2 * i + 1]);
                let d = pa.data[i] - pb.sample(x as f32 + u, y as f32 + v);
                err[i] += d * d;
            }
        }
    }
    err
}

/// Sums of `values` (`w` x `h`) over the `side` x `side` window centred on each pixel (one
/// more row and column after the centre than before it for an even side), clipped at the
/// borders. Separable running sums, in f64 so the result does not depend on summation order.
fn box_sum(values: &[f32], w: usize, h: usize, side: usize) -> Vec<f32> {
    let before = (side.max(1) - 1) / 2;
    let after = side.max(1) - 1 - before;
    let window = |n: usize, i: usize| (i.saturating_sub(before), (i + after).min(n - 1));
    let mut rows = vec![0.0f64; w * h];
    let mut prefix = vec![0.0f64; w.max(h) + 1];
    for y in 0..h {
        for x in 0..w {
            prefix[x + 1] = prefix[x] + values[y * w + x] as f64;
        }
        for x in 0..w {
            let (lo, hi) = window(w, x);
            rows[y * w + x] = prefix[hi + 1] - prefix[lo];
        }
    }
    let mut out = vec![0.0f32; w * h];
    for x in 0..w {
        for y in 0..h {
            prefix[y + 1] = prefix[y] + rows[y * w + x];
        }
        for y in 0..h {
            let (lo, hi) = window(h, y);
            out[y * w + x] = (prefix[hi + 1] - prefix[lo]) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::dis::Dis;

    /// RGB bytes of a `side` x `side` picture: brown grain of `seed` (a luma texture: every
    /// pixel the same hue, its brightness varied) with an orange square of `box_side` at
    /// (`x0`, `y0`) whose luma equals the grain's mean.
    fn grain_with_square(side: usize, box_side: usize, x0: usize, y0: usize) -> Vec<u8> {
        let mut rgb = Vec::with_capacity(side * side * 3);
        for y in 0..side {
            for x in 0..side {
                let inside = (x0..x0 + box_side).contains(&x) && (y0..y0 + box_side).contains(&y);
                if inside {
                    // Luma 0.299 * 230 + 0.587 * 120 + 0.114 * 60 = 146.1: the grain's mean.
                    rgb.extend([230u8, 120, 60]);
                } else {
                    // Static grain in 2 px cells, +-40 levels around a brown of luma ~146.
                    let cell = ((x / 2) * 7919 + (y / 2) * 104_729) % 97;
                    let g = cell as f32 / 96.0 * 80.0 - 40.0;
                    let c = |base: f32| (base + g).clamp(0.0, 255.0) as u8;
                    rgb.extend([c(176.0), c(140.0), c(100.0)]);
                }
            }
        }
        rgb
    }

    #[test]
    fn a_square_of_the_grains_luma_moves_only_in_the_fused_flow() {
        let (side, box_side, shift) = (64usize, 16usize, 3usize);
        let a = grain_with_square(side, box_side, 20, 24);
        let b = grain_with_square(side, box_side, 20 + shift, 24);
        let dis = Dis::default();
        // Over the square's rim (its pixels within 3 px of its edge in `a`): inside a uniform
        // square every small shift explains the picture equally, so only the rim's window
        // sees which field is right.
        let mean_u = |f: &FlowField| {
            let (mut s, mut n) = (0.0f32, 0.0f32);
            for y in 24..24 + box_side {
                for x in 20..20 + box_side {
                    let edge = (x - 20)
                        .min(19 + box_side - x)
                        .min(y - 24)
                        .min(23 + box_side - y);
                    if edge < 3 {
                        s += f.uv[2 * (y * side + x)];
                        n += 1.0;
                    }
                }
            }
            s / n
        };
        let luma = estimate(
            &dis,
            &Planes::from_rgb(&a, side, side, ColorMode::Luma),
            &Planes::from_rgb(&b, side, side, ColorMode::Luma),
        );
        let fused = estimate(
            &dis,
            &Planes::from_rgb(&a, side, side, ColorMode::Fuse),
            &Planes::from_rgb(&b, side, side, ColorMode::Fuse),
        );
        let (lu, fu) = (mean_u(&luma), mean_u(&fused));
        // Luma sees (almost) nothing move; the fused field moves the rim most of the way (the
        // rim's windows also hold static grain, where the fields tie and luma's is kept).
        assert!(
            lu.abs() < 0.1 * shift as f32,
            "luma sees the square move {lu} px"
        );
        assert!(
            fu > 0.5 * shift as f32 && fu < 1.1 * shift as f32,
            "fused flow moves it {fu} px of {shift}"
        );
        // The static grain far from the square stays still in both.
        let far = |f: &FlowField| {
            (0..8)
                .flat_map(|y| (0..8).map(move |x| (x, y)))
                .map(|(x, y)| f.uv[2 * (y * side + x)].abs())
                .fold(0.0f32, f32::max)
        };
        assert!(far(&fused) < 0.25, "static grain moves {} px", far(&fused));
    }

    #[test]
    fn luma_planes_equal_the_luma_estimators_input() {
        let rgb: Vec<u8> = (0..5 * 4 * 3).map(|i| (i * 37 % 251) as u8).collect();
        let p = Planes::from_rgb(&rgb, 5, 4, ColorMode::Fuse);
        assert_eq!(p.luma, Gray::from_rgb(&rgb, 5, 4));
        assert!(Planes::from_rgb(&rgb, 5, 4, ColorMode::Luma)
            .chroma
            .is_none());
        // A grey pixel sits at the offset in both opponent planes.
        let grey = Planes::from_rgb(&[90, 90, 90], 1, 1, ColorMode::Fuse);
        let [rg, yb] = grey.chroma.unwrap();
        assert!(
            (rg.data[0] - CHROMA_OFFSET).abs() < 1e-4 && (yb.data[0] - CHROMA_OFFSET).abs() < 1e-4
        );
    }

    #[test]
    fn box_sums_match_a_direct_sum() {
        let (w, h) = (7usize, 5usize);
        let v: Vec<f32> = (0..w * h).map(|i| (i * 13 % 17) as f32).collect();
        for side in [1usize, 2, 3, 8] {
            let got = box_sum(&v, w, h, side);
            let before = (side - 1) / 2;
            let after = side - 1 - before;
            for y in 0..h {
                for x in 0..w {
                    let mut want = 0.0f32;
                    for yy in y.saturating_sub(before)..=(y + after).min(h - 1) {
                        for xx in x.saturating_sub(before)..=(x + after).min(w - 1) {
                            want += v[yy * w + xx];
                        }
                    }
                    assert_eq!(got[y * w + x], want, "side {side} at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn fusion_keeps_luma_where_no_candidate_is_clearly_better() {
        let rgb: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 37 % 251) as u8).collect();
        let p = Planes::from_rgb(&rgb, 16, 16, ColorMode::Fuse);
        let mut other = FlowField::zeros(16, 16);
        other.uv.iter_mut().for_each(|v| *v = 0.3);
        let fused = fuse(&p, &p, vec![FlowField::zeros(16, 16), other]);
        assert_eq!(fused, FlowField::zeros(16, 16));
    }
}
