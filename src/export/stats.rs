//! Per-feature statistics gathered in one pass over the exported rows, in the shape LeRobot v3
//! writes into `meta/stats.json`: `min`, `max`, `mean`, `std` (population), `count` and the
//! quantiles `q01`, `q10`, `q50`, `q90`, `q99`.
//!
//! Memory does not grow with the number of rows: a numeric dimension keeps its first
//! [`QUANTILE_BINS`] values exactly (quantiles then exact, as numpy's linear interpolation
//! gives them), then a histogram of [`QUANTILE_BINS`] equal bins whose range doubles whenever a
//! value falls outside it, so a quantile is within one bin width (at most twice the values'
//! range over [`QUANTILE_BINS`]) of the exact one. Minimum, maximum, mean and standard
//! deviation are exact (sums in f64). Picture channels are 8-bit, so a 256-bin count per
//! channel makes every picture statistic exact.

use serde_json::{json, Value};

/// The quantiles LeRobot v3 writes (its `DEFAULT_QUANTILES`), with their key names.
pub const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// Bins of a dimension's quantile histogram (and values kept exactly before it starts): the
/// quantiles' error bound is `2 * range / QUANTILE_BINS`, 0.2% of the range.
pub const QUANTILE_BINS: usize = 1024;

/// One dimension's quantile sketch: exact values while few, then a doubling histogram.
#[derive(Debug, Clone)]
enum Sketch {
    Exact(Vec<f64>),
    Binned {
        lo: f64,
        width: f64,
        counts: Vec<u64>,
    },
}

impl Sketch {
    fn push(&mut self, v: f64) {
        match self {
            Sketch::Exact(values) => {
                values.push(v);
                if values.len() > QUANTILE_BINS {
                    *self = Sketch::binned(values);
                }
            }
            Sketch::Binned { lo, width, counts } => {
                // Widen until `v` fits: each doubling merges neighbouring bins pairwise and
                // extends the range on the side `v` lies.
                while v < *lo || v >= *lo + *width * QUANTILE_BINS as f64 {
                    let half = QUANTILE_BINS / 2;
                    let mut merged = vec![0u64; QUANTILE_BINS];
                    if v < *lo {
                        for (i, c) in counts.iter().enumerate() {
                            merged[half + i / 2] += c;
                        }
                        *lo -= *width * QUANTILE_BINS as f64;
                    } else {
                        for (i, c) in counts.iter().enumerate() {
                            merged[i / 2] += c;
                        }
                    }
                    *width *= 2.0;
                    *counts = merged;
                }
                let i = (((v - *lo) / *width) as usize).min(QUANTILE_BINS - 1);
                counts[i] += 1;
            }
        }
    }

    fn binned(values: &[f64]) -> Sketch {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        // A range of one value still needs a bin width: the value's own scale, or 1.
        let span = if hi > lo { hi - lo } else { lo.abs().max(1.0) };
        let mut s = Sketch::Binned {
            lo,
            // A little over the span, so the largest value falls inside the last bin.
            width: span * (1.0 + 1e-9) / QUANTILE_BINS as f64,
            counts: vec![0; QUANTILE_BINS],
        };
        for &v in values {
            s.push(v);
        }
        s
    }

    /// The `q` quantile (numpy's linear rule on exact values; the bin's linear interpolation
    /// otherwise), clamped to `[min, max]`.
    fn quantile(&self, q: f64, min: f64, max: f64) -> f64 {
        match self {
            Sketch::Exact(values) => {
                let mut v = values.clone();
                v.sort_by(f64::total_cmp);
                if v.is_empty() {
                    return f64::NAN;
                }
                let r = q * (v.len() - 1) as f64;
                let (i, f) = (r.floor() as usize, r - r.floor());
                let j = (i + 1).min(v.len() - 1);
                v[i] + (v[j] - v[i]) * f
            }
            Sketch::Binned { lo, width, counts } => {
                let n: u64 = counts.iter().sum();
                let target = q * n as f64;
                let mut seen = 0u64;
                for (i, &c) in counts.iter().enumerate() {
                    if c > 0 && (seen + c) as f64 >= target {
                        let inside = (target - seen as f64) / c as f64;
                        let v = lo + width * (i as f64 + inside);
                        return v.clamp(min, max);
                    }
                    seen += c;
                }
                max
            }
        }
    }
}

/// Statistics of a numeric feature of `dims` values per row, each dimension on its own.
#[derive(Debug, Clone)]
pub struct NumericStats {
    count: u64,
    min: Vec<f64>,
    max: Vec<f64>,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    sketches: Vec<Sketch>,
}

