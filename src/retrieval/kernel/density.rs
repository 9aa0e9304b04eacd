//! Gaussian kernel density sums on the distance kernel's tiles: for every prior row `x`,
//! `log((1/m) sum_j exp(-||x - y_j||^2 / (2 h^2)))` over the `m` vectors of a set, the log of a
//! kernel density estimate without its normalising constant `(2 pi h^2)^(d/2)` (which cancels
//! in the ratio of two densities of one bandwidth, the only use the retrieval rules make).
//!
//! The tile gives `||y||^2 - 2 x . y` as it does for the nearest target; the row's `||x||^2`
//! completes the squared distance. The sum runs in log space with a running maximum per row
//! (each tile's terms are scaled by `exp(a - max)`, so no term overflows and the largest is
//! exactly 1), and a tile whose every term lies more than [`NEGLIGIBLE_EXPONENT`] below the
//! running maximum is skipped: together its 32 terms are under `32 e^-40`, below a double's
//! rounding of a sum that already holds a term of 1. Each row sums its tiles in index order
//! whatever the thread count, so the result is deterministic.

use rayon::prelude::*;

use super::{
    check_prior, for_row_blocks, tile_portable, Isa, KernelError, TargetSet, CHUNK_ROWS,
    ROWS_PORTABLE, TILE_LANES,
};
#[cfg(target_arch = "x86_64")]
use super::{tile_avx512, ROWS_AVX512};

/// A tile whose largest exponent is this far below the row's running maximum adds nothing a
/// double can hold (`32 e^-40 = 1.4e-16`, under half an ulp of 1).
pub const NEGLIGIBLE_EXPONENT: f32 = 40.0;

/// Errors of the density sum beyond the kernel's own.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DensityError {
    #[error(transparent)]
    Kernel(#[from] KernelError),
    #[error("the bandwidth must be a finite number > 0, got {0}")]
    Bandwidth(f64),
    #[error("{rows} exclusions for {prior} prior rows")]
    Exclusions { rows: usize, prior: usize },
}

/// For every prior vector (row-major, the set's dimension), the log of the mean Gaussian kernel
/// value over `set` at `bandwidth` (see the module doc). `exclude[i]`, when given and `Some`,
/// is an index of `set` left out of row `i`'s mean (the row itself, when it belongs to the
/// set: a leave-one-out estimate). A row left with no member has `-inf`. Runs on the current
/// rayon pool.
pub fn log_mean_kernel(
    prior: &[f32],
    set: &TargetSet,
    bandwidth: f64,
    exclude: Option<&[Option<u32>]>,
) -> Result<Vec<f64>, DensityError> {
    let n = check_prior(prior, set)?;
    if !(bandwidth.is_finite() && bandwidth > 0.0) {
        return Err(DensityError::Bandwidth(bandwidth));
    }
    if let Some(e) = exclude {
        if e.len() != n {
            return Err(DensityError::Exclusions {
                rows: e.len(),
                prior: n,
            });
        }
    }
    let inv_two_h2 = (1.0 / (2.0 * bandwidth * bandwidth)) as f32;
    let d = set.dim;
    let mut out = vec![0f64; n];
    prior
        .par_chunks(CHUNK_ROWS * d)
        .zip(out.par_chunks_mut(CHUNK_ROWS))
        .enumerate()
        .for_each(|(c, (x, o))| {
            let ex = exclude.map(|e| &e[c * CHUNK_ROWS..c * CHUNK_ROWS + o.len()]);
            density_chunk(x, set, inv_two_h2, ex, o)
        });
    for (i, v) in out.iter_mut().enumerate() {
        let left_out = exclude.is_some_and(|e| e[i].is_some_and(|j| (j as usize) < set.len));
        let members = set.len - usize::from(left_out);
        *v = if members == 0 {
            f64::NEG_INFINITY
        } else {
            *v - (members as f64).ln()
        };
    }
    Ok(out)
}

/// `e^x` for `x <= 0` (and `-inf`, which gives 0), branch-free so the lane loops vectorise:
/// `x = k ln 2 + r` with `|r| <= ln 2 / 2`, `e^r` by its Taylor polynomial to degree 6 (the
/// remainder `r^7 / 7!` is under 1.3e-7 of the result), scaled by `2^k` built in the exponent
/// bits. Inputs under -87 are clamped there (`e^-87 = 1.6e-38`, a term no sum here notices).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    // ln 2 split so that `k * LN2_HI` is exact for the k that occur (Cody and Waite).
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const FLOOR: f32 = -87.0;
    let finite = x > f32::NEG_INFINITY;
    let x = x.max(FLOOR);
    let k = (x * LOG2_E + 0.5).floor();
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (1.0 / 2.0
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits((((k as i32) + 127) << 23) as u32);
    if finite {
        p * scale
    } else {
        0.0
    }
}

