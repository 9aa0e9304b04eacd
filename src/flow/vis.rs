//! The standard Middlebury colour coding of flow (Baker et al., "A Database and Evaluation
//! Methodology for Optical Flow"): hue is direction, saturation is magnitude relative to the
//! field's largest, from the 55-colour wheel of the reference `flowToColor` code.

use super::FlowField;

/// Segment lengths of the reference colour wheel: red-yellow, yellow-green, green-cyan,
/// cyan-blue, blue-magenta, magenta-red.
const WHEEL: [(usize, [f32; 3], [f32; 3]); 6] = [
    (15, [255.0, 0.0, 0.0], [255.0, 255.0, 0.0]),
    (6, [255.0, 255.0, 0.0], [0.0, 255.0, 0.0]),
    (4, [0.0, 255.0, 0.0], [0.0, 255.0, 255.0]),
    (11, [0.0, 255.0, 255.0], [0.0, 0.0, 255.0]),
    (13, [0.0, 0.0, 255.0], [255.0, 0.0, 255.0]),
    (6, [255.0, 0.0, 255.0], [255.0, 0.0, 0.0]),
];

fn wheel() -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    for (n, a, b) in WHEEL {
        for i in 0..n {
            let t = i as f32 / n as f32;
            out.push([
                a[0] + (b[0] - a[0]) * t,
                a[1] + (b[1] - a[1]) * t,
                a[2] + (b[2] - a[2]) * t,
            ]);
        }
    }
    out
}

/// RGB bytes (row-major) of the field in Middlebury colours.
pub fn colorize(f: &FlowField) -> Vec<u8> {
    let colors = wheel();
    let ncols = colors.len() as f32;
    let max =
        f.uv.chunks_exact(2)
            .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
            .filter(|m| m.is_finite())
            .fold(0.0f32, f32::max)
            .max(1e-6);
    let mut out = Vec::with_capacity(f.width * f.height * 3);
    for p in f.uv.chunks_exact(2) {
        let (u, v) = (p[0] / max, p[1] / max);
        if !u.is_finite() || !v.is_finite() {
            out.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let rad = (u * u + v * v).sqrt().min(1.0);
        let a = (-v).atan2(-u) / std::f32::consts::PI;
        let fk = (a + 1.0) / 2.0 * (ncols - 1.0);
        let k0 = fk.floor() as usize % colors.len();
        let k1 = (k0 + 1) % colors.len();
        let t = fk - fk.floor();
        for (c0, c1) in colors[k0].iter().zip(&colors[k1]) {
            let col = ((1.0 - t) * c0 + t * c1) / 255.0;
            out.push((255.0 * (1.0 - rad * (1.0 - col))) as u8);
        }
    }
    out
}

/// Share of the flow colour over the frame where the motion is the field's largest; static
/// pixels show the frame as it is.
const OVERLAY_MAX_ALPHA: f32 = 0.85;

/// The field's Middlebury colours laid over a frame (RGB bytes of the field's size): each pixel
/// blends towards its flow colour in proportion to its motion, so what moves is coloured by
/// direction and the scene around it stays readable.
pub fn overlay(frame_rgb: &[u8], f: &FlowField) -> Vec<u8> {
    let colours = colorize(f);
    let mags: Vec<f32> =
        f.uv.chunks_exact(2)
            .map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt())
            .collect();
    let max = mags
        .iter()
        .copied()
        .filter(|m| m.is_finite())
        .fold(0.0f32, f32::max)
        .max(1e-6);
    let mut out = Vec::with_capacity(colours.len());
    for (i, m) in mags.iter().enumerate() {
        let a = if m.is_finite() {
            OVERLAY_MAX_ALPHA * (m / max).min(1.0)
        } else {
            0.0
        };
        for c in 0..3 {
            let (bg, fg) = (frame_rgb[3 * i + c] as f32, colours[3 * i + c] as f32);
            out.push((bg + a * (fg - bg)).round() as u8);
        }
    }
    out
}