impl NumericStats {
    /// Empty statistics of a feature of `dims` values a row.
    pub fn new(dims: usize) -> Self {
        NumericStats {
            count: 0,
            min: vec![f64::INFINITY; dims],
            max: vec![f64::NEG_INFINITY; dims],
            sum: vec![0.0; dims],
            sum_sq: vec![0.0; dims],
            sketches: vec![Sketch::Exact(Vec::new()); dims],
        }
    }

    /// Adds one row of `dims` values.
    pub fn push(&mut self, row: &[f64]) {
        debug_assert_eq!(row.len(), self.min.len());
        self.count += 1;
        for (d, &v) in row.iter().enumerate() {
            self.min[d] = self.min[d].min(v);
            self.max[d] = self.max[d].max(v);
            self.sum[d] += v;
            self.sum_sq[d] += v * v;
            // A non-finite value has no bin (and would widen the range forever); it shows in
            // the sums instead.
            if v.is_finite() {
                self.sketches[d].push(v);
            }
        }
    }

    /// Rows added.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The statistics as LeRobot's `stats.json` holds them, each a list of `dims` numbers
    /// (`count` a list of one), or `shape`d nested lists when `shape` has several axes.
    pub fn to_json(&self, shape: &[usize]) -> Value {
        let n = self.count.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(sq, m)| (sq / n - m * m).max(0.0).sqrt())
            .collect();
        let mut out = serde_json::Map::new();
        out.insert("min".into(), nest(&self.min, shape));
        out.insert("max".into(), nest(&self.max, shape));
        out.insert("mean".into(), nest(&mean, shape));
        out.insert("std".into(), nest(&std, shape));
        out.insert("count".into(), json!([self.count]));
        for (q, name) in QUANTILES {
            let values: Vec<f64> = self
                .sketches
                .iter()
                .enumerate()
                .map(|(d, s)| s.quantile(q, self.min[d], self.max[d]))
                .collect();
            out.insert(name.into(), nest(&values, shape));
        }
        Value::Object(out)
    }
}

/// Statistics of an RGB picture feature, per colour channel over every pixel, exact.
#[derive(Debug, Clone)]
pub struct PictureStats {
    pictures: u64,
    counts: [[u64; 256]; 3],
}

impl Default for PictureStats {
    fn default() -> Self {
        PictureStats {
            pictures: 0,
            counts: [[0; 256]; 3],
        }
    }
}

impl PictureStats {
    /// Adds one picture's interleaved RGB bytes.
    pub fn push(&mut self, rgb: &[u8]) {
        self.pictures += 1;
        for px in rgb.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                self.counts[c][v as usize] += 1;
            }
        }
    }

    /// Adds another's counts (pictures counted in parallel).
    pub fn merge(&mut self, other: &PictureStats) {
        self.pictures += other.pictures;
        for c in 0..3 {
            for v in 0..256 {
                self.counts[c][v] += other.counts[c][v];
            }
        }
    }

    /// The statistics as LeRobot writes a camera's: values in `[0, 1]` (bytes over 255), each
    /// of shape `(3, 1, 1)`, `count` the number of pictures.
    pub fn to_json(&self) -> Value {
        let scale = 1.0 / 255.0;
        let per_channel = |f: &dyn Fn(&[u64; 256]) -> f64| -> Value {
            Value::Array(
                self.counts
                    .iter()
                    .map(|c| json!([[f(c) * scale]]))
                    .collect(),
            )
        };
        let total = |c: &[u64; 256]| c.iter().sum::<u64>();
        let mean = |c: &[u64; 256]| {
            let n = total(c).max(1) as f64;
            c.iter()
                .enumerate()
                .map(|(v, &k)| v as f64 * k as f64)
                .sum::<f64>()
                / n
        };
        let mut out = serde_json::Map::new();
        out.insert(
            "min".into(),
            per_channel(&|c| c.iter().position(|&k| k > 0).unwrap_or(0) as f64),
        );
        out.insert(
            "max".into(),
            per_channel(&|c| c.iter().rposition(|&k| k > 0).unwrap_or(0) as f64),
        );
        out.insert("mean".into(), per_channel(&mean));
        out.insert(
            "std".into(),
            per_channel(&|c| {
                let n = total(c).max(1) as f64;
                let m = mean(c);
                let var = c
                    .iter()
                    .enumerate()
                    .map(|(v, &k)| (v as f64 - m).powi(2) * k as f64)
                    .sum::<f64>()
                    / n;
                var.sqrt()
            }),
        );
        out.insert("count".into(), json!([self.pictures]));
        for (q, name) in QUANTILES {
            out.insert(name.into(), per_channel(&|c| counted_quantile(c, q)));
        }
        Value::Object(out)
    }
}

