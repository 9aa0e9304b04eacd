//! Small PNG charts (loss curves, bars) and panel grids, drawn pixel by pixel with a built-in
//! 3x5 font so no font file or plotting library is needed. A leaf: the stages that draw their
//! loss curves and rollouts and the report use it alike.

use image::{ImageBuffer, Rgb, RgbImage};

/// Chart size in pixels.
const WIDTH: u32 = 800;
const HEIGHT: u32 = 450;
/// Space for the axes' labels.
const LEFT: u32 = 70;
const RIGHT: u32 = 20;
const TOP: u32 = 40;
const BOTTOM: u32 = 40;
/// Each font pixel is drawn as a square of this many pixels.
const FONT_SCALE: u32 = 2;

/// Colours: the tab10 palette's blue and orange (matplotlib's defaults), grey for reference
/// lines, light grey for the grid.
const BLUE: Rgb<u8> = Rgb([31, 119, 180]);
const ORANGE: Rgb<u8> = Rgb([255, 127, 14]);
const GREY: Rgb<u8> = Rgb([110, 110, 110]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const INK: Rgb<u8> = Rgb([30, 30, 30]);

/// The training and validation curves of a loss log, as (step, value) points.
#[derive(Debug, Clone, Default)]
pub struct LossSeries {
    pub train: Vec<(f64, f64)>,
    pub validation: Vec<(f64, f64)>,
}

/// Errors drawing a chart.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot encode the chart as PNG: {0}")]
    Encode(#[from] image::ImageError),
    #[error("panel {row}.{column} holds {bytes} bytes, not {width}x{height} RGB")]
    PanelSize {
        row: usize,
        column: usize,
        bytes: usize,
        width: u32,
        height: u32,
    },
}

/// 3x5 glyphs, one row per entry, bit 2 = left column.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' | 'O' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' | 'S' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        ':' => [0, 2, 0, 2, 0],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [7, 4, 4, 4, 7],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 7, 4, 7],
        'F' => [7, 4, 7, 4, 4],
        'G' => [7, 4, 5, 5, 7],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'P' => [7, 5, 7, 4, 4],
        'R' => [6, 5, 6, 5, 5],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        _ => [0; 5],
    }
}

/// Draws `text` with its top-left corner at `(x, y)`.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, color: Rgb<u8>) {
    for (i, c) in s.chars().enumerate() {
        let g = glyph(c);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..FONT_SCALE {
                        for dx in 0..FONT_SCALE {
                            let px = x + (i as i64 * 4 + col) * FONT_SCALE as i64 + dx as i64;
                            let py = y + row as i64 * FONT_SCALE as i64 + dy as i64;
                            put(img, px, py, color);
                        }
                    }
                }
            }
        }
    }
}

fn text_width(s: &str) -> i64 {
    (s.chars().count() as i64 * 4 - 1) * FONT_SCALE as i64
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A 2-px line from `a` to `b`; `dash` > 0 leaves gaps of that many steps.
fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>, dash: usize) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        if dash > 0 && (i / dash) % 2 == 1 {
            continue;
        }
        let t = i as f64 / n as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            put(img, x as i64 + dx, y as i64 + dy, c);
        }
    }
}

/// A short human-readable number for tick labels.
/// A horizontal grid line at `y` from `x0` to `x1`, with `value`'s label left of the axis.
fn grid_row(img: &mut RgbImage, x0: f64, x1: f64, y: f64, value: f64) {
    line(img, (x0, y), (x1, y), GRID, 0);
    let l = label(value);
    text(img, x0 as i64 - 8 - text_width(&l), y as i64 - 5, &l, INK);
}

fn label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (0.01..10_000.0).contains(&a) {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// What a chart's axis and legend say.
#[derive(Debug, Clone, Copy)]
pub struct ChartLabels<'a> {
    /// The y axis.
    pub y: &'a str,
    /// The legend of [`LossSeries::train`], [`LossSeries::validation`] and the baseline.
    pub first: &'a str,
    pub second: &'a str,
    pub baseline: &'a str,
}

/// A VAE's loss curves (log-scale y) with the mean-field baseline as a dashed line, as PNG
/// bytes.
pub fn loss_curve(series: &LossSeries, baseline: Option<f64>) -> Result<Vec<u8>, PlotError> {
    curves(
        series,
        baseline,
        ChartLabels {
            y: "MSE PX2 (LOG)",
            first: "TRAIN",
            second: "VALIDATION",
            baseline: "MEAN-FIELD BASELINE",
        },
    )
}

