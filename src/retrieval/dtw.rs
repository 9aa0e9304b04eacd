//! Subsequence dynamic time warping: where inside a long sequence of vectors (a prior episode's
//! frame embeddings) a short one (a target segment's) matches best, with any start and any end
//! (Müller, *Fundamentals of Music Processing*, 2015, section 7.2.3: the accumulated cost's
//! first row is the local cost itself, so a match may start at any frame, and the best end is
//! the smallest value of its last row).
//!
//! Steps are the classic three, (1, 1), (1, 0) and (0, 1); the local cost is the Euclidean
//! distance. Two rows of the cost matrix are kept, so memory is `O(n)` whatever the lengths.
//! Ties go to the diagonal step, then the step from the row above, then the step from the left,
//! and among equal ends to the earliest: the same inputs give the same match on every machine.

/// The best match of a query inside a series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// The accumulated distance along the warping path divided by the query's length: the mean
    /// distance per query frame, comparable between queries of different lengths.
    pub cost: f32,
    /// The series index the path starts at (matched to the query's first vector).
    pub start: usize,
    /// The series index it ends at (matched to the query's last vector), `start <= end`.
    pub end: usize,
}

/// Independent partial sums in [`distance`]: a float sum in one accumulator is a chain the
/// compiler may not reorder, eight lanes it turns into one vector register (AVX: 8 x f32).
const LANES: usize = 8;

/// The Euclidean distance, summed in [`LANES`] fixed lanes and then across them: the same
/// order, so the same bits, on every machine.
fn distance(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    (acc.iter().sum::<f32>() + tail).sqrt()
}

/// The best match of `query` (`query.len() / dim` vectors) inside `series` (`series.len() /
/// dim` vectors), both flattened row by row; `None` when either is empty or `dim` is 0.
pub fn subsequence(query: &[f32], series: &[f32], dim: usize) -> Option<Match> {
    if dim == 0 || query.len() < dim || series.len() < dim {
        return None;
    }
    let (m, n) = (query.len() / dim, series.len() / dim);
    let q = |i: usize| &query[i * dim..(i + 1) * dim];
    let s = |j: usize| &series[j * dim..(j + 1) * dim];
    // Accumulated cost and the start of the path reaching each cell, for the previous row and
    // the current one.
    let mut prev: Vec<f32> = (0..n).map(|j| distance(q(0), s(j))).collect();
    let mut prev_start: Vec<usize> = (0..n).collect();
    let mut cur = vec![0.0f32; n];
    let mut cur_start = vec![0usize; n];
    for i in 1..m {
        let qi = q(i);
        cur[0] = prev[0] + distance(qi, s(0));
        cur_start[0] = prev_start[0];
        for j in 1..n {
            let (diag, up, left) = (prev[j - 1], prev[j], cur[j - 1]);
            let (best, start) = if diag <= up && diag <= left {
                (diag, prev_start[j - 1])
            } else if up <= left {
                (up, prev_start[j])
            } else {
                (left, cur_start[j - 1])
            };
            cur[j] = best + distance(qi, s(j));
            cur_start[j] = start;
        }
        std::mem::swap(&mut prev, &mut cur);
        std::mem::swap(&mut prev_start, &mut cur_start);
    }
    let mut end = 0;
    for j in 1..n {
        if prev[j] < prev[end] {
            end = j;
        }
    }
    Some(Match {
        cost: prev[end] / m as f32,
        start: prev_start[end],
        end,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every monotone path from any start to any end, enumerated: the definition itself.
    fn brute(query: &[f32], series: &[f32], dim: usize) -> (f32, usize, usize) {
        let (m, n) = (query.len() / dim, series.len() / dim);
        let c = |i: usize, j: usize| distance(&query[i * dim..][..dim], &series[j * dim..][..dim]);
        let mut best = (f32::INFINITY, 0, 0);
        for start in 0..n {
            // Full DTW of the query against series[start..=end], path pinned at both ends.
            let mut d = vec![vec![f32::INFINITY; n]; m];
            for i in 0..m {
                for j in start..n {
                    let here = c(i, j);
                    d[i][j] = if i == 0 && j == start {
                        here
                    } else {
                        let mut b = f32::INFINITY;
                        if i > 0 && j > start {
                            b = b.min(d[i - 1][j - 1]);
                        }
                        if i > 0 {
                            b = b.min(d[i - 1][j]);
                        }
                        if j > start {
                            b = b.min(d[i][j - 1]);
                        }
                        b + here
                    };
                }
            }
            for end in start..n {
                if d[m - 1][end] < best.0 - 1e-6 {
                    best = (d[m - 1][end], start, end);
                }
            }
        }
        (best.0 / m as f32, best.1, best.2)
    }

    #[test]
    fn matches_the_exhaustive_search_over_every_start_and_end() {
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
        };
        for (m, n, dim) in [
            (1, 1, 1),
            (3, 9, 2),
            (5, 12, 3),
            (4, 4, 2),
            (7, 20, 4),
            (6, 3, 2),
        ] {
            let query: Vec<f32> = (0..m * dim).map(|_| next()).collect();
            let series: Vec<f32> = (0..n * dim).map(|_| next()).collect();
            let got = subsequence(&query, &series, dim).unwrap();
            let (cost, _, _) = brute(&query, &series, dim);
            assert!(
                (got.cost - cost).abs() <= 1e-5 * cost.max(1.0),
                "{m}x{n}: {} vs {cost}",
                got.cost
            );
            assert!(got.start <= got.end && got.end < n);
        }
    }

    #[test]
    fn a_query_cut_from_the_series_is_found_where_it_was_cut() {
        let dim = 2;
        let series: Vec<f32> = (0..30)
            .flat_map(|j| [(j as f32).sin() * 3.0, j as f32 * 0.1])
            .collect();
        let query = series[11 * dim..18 * dim].to_vec();
        let got = subsequence(&query, &series, dim).unwrap();
        assert_eq!((got.start, got.end), (11, 17));
        assert_eq!(got.cost, 0.0);
        // Slowed down (every frame twice) it still lands on the same span.
        let slow: Vec<f32> = query.chunks(dim).flat_map(|v| [v, v].concat()).collect();
        let got = subsequence(&slow, &series, dim).unwrap();
        assert_eq!((got.start, got.end), (11, 17));
        assert!(subsequence(&[], &series, dim).is_none());
    }
}