/// Lanes of the fixed reduction tree below: one AVX2 vector (half an AVX-512 one).
const REDUCE_LANES: usize = 8;

/// The largest of a tile's 32 values, lane-wise first so the loop vectorises.
#[inline(always)]
fn lane_max(v: &[f32; TILE_LANES]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; REDUCE_LANES];
    for chunk in v.chunks_exact(REDUCE_LANES) {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a = a.max(x);
        }
    }
    acc.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x))
}

/// The sum of a tile's 32 values in a fixed order (lane-wise, then across the lanes), so the
/// loop vectorises and the result does not depend on the instruction set.
#[inline(always)]
fn lane_sum(v: &[f32; TILE_LANES]) -> f32 {
    let mut acc = [0f32; REDUCE_LANES];
    for chunk in v.chunks_exact(REDUCE_LANES) {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a += x;
        }
    }
    acc.iter().sum()
}

#[inline(always)]
fn density_chunk_with<const R: usize>(
    x: &[f32],
    set: &TargetSet,
    inv_two_h2: f32,
    exclude: Option<&[Option<u32>]>,
    out: &mut [f64],
    tile_fn: impl Fn(&[f32], usize, &[f32], &[f32], &mut [[f32; TILE_LANES]; R]),
) {
    let d = set.dim;
    let tile_len = d * TILE_LANES;
    let n = out.len();
    // Per row: the running maximum exponent and the sum of `exp(a - max)`.
    let mut max = vec![f32::NEG_INFINITY; n];
    let mut sum = vec![0f64; n];
    let mut scores = [[0f32; TILE_LANES]; R];
    let block = set.block_tiles();
    for t0 in (0..set.n_tiles()).step_by(block) {
        let t1 = (t0 + block).min(set.n_tiles());
        for_row_blocks::<R>(x, d, |r0, rows, xb| {
            let mut x_norm = [0f32; R];
            for (r, nrm) in x_norm.iter_mut().enumerate() {
                *nrm = xb[r * d..(r + 1) * d].iter().map(|v| v * v).sum();
            }
            for t in t0..t1 {
                tile_fn(
                    xb,
                    d,
                    &set.tiles[t * tile_len..(t + 1) * tile_len],
                    &set.norms[t * TILE_LANES..(t + 1) * TILE_LANES],
                    &mut scores,
                );
                for (r, s) in scores.iter().enumerate().take(rows) {
                    let row = r0 + r;
                    let mut a = [0f32; TILE_LANES];
                    for l in 0..TILE_LANES {
                        // Padding lanes have an infinite norm, so an exponent of -inf.
                        a[l] = -(s[l] + x_norm[r]).max(0.0) * inv_two_h2;
                    }
                    if let Some(j) = exclude.and_then(|e| e[row]) {
                        let j = j as usize;
                        if j / TILE_LANES == t {
                            a[j % TILE_LANES] = f32::NEG_INFINITY;
                        }
                    }
                    let top = lane_max(&a);
                    if top == f32::NEG_INFINITY || top < max[row] - NEGLIGIBLE_EXPONENT {
                        continue;
                    }
                    if top > max[row] {
                        // Rescale what was summed under the old maximum (0 while it is -inf).
                        if sum[row] > 0.0 {
                            sum[row] *= f64::from(max[row] - top).exp();
                        }
                        max[row] = top;
                    }
                    let m = max[row];
                    let mut e = [0f32; TILE_LANES];
                    for l in 0..TILE_LANES {
                        e[l] = exp_nonpositive(a[l] - m);
                    }
                    sum[row] += f64::from(lane_sum(&e));
                }
            }
        });
    }
    for ((o, &m), &s) in out.iter_mut().zip(&max).zip(&sum) {
        *o = if s > 0.0 {
            f64::from(m) + s.ln()
        } else {
            f64::NEG_INFINITY
        };
    }
}