/// Two curves (log-scale y) and an optional dashed reference line, as PNG bytes.
pub fn curves(
    series: &LossSeries,
    baseline: Option<f64>,
    labels: ChartLabels,
) -> Result<Vec<u8>, PlotError> {
    let mut img: RgbImage = ImageBuffer::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let values = series
        .train
        .iter()
        .chain(&series.validation)
        .map(|p| p.1)
        .chain(baseline)
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = values.fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(v), h.max(v)));
    let (lo, hi) = if lo > hi { (0.1, 1.0) } else { (lo, hi) };
    let (ly0, ly1) = (
        lo.log10().floor(),
        hi.log10().ceil().max(lo.log10().floor() + 1.0),
    );
    let xmax = series
        .train
        .iter()
        .chain(&series.validation)
        .map(|p| p.0)
        .fold(1.0f64, f64::max);
    let (x0, x1) = (LEFT as f64, (WIDTH - RIGHT) as f64);
    let (y0, y1) = ((HEIGHT - BOTTOM) as f64, TOP as f64);
    let px = |s: f64| x0 + s / xmax * (x1 - x0);
    let py = |v: f64| y0 + (v.max(1e-30).log10() - ly0) / (ly1 - ly0) * (y1 - y0);

    // Grid and y labels at every decade (and 2x, 5x when few decades).
    let mut d = ly0;
    while d <= ly1 {
        for m in [1.0, 2.0, 5.0] {
            let v = m * 10f64.powf(d);
            if v.log10() > ly1 + 1e-9 || (m != 1.0 && ly1 - ly0 > 3.0) {
                continue;
            }
            grid_row(&mut img, x0, x1, py(v), v);
        }
        d += 1.0;
    }
    for i in 0..=5 {
        let s = xmax * i as f64 / 5.0;
        let l = format!("{}", s.round() as u64);
        text(
            &mut img,
            px(s) as i64 - text_width(&l) / 2,
            y0 as i64 + 8,
            &l,
            INK,
        );
    }
    line(&mut img, (x0, y0), (x1, y0), INK, 0);
    line(&mut img, (x0, y0), (x0, y1), INK, 0);
    text(
        &mut img,
        (x0 + x1) as i64 / 2 - text_width("STEP") / 2,
        HEIGHT as i64 - 16,
        "STEP",
        INK,
    );
    text(&mut img, 8, 8, labels.y, INK);

    for (points, color) in [(&series.train, BLUE), (&series.validation, ORANGE)] {
        for w in points.windows(2) {
            line(
                &mut img,
                (px(w[0].0), py(w[0].1)),
                (px(w[1].0), py(w[1].1)),
                color,
                0,
            );
        }
        if let [p] = points.as_slice() {
            line(
                &mut img,
                (px(p.0) - 3.0, py(p.1)),
                (px(p.0) + 3.0, py(p.1)),
                color,
                0,
            );
        }
    }
    if let Some(b) = baseline.filter(|b| *b > 0.0) {
        line(&mut img, (x0, py(b)), (x1, py(b)), GREY, 6);
    }
    let mut lx = x0 as i64 + 200;
    for (name, color) in [
        (labels.first, BLUE),
        (labels.second, ORANGE),
        (labels.baseline, GREY),
    ] {
        if name.is_empty() {
            continue;
        }
        line(
            &mut img,
            (lx as f64, 14.0),
            (lx as f64 + 20.0, 14.0),
            color,
            0,
        );
        text(&mut img, lx + 26, 9, name, INK);
        lx += 26 + text_width(name) + 24;
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// A bar chart: one group of bars per category, one bar (or one stacked segment) per series.
#[derive(Debug, Clone, Default)]
pub struct BarChart {
    pub categories: Vec<String>,
    /// (legend, one value per category).
    pub series: Vec<(String, Vec<f64>)>,
    /// Stack the series instead of placing them side by side.
    pub stacked: bool,
    /// A dashed vertical line at this position (in category units, 0 = the first category's
    /// left edge) with its legend, e.g. a threshold over a histogram's bins.
    pub marker: Option<(f64, String)>,
    pub y_label: String,
}

/// The series' colours, in order (tab10's first four).
const SERIES: [Rgb<u8>; 4] = [BLUE, ORANGE, Rgb([44, 160, 44]), Rgb([214, 39, 40])];

fn fill(img: &mut RgbImage, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb<u8>) {
    let (xa, xb) = (x0.min(x1).round() as i64, x0.max(x1).round() as i64);
    let (ya, yb) = (y0.min(y1).round() as i64, y0.max(y1).round() as i64);
    for y in ya..yb {
        for x in xa..xb {
            put(img, x, y, c);
        }
    }
}

/// Draws a [`BarChart`] (linear y from 0), as PNG bytes. Category labels are drawn when they
/// fit under their group.
pub fn bars(chart: &BarChart) -> Result<Vec<u8>, PlotError> {
    let mut img: RgbImage = ImageBuffer::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
    let n = chart.categories.len().max(1);
    let top = (0..n)
        .map(|i| {
            let vals = chart
                .series
                .iter()
                .map(|(_, v)| v.get(i).copied().unwrap_or(0.0));
            if chart.stacked {
                vals.sum::<f64>()
            } else {
                vals.fold(0.0, f64::max)
            }
        })
        .fold(0.0f64, f64::max);
    let hi = if top > 0.0 { top * 1.1 } else { 1.0 };
    let (x0, x1) = (LEFT as f64, (WIDTH - RIGHT) as f64);
    let (y0, y1) = ((HEIGHT - BOTTOM) as f64, TOP as f64 + 20.0);
    let py = |v: f64| y0 + v / hi * (y1 - y0);
    let slot = (x1 - x0) / n as f64;
    for i in 0..=4 {
        let v = hi * i as f64 / 4.0;
        grid_row(&mut img, x0, x1, py(v), v);
    }
    let k = chart.series.len().max(1);
    for i in 0..n {
        let left = x0 + slot * (i as f64 + 0.1);
        let width = slot * 0.8;
        let mut base = 0.0;
        for (j, (_, vals)) in chart.series.iter().enumerate() {
            let v = vals.get(i).copied().unwrap_or(0.0);
            let c = SERIES[j % SERIES.len()];
            if chart.stacked {
                fill(&mut img, left, py(base), left + width, py(base + v), c);
                base += v;
            } else {
                let w = width / k as f64;
                let l = left + w * j as f64;
                fill(&mut img, l, py(0.0), l + w - 1.0, py(v), c);
            }
        }
        if let Some(name) = chart.categories.get(i) {
            // Callers label sparsely (a histogram every few bins), so a label may overhang.
            if !name.is_empty() {
                let cx = (x0 + slot * (i as f64 + 0.5)) as i64;
                text(
                    &mut img,
                    cx - text_width(name) / 2,
                    y0 as i64 + 8,
                    name,
                    INK,
                );
            }
        }
    }
    line(&mut img, (x0, y0), (x1, y0), INK, 0);
    line(&mut img, (x0, y0), (x0, y1 - 20.0), INK, 0);
    text(&mut img, 8, 8, &chart.y_label, INK);
    if let Some((at, _)) = &chart.marker {
        let x = x0 + slot * at;
        line(&mut img, (x, y0), (x, y1 - 10.0), GREY, 6);
    }
    let mut lx = x0 as i64 + 260;
    let legend = chart
        .series
        .iter()
        .enumerate()
        .map(|(j, (name, _))| (name.as_str(), SERIES[j % SERIES.len()]))
        .chain(chart.marker.as_ref().map(|(_, name)| (name.as_str(), GREY)));
    for (name, color) in legend {
        fill(&mut img, lx as f64, 10.0, lx as f64 + 16.0, 20.0, color);
        text(&mut img, lx + 22, 9, name, INK);
        lx += 22 + text_width(name) + 24;
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

/// RGB panels of one size side by side (rows of panels stacked), as PNG bytes.
pub fn panel_grid(rows: &[Vec<Vec<u8>>], w: u32, h: u32) -> Result<Vec<u8>, PlotError> {
    const GAP: u32 = 4;
    let cols = rows.iter().map(Vec::len).max().unwrap_or(1).max(1) as u32;
    let n = rows.len().max(1) as u32;
    let mut img = image::RgbImage::from_pixel(
        cols * (w + GAP) - GAP,
        n * (h + GAP) - GAP,
        image::Rgb([255, 255, 255]),
    );
    for (r, row) in rows.iter().enumerate() {
        for (c, p) in row.iter().enumerate() {
            let panel = image::RgbImage::from_raw(w, h, p.clone()).ok_or(PlotError::PanelSize {
                row: r,
                column: c,
                bytes: p.len(),
                width: w,
                height: h,
            })?;
            image::imageops::overlay(
                &mut img,
                &panel,
                (c as u32 * (w + GAP)) as i64,
                (r as u32 * (h + GAP)) as i64,
            );
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_a_decodable_png_with_both_curves() {
        let s = LossSeries {
            train: (0..100)
                .map(|i| (i as f64, 10.0 / (1.0 + i as f64)))
                .collect(),
            validation: (0..10)
                .map(|i| (i as f64 * 10.0, 12.0 / (1.0 + i as f64 * 10.0)))
                .collect(),
        };
        let png = loss_curve(&s, Some(5.0)).expect("png");
        let img = image::load_from_memory(&png).expect("decodes").to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(BLUE) > 500 && count(ORANGE) > 300 && count(GREY) > 200);
    }

    #[test]
    fn bars_draw_each_series_in_proportion() {
        let chart = BarChart {
            categories: vec!["A".into(), "B".into()],
            series: vec![
                ("ONE".into(), vec![1.0, 2.0]),
                ("TWO".into(), vec![2.0, 0.0]),
            ],
            stacked: true,
            marker: Some((1.0, "CUT".into())),
            y_label: "FRAMES".into(),
        };
        let img = image::load_from_memory(&bars(&chart).expect("png"))
            .expect("decodes")
            .to_rgb8();
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        // Bar area in proportion to each series' total: 3 units against 2.
        let (one, two) = (count(BLUE) as f64, count(ORANGE) as f64);
        assert!((one / two - 1.5).abs() < 0.05, "{one} {two}");
        assert!(count(GREY) > 100);
    }
}