/// numpy's linear-rule quantile of the values a 256-bin count holds.
fn counted_quantile(counts: &[u64; 256], q: f64) -> f64 {
    let n: u64 = counts.iter().sum();
    if n == 0 {
        return 0.0;
    }
    let r = q * (n - 1) as f64;
    let (lo_rank, frac) = (r.floor() as u64, r - r.floor());
    let value_at = |rank: u64| -> f64 {
        let mut seen = 0u64;
        for (v, &k) in counts.iter().enumerate() {
            seen += k;
            if seen > rank {
                return v as f64;
            }
        }
        255.0
    };
    let a = value_at(lo_rank);
    let b = value_at((lo_rank + 1).min(n - 1));
    a + (b - a) * frac
}

/// `values` as nested JSON lists of `shape` (row-major); a flat list for one axis.
fn nest(values: &[f64], shape: &[usize]) -> Value {
    if shape.len() <= 1 {
        return json!(values);
    }
    let inner: usize = shape[1..].iter().product();
    Value::Array(
        values
            .chunks(inner.max(1))
            .map(|c| nest(c, &shape[1..]))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numpy_quantile(mut v: Vec<f64>, q: f64) -> f64 {
        v.sort_by(f64::total_cmp);
        let r = q * (v.len() - 1) as f64;
        let (i, f) = (r.floor() as usize, r - r.floor());
        v[i] + (v[(i + 1).min(v.len() - 1)] - v[i]) * f
    }

    #[test]
    fn few_values_give_exact_statistics() {
        let mut s = NumericStats::new(2);
        let rows: Vec<[f64; 2]> = (0..100).map(|i| [i as f64, -(i as f64) * 0.5]).collect();
        for r in &rows {
            s.push(r);
        }
        let j = s.to_json(&[2]);
        assert_eq!(j["count"], json!([100]));
        assert_eq!(j["min"], json!([0.0, -49.5]));
        assert_eq!(j["max"], json!([99.0, 0.0]));
        assert_eq!(j["mean"][0], json!(49.5));
        let q10 = numpy_quantile(rows.iter().map(|r| r[0]).collect(), 0.10);
        assert_eq!(j["q10"][0].as_f64(), Some(q10));
    }

    #[test]
    fn binned_quantiles_stay_within_the_error_bound() {
        // A skewed stream whose range grows both ways after the histogram starts.
        let mut s = NumericStats::new(1);
        let mut values = Vec::new();
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for i in 0..50_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            let v = if i < 2000 { u } else { (u * 6.0).exp() - 40.0 };
            values.push(v);
            s.push(&[v]);
        }
        let (lo, hi) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let bound = 2.0 * (hi - lo) / QUANTILE_BINS as f64;
        let j = s.to_json(&[1]);
        for (q, name) in QUANTILES {
            let exact = numpy_quantile(values.clone(), q);
            let got = j[name][0].as_f64().unwrap_or(f64::NAN);
            assert!(
                (got - exact).abs() <= bound,
                "{name}: {got} against {exact}, bound {bound}"
            );
        }
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        assert!((j["mean"][0].as_f64().unwrap_or(0.0) - mean).abs() < 1e-9 * mean.abs().max(1.0));
    }

    #[test]
    fn picture_statistics_are_exact_per_channel() {
        let mut s = PictureStats::default();
        s.push(&[0, 10, 255, 255, 20, 255]);
        s.push(&[51, 30, 255, 102, 40, 255]);
        let j = s.to_json();
        assert_eq!(j["count"], json!([2]));
        assert_eq!(j["min"][0], json!([[0.0]]));
        assert_eq!(j["max"][0], json!([[1.0]]));
        assert_eq!(j["mean"][1], json!([[25.0 / 255.0]]));
        assert_eq!(j["std"][2], json!([[0.0]]));
        // numpy: quantile([10, 20, 30, 40], 0.5) = 25.
        assert_eq!(j["q50"][1], json!([[25.0 / 255.0]]));
    }

    #[test]
    fn shapes_nest_row_major() {
        assert_eq!(
            nest(&[1.0, 2.0, 3.0, 4.0], &[2, 1, 2]),
            json!([[[1.0, 2.0]], [[3.0, 4.0]]])
        );
    }
}