// `dispatch!` is the parent module's: the chunk compiled for each instruction set.
dispatch!(density_chunk, density_chunk_with,
    density_avx512 => |x, d, t, n, o| tile_avx512(x, d, t, n, o),
    density_avx2, density_portable => tile_portable::<ROWS_PORTABLE>,
    isa of set (
    x: &[f32], set: &TargetSet, inv_two_h2: f32, exclude: Option<&[Option<u32>]>, out: &mut [f64]
));

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rng;

    fn random(n: usize, d: usize, seed: u64) -> Vec<f32> {
        (0..n * d).map(|i| rng::normal(seed, 0, i as u64)).collect()
    }

    /// The definition, in doubles, term by term.
    fn direct(x: &[f32], set: &[f32], d: usize, h: f64, skip: Option<usize>) -> f64 {
        let terms: Vec<f64> = set
            .chunks_exact(d)
            .enumerate()
            .filter(|(j, _)| Some(*j) != skip)
            .map(|(_, y)| {
                let d2: f64 = x
                    .iter()
                    .zip(y)
                    .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                    .sum();
                -d2 / (2.0 * h * h)
            })
            .collect();
        let m = terms.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        m + terms.iter().map(|t| (t - m).exp()).sum::<f64>().ln() - (terms.len() as f64).ln()
    }

    #[test]
    // Miri perturbs the results of `f32::exp` and other library float functions on purpose
    // (their precision is unspecified), so the library cannot be the reference there.
    #[cfg_attr(miri, ignore = "Miri adds error to the library's exp")]
    fn exp_matches_the_library_to_float_rounding() {
        // Down to the clamp at -87.
        for i in 0..=17_400 {
            let x = -(i as f32) * 0.005;
            let (got, want) = (exp_nonpositive(x), x.exp());
            assert!(
                (got - want).abs() <= 4.0 * f32::EPSILON * want,
                "{x}: {got} vs {want}"
            );
        }
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn log_mean_kernel_matches_the_definition_on_every_isa() {
        for &(n, m, d, h) in &[
            (1, 1, 1, 1.0),
            (37, 5, 3, 0.3),
            (300, 70, 17, 2.0),
            (2100, 100, 32, 0.5),
            (50, 33, 8, 0.05),
        ] {
            if crate::retrieval::kernel::too_slow_for_miri(n * m * d) {
                continue;
            }
            let prior = random(n, d, 11);
            let set_rows = random(m, d, 12);
            for isa in Isa::available() {
                let set = TargetSet::with_isa(&set_rows, d, isa).unwrap();
                let got = log_mean_kernel(&prior, &set, h, None).unwrap();
                for (i, g) in got.iter().enumerate() {
                    let want = direct(&prior[i * d..(i + 1) * d], &set_rows, d, h, None);
                    // The exponents come from the GEMM form in floats.
                    let tol = 1e-5 * want.abs().max(1.0);
                    assert!(
                        (g - want).abs() <= tol,
                        "{isa:?} n={n} m={m} d={d} row {i}: {g} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn leaving_a_member_out_removes_exactly_its_term() {
        let d = 16;
        let set_rows = random(40, d, 13);
        // The prior is the set itself: each row leaves itself out.
        let exclude: Vec<Option<u32>> = (0..40).map(|i| Some(i as u32)).collect();
        let set = TargetSet::new(&set_rows, d).unwrap();
        let got = log_mean_kernel(&set_rows, &set, 1.5, Some(&exclude)).unwrap();
        for (i, g) in got.iter().enumerate() {
            let want = direct(&set_rows[i * d..(i + 1) * d], &set_rows, d, 1.5, Some(i));
            assert!(
                (g - want).abs() <= 1e-5 * want.abs().max(1.0),
                "row {i}: {g} vs {want}"
            );
        }
        // A one-member set with that member left out has no density.
        let one = TargetSet::new(&set_rows[..d], d).unwrap();
        let got = log_mean_kernel(&set_rows[..d], &one, 1.0, Some(&[Some(0)])).unwrap();
        assert_eq!(got, vec![f64::NEG_INFINITY]);
    }

    #[test]
    // Several chunks of 2,048 rows per thread: millions of multiply-adds, hours under Miri; the
    // cases above run the same code on one chunk.
    #[cfg_attr(miri, ignore = "too slow under Miri")]
    fn sums_do_not_depend_on_the_thread_count() {
        let d = 24;
        let prior = random(7000, d, 14);
        let set = TargetSet::new(&random(300, d, 15), d).unwrap();
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| log_mean_kernel(&prior, &set, 0.8, None).unwrap())
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn bad_bandwidths_and_exclusion_lengths_are_refused() {
        let set = TargetSet::new(&[0.0, 1.0], 2).unwrap();
        for h in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = log_mean_kernel(&[0.0, 0.0], &set, h, None).unwrap_err();
            assert!(matches!(e, DensityError::Bandwidth(_)), "{h}: {e}");
        }
        assert_eq!(
            log_mean_kernel(&[0.0, 0.0], &set, 1.0, Some(&[])),
            Err(DensityError::Exclusions { rows: 0, prior: 1 })
        );
    }
}
