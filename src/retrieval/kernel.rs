//! The exact Euclidean distance kernel behind retrieval: for every prior vector its nearest
//! target ([`nearest`], the FlowRetrieval score) and for every target its `k` nearest prior
//! vectors ([`knn`], the appendix's k-NN variant); [`density`] sums Gaussian kernel values
//! over the same tiles (the density-ratio cut).
//!
//! All run the same cache-blocked tile: 12 (AVX-512) or 4 (portable / AVX2) prior rows against
//! 32 targets, accumulating `x . y` with FMAs in registers over the whole dimension, then
//! `||y||^2 - 2 x . y` (the row's `||x||^2` does not change which target is nearest; the k-NN
//! side, ranking rows for one target, adds it). Targets
//! are packed once into tiles of 32 (`[tile][dim][32]`) so each step of the dimension loads
//! two vectors of targets and broadcasts one value per prior row; prior rows are read in place
//! (Arrow's value buffer, no copy). A block of tiles sized to stay in L2 is swept by all rows of
//! a chunk before the next block; chunks run in parallel on the rayon pool.
//!
//! Cancellation: the GEMM form loses digits when a distance is small beside the norms, so the
//! form only *chooses* the neighbours; every distance returned is recomputed directly as
//! `sqrt(sum (x - y)^2)` from the original vectors, so it matches a direct computation to float
//! rounding (tested). Ties break toward the lower index, whatever the thread count.

use rayon::prelude::*;

/// Targets per tile: two AVX-512 vectors, four AVX2 vectors.
pub const TILE_LANES: usize = 32;
/// Prior rows per register block of the AVX-512 tile: 12 rows x 2 vectors = 24 accumulators of
/// the 32 registers, leaving room for the two target vectors and the broadcasts (measured at
/// n = 1e6, m = 2000, d = 64 on one core: 8 rows 83 GFLOP/s, 12 rows 92, 14 rows 83).
const ROWS_AVX512: usize = 12;
/// Prior rows per block of the portable tile (compiled for AVX2 + FMA when available: 4 rows
/// x 4 vectors = 16 accumulators, the whole AVX2 register file but for loads).
const ROWS_PORTABLE: usize = 4;
/// Bytes of packed targets swept by a chunk's rows before the next block: half of a 2 MiB
/// L2, the smallest L2 of the server cores this runs on.
const TARGET_BLOCK_BYTES: usize = 1 << 20;
/// Prior rows per parallel task: large enough that a task's setup and its share of the
/// target block's L2 misses vanish, small enough to balance two to a few dozen cores.
const CHUNK_ROWS: usize = 2048;

/// Errors of the kernel: malformed input, named by what was wrong.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KernelError {
    #[error("vector dimension must be at least 1")]
    ZeroDimension,
    #[error("{what}: {len} values are not a whole number of {dim}-dimensional vectors")]
    Ragged {
        what: &'static str,
        len: usize,
        dim: usize,
    },
    #[error("the target set is empty")]
    EmptyTargets,
    #[error("{what} vector {row} has a non-finite value ({value}) at position {position}")]
    NonFinite {
        what: &'static str,
        row: usize,
        position: usize,
        value: f32,
    },
    #[error("prior vectors have dimension {prior} but the targets have {target}")]
    DimensionMismatch { prior: usize, target: usize },
    #[error("more than {max} vectors in one set", max = u32::MAX)]
    TooMany,
}

/// The instruction set a [`TargetSet`] runs with: the best the CPU has, found at run time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F: 16-lane FMAs, 8 x 32 tiles.
    Avx512,
    /// AVX2 + FMA: the portable tile compiled for 8-lane FMAs.
    Avx2,
    /// Baseline code (SSE2 on x86-64, NEON on aarch64 by auto-vectorisation).
    Portable,
}

impl Isa {
    /// The best instruction set this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// Every instruction set this CPU can run, best first (for tests and benchmarks).
    pub fn available() -> Vec<Isa> {
        let best = Isa::detect();
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .skip_while(|i| *i != best)
            .collect()
    }

    /// The name benchmarks print.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }
}

/// The set searched against, packed once: the targets of [`nearest`] (each prior row's nearest
/// target) and of [`knn`] (each target's nearest prior rows).
#[derive(Debug, Clone)]
pub struct TargetSet {
    dim: usize,
    len: usize,
    isa: Isa,
    /// `[tile][dim][TILE_LANES]`; lanes past `len` are zero.
    tiles: Vec<f32>,
    /// `||y||^2` per lane; `+inf` past `len`, so padding is never nearest.
    norms: Vec<f32>,
    /// The vectors as given, row-major, for the direct recomputation of distances.
    rows: Vec<f32>,
}

/// Checks that `values` is a whole number of finite `dim`-vectors; returns how many.
pub fn check_vectors(what: &'static str, values: &[f32], dim: usize) -> Result<usize, KernelError> {
    if dim == 0 {
        return Err(KernelError::ZeroDimension);
    }
    if !values.len().is_multiple_of(dim) {
        return Err(KernelError::Ragged {
            what,
            len: values.len(),
            dim,
        });
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(KernelError::NonFinite {
            what,
            row: i / dim,
            position: i % dim,
            value: values[i],
        });
    }
    let n = values.len() / dim;
    if n > u32::MAX as usize {
        return Err(KernelError::TooMany);
    }
    Ok(n)
}

impl TargetSet {
    /// Packs `rows` (row-major `dim`-vectors) for the best instruction set of this CPU.
    pub fn new(rows: &[f32], dim: usize) -> Result<TargetSet, KernelError> {
        TargetSet::with_isa(rows, dim, Isa::detect())
    }

    /// Packs `rows` for a given instruction set (which the CPU must support; [`Isa::available`]).
    pub fn with_isa(rows: &[f32], dim: usize, isa: Isa) -> Result<TargetSet, KernelError> {
        let len = check_vectors("target", rows, dim)?;
        if len == 0 {
            return Err(KernelError::EmptyTargets);
        }
        let n_tiles = len.div_ceil(TILE_LANES);
        let mut tiles = vec![0f32; n_tiles * dim * TILE_LANES];
        let mut norms = vec![f32::INFINITY; n_tiles * TILE_LANES];
        for (j, row) in rows.chunks_exact(dim).enumerate() {
            let (tile, lane) = (j / TILE_LANES, j % TILE_LANES);
            let base = tile * dim * TILE_LANES;
            for (k, &v) in row.iter().enumerate() {
                tiles[base + k * TILE_LANES + lane] = v;
            }
            norms[j] = row.iter().map(|v| v * v).sum();
        }
        Ok(TargetSet {
            dim,
            len,
            isa,
            tiles,
            norms,
            rows: rows.to_vec(),
        })
    }

    /// Vector dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of target vectors.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: an empty set is refused by [`TargetSet::new`].
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The instruction set the kernel runs with.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    fn n_tiles(&self) -> usize {
        self.norms.len() / TILE_LANES
    }

    /// Tiles per L2-sized block.
    fn block_tiles(&self) -> usize {
        (TARGET_BLOCK_BYTES / (self.dim * TILE_LANES * 4)).max(1)
    }

    fn row(&self, j: usize) -> &[f32] {
        &self.rows[j * self.dim..(j + 1) * self.dim]
    }
}

/// A prior row's nearest target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Nearest {
    /// Euclidean distance, recomputed directly from the two vectors.
    pub distance: f32,
    /// Index of the nearest target (the lowest of equally near ones).
    pub target: u32,
}

/// One of a target's nearest prior rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// Index of the prior row.
    pub prior: u32,
    /// Euclidean distance, recomputed directly from the two vectors.
    pub distance: f32,
}

/// Direct Euclidean distance.
pub fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f32>()
        .sqrt()
}

fn check_prior(prior: &[f32], targets: &TargetSet) -> Result<usize, KernelError> {
    check_vectors("prior", prior, targets.dim)
}

/// For every prior vector (row-major, the targets' dimension), its nearest target. Runs on
/// the current rayon pool.
pub fn nearest(prior: &[f32], targets: &TargetSet) -> Result<Vec<Nearest>, KernelError> {
    let n = check_prior(prior, targets)?;
    let d = targets.dim;
    let mut out = vec![
        Nearest {
            distance: f32::INFINITY,
            target: 0
        };
        n
    ];
    prior
        .par_chunks(CHUNK_ROWS * d)
        .zip(out.par_chunks_mut(CHUNK_ROWS))
        .for_each(|(x, o)| nearest_chunk(x, targets, o));
    Ok(out)
}

/// For every target, its `k` nearest prior vectors, nearest first (fewer when the prior has
/// fewer than `k` rows).
pub fn knn(
    prior: &[f32],
    targets: &TargetSet,
    k: usize,
) -> Result<Vec<Vec<Neighbour>>, KernelError> {
    let n = check_prior(prior, targets)?;
    let d = targets.dim;
    if k == 0 || n == 0 {
        return Ok(vec![Vec::new(); targets.len]);
    }
    let best = prior
        .par_chunks(CHUNK_ROWS * d)
        .enumerate()
        .fold(
            || TopK::new(targets.n_tiles() * TILE_LANES, k),
            |mut acc, (c, x)| {
                knn_chunk(x, (c * CHUNK_ROWS) as u32, targets, &mut acc);
                acc
            },
        )
        .reduce(|| TopK::new(targets.n_tiles() * TILE_LANES, k), TopK::merge);
    Ok(best
        .lists
        .into_iter()
        .take(targets.len)
        .enumerate()
        .map(|(j, list)| {
            let y = targets.row(j);
            let mut exact: Vec<Neighbour> = list
                .into_iter()
                .map(|(_, i)| Neighbour {
                    prior: i,
                    distance: l2(&prior[i as usize * d..(i as usize + 1) * d], y),
                })
                .collect();
            exact.sort_by(|a, b| {
                a.distance
                    .total_cmp(&b.distance)
                    .then(a.prior.cmp(&b.prior))
            });
            exact
        })
        .collect())
}

/// Per target, the `k` best `(score, prior index)` so far, sorted, and the score a candidate
/// must beat.
struct TopK {
    k: usize,
    lists: Vec<Vec<(f32, u32)>>,
    threshold: Vec<f32>,
}

impl TopK {
    fn new(lanes: usize, k: usize) -> TopK {
        TopK {
            k,
            lists: vec![Vec::with_capacity(k + 1); lanes],
            threshold: vec![f32::INFINITY; lanes],
        }
    }

    /// Candidates arrive in increasing prior order within one accumulator, so a strict `<`
    /// against the k-th score keeps the lower index among equal scores.
    fn insert(&mut self, target: usize, score: f32, prior: u32) {
        let list = &mut self.lists[target];
        let at = list.partition_point(|&(s, i)| (s, i) < (score, prior));
        list.insert(at, (score, prior));
        list.truncate(self.k);
        if list.len() == self.k {
            self.threshold[target] = list[self.k - 1].0;
        }
    }

    fn merge(mut self, other: TopK) -> TopK {
        for (j, theirs) in other.lists.into_iter().enumerate() {
            let mine = std::mem::take(&mut self.lists[j]);
            let mut all: Vec<(f32, u32)> = mine.into_iter().chain(theirs).collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            all.truncate(self.k);
            if all.len() == self.k {
                self.threshold[j] = all[self.k - 1].0;
            }
            self.lists[j] = all;
        }
        self
    }
}

/// One block of `R` rows against one tile: `out[r][lane] = ||y||^2 - 2 x_r . y_lane`.
#[inline(always)]
fn tile_portable<const R: usize>(
    x: &[f32],
    d: usize,
    tile: &[f32],
    norms: &[f32],
    out: &mut [[f32; TILE_LANES]; R],
) {
    let mut acc = [[0f32; TILE_LANES]; R];
    for (k, y) in tile.chunks_exact(TILE_LANES).take(d).enumerate() {
        for r in 0..R {
            let xv = x[r * d + k];
            for l in 0..TILE_LANES {
                acc[r][l] += xv * y[l];
            }
        }
    }
    for r in 0..R {
        for l in 0..TILE_LANES {
            out[r][l] = norms[l] - 2.0 * acc[r][l];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn tile_avx512(
    x: &[f32],
    d: usize,
    tile: &[f32],
    norms: &[f32],
    out: &mut [[f32; TILE_LANES]; ROWS_AVX512],
) {
    use std::arch::x86_64::*;
    assert!(
        x.len() >= ROWS_AVX512 * d && tile.len() >= d * TILE_LANES && norms.len() >= TILE_LANES
    );
    let acc = dots_avx512(x, d, tile);
    let minus_two = _mm512_set1_ps(-2.0);
    // SAFETY: norms holds at least 32 values (asserted above); out rows are 32 floats.
    unsafe {
        let n0 = _mm512_loadu_ps(norms.as_ptr());
        let n1 = _mm512_loadu_ps(norms.as_ptr().add(16));
        for (a, o) in acc.iter().zip(out.iter_mut()) {
            _mm512_storeu_ps(o.as_mut_ptr(), _mm512_fmadd_ps(a[0], minus_two, n0));
            _mm512_storeu_ps(o.as_mut_ptr().add(16), _mm512_fmadd_ps(a[1], minus_two, n1));
        }
    }
}

/// `x_r . y_lane` for the 12 rows of `x` and the 32 targets of `tile`, in registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn dots_avx512(x: &[f32], d: usize, tile: &[f32]) -> [[std::arch::x86_64::__m512; 2]; ROWS_AVX512] {
    use std::arch::x86_64::*;
    assert!(x.len() >= ROWS_AVX512 * d && tile.len() >= d * TILE_LANES);
    let mut acc = [[_mm512_setzero_ps(); 2]; ROWS_AVX512];
    let (xp, yp) = (x.as_ptr(), tile.as_ptr());
    for k in 0..d {
        // SAFETY: k < d, so k * 32 + 31 < tile.len() and r * d + k < x.len() (asserted above).
        unsafe {
            let y0 = _mm512_loadu_ps(yp.add(k * TILE_LANES));
            let y1 = _mm512_loadu_ps(yp.add(k * TILE_LANES + 16));
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*xp.add(r * d + k));
                a[0] = _mm512_fmadd_ps(xb, y0, a[0]);
                a[1] = _mm512_fmadd_ps(xb, y1, a[1]);
            }
        }
    }
    acc
}

/// The AVX-512 tile fused with the nearest-target epilogue: per row and lane, the best score
/// so far and the tile it came from, updated in place (no score tile is stored).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn nearest_tile_avx512(
    x: &[f32],
    d: usize,
    tile: &[f32],
    norms: &[f32],
    t: u32,
    best: &mut [[f32; TILE_LANES]; ROWS_AVX512],
    from: &mut [[u32; TILE_LANES]; ROWS_AVX512],
) {
    use std::arch::x86_64::*;
    assert!(
        x.len() >= ROWS_AVX512 * d && tile.len() >= d * TILE_LANES && norms.len() >= TILE_LANES
    );
    let acc = dots_avx512(x, d, tile);
    let minus_two = _mm512_set1_ps(-2.0);
    let tv = _mm512_set1_epi32(t as i32);
    // SAFETY: norms holds at least 32 values (asserted above); best and from rows are 32 wide.
    unsafe {
        let n = [
            _mm512_loadu_ps(norms.as_ptr()),
            _mm512_loadu_ps(norms.as_ptr().add(16)),
        ];
        for r in 0..ROWS_AVX512 {
            for h in 0..2 {
                let v = _mm512_fmadd_ps(acc[r][h], minus_two, n[h]);
                let bp = best[r].as_mut_ptr().add(16 * h);
                let fp = from[r].as_mut_ptr().add(16 * h) as *mut i32;
                let b = _mm512_loadu_ps(bp);
                let lt = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, b);
                _mm512_storeu_ps(bp, _mm512_min_ps(v, b));
                _mm512_mask_storeu_epi32(fp, lt, tv);
            }
        }
    }
}

/// The portable tile followed by the nearest-target epilogue (see [`nearest_tile_avx512`]).
#[inline(always)]
fn nearest_tile_portable<const R: usize>(
    x: &[f32],
    d: usize,
    tile: &[f32],
    norms: &[f32],
    t: u32,
    best: &mut [[f32; TILE_LANES]; R],
    from: &mut [[u32; TILE_LANES]; R],
) {
    let mut scores = [[0f32; TILE_LANES]; R];
    tile_portable::<R>(x, d, tile, norms, &mut scores);
    for r in 0..R {
        for l in 0..TILE_LANES {
            let lt = scores[r][l] < best[r][l];
            best[r][l] = if lt { scores[r][l] } else { best[r][l] };
            from[r][l] = if lt { t } else { from[r][l] };
        }
    }
}

/// Rows of a chunk, `R` at a time; the last partial block runs on zero-padded copies.
#[inline(always)]
fn for_row_blocks<const R: usize>(x: &[f32], d: usize, mut f: impl FnMut(usize, usize, &[f32])) {
    let n = x.len() / d;
    let full = n / R * R;
    for r0 in (0..full).step_by(R) {
        f(r0, R, &x[r0 * d..(r0 + R) * d]);
    }
    if full < n {
        let mut pad = vec![0f32; R * d];
        pad[..(n - full) * d].copy_from_slice(&x[full * d..]);
        f(full, n - full, &pad);
    }
}

#[inline(always)]
fn nearest_chunk_with<const R: usize>(
    x: &[f32],
    targets: &TargetSet,
    out: &mut [Nearest],
    update: impl Fn(
        &[f32],
        usize,
        &[f32],
        &[f32],
        u32,
        &mut [[f32; TILE_LANES]; R],
        &mut [[u32; TILE_LANES]; R],
    ),
) {
    let d = targets.dim;
    let tile_len = d * TILE_LANES;
    let mut best = vec![(f32::INFINITY, u32::MAX); out.len()];
    let block = targets.block_tiles();
    for t0 in (0..targets.n_tiles()).step_by(block) {
        let t1 = (t0 + block).min(targets.n_tiles());
        for_row_blocks::<R>(x, d, |r0, rows, xb| {
            let mut lane_best = [[f32::INFINITY; TILE_LANES]; R];
            let mut lane_tile = [[0u32; TILE_LANES]; R];
            for t in t0..t1 {
                update(
                    xb,
                    d,
                    &targets.tiles[t * tile_len..(t + 1) * tile_len],
                    &targets.norms[t * TILE_LANES..(t + 1) * TILE_LANES],
                    t as u32,
                    &mut lane_best,
                    &mut lane_tile,
                );
            }
            for r in 0..rows {
                let b = &mut best[r0 + r];
                for l in 0..TILE_LANES {
                    let j = lane_tile[r][l] * TILE_LANES as u32 + l as u32;
                    if (lane_best[r][l], j) < *b && lane_best[r][l].is_finite() {
                        *b = (lane_best[r][l], j);
                    }
                }
            }
        });
    }
    for (r, (o, &(_, j))) in out.iter_mut().zip(&best).enumerate() {
        *o = if j == u32::MAX {
            Nearest {
                distance: f32::NAN,
                target: u32::MAX,
            }
        } else {
            Nearest {
                distance: l2(&x[r * d..(r + 1) * d], targets.row(j as usize)),
                target: j,
            }
        };
    }
}

#[inline(always)]
fn knn_chunk_with<const R: usize>(
    x: &[f32],
    base: u32,
    targets: &TargetSet,
    acc: &mut TopK,
    tile_fn: impl Fn(&[f32], usize, &[f32], &[f32], &mut [[f32; TILE_LANES]; R]),
) {
    let d = targets.dim;
    let tile_len = d * TILE_LANES;
    let mut scores = [[0f32; TILE_LANES]; R];
    let block = targets.block_tiles();
    for t0 in (0..targets.n_tiles()).step_by(block) {
        let t1 = (t0 + block).min(targets.n_tiles());
        for_row_blocks::<R>(x, d, |r0, rows, xb| {
            // Unlike the nearest target of one row, the nearest rows of one target depend on
            // each row's own norm.
            let mut x_norm = [0f32; R];
            for (r, n) in x_norm.iter_mut().enumerate() {
                *n = xb[r * d..(r + 1) * d].iter().map(|v| v * v).sum();
            }
            for t in t0..t1 {
                tile_fn(
                    xb,
                    d,
                    &targets.tiles[t * tile_len..(t + 1) * tile_len],
                    &targets.norms[t * TILE_LANES..(t + 1) * TILE_LANES],
                    &mut scores,
                );
                let lanes = t * TILE_LANES..(t + 1) * TILE_LANES;
                for (r, s) in scores.iter_mut().enumerate().take(rows) {
                    for v in s.iter_mut() {
                        *v += x_norm[r];
                    }
                    let thr = &acc.threshold[lanes.clone()];
                    let any = s.iter().zip(thr).fold(false, |a, (v, t)| a | (v < t));
                    if any {
                        for (l, &v) in s.iter().enumerate() {
                            if v < acc.threshold[lanes.start + l] {
                                acc.insert(lanes.start + l, v, base + (r0 + r) as u32);
                            }
                        }
                    }
                }
            }
        });
    }
}

/// Defines `$name(args)`, which runs the generic `$with::<R>` with the best tile this CPU has,
/// each compiled inside a `#[target_feature]` function so the epilogue loops vectorise too.
macro_rules! dispatch {
    ($name:ident, $with:ident, $avx512:ident => $fast:expr, $avx2:ident, $portable:ident => $slow:expr,
     isa of $set:ident ($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        fn $avx512($($arg: $ty),*) {
            $with::<ROWS_AVX512>($($arg),*, $fast)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2($($arg: $ty),*) {
            $with::<ROWS_PORTABLE>($($arg),*, $slow)
        }

        fn $portable($($arg: $ty),*) {
            $with::<ROWS_PORTABLE>($($arg),*, $slow)
        }

        fn $name($($arg: $ty),*) {
            match $set.isa {
                // SAFETY: a TargetSet's isa is one the CPU supports (`Isa::detect` or, for
                // `with_isa`, the caller's promise checked by `Isa::available`).
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { $avx512($($arg),*) },
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 => unsafe { $avx2($($arg),*) },
                _ => $portable($($arg),*),
            }
        }
    };
}

dispatch!(nearest_chunk, nearest_chunk_with,
    nearest_avx512 => |x, d, t, n, i, b, f| nearest_tile_avx512(x, d, t, n, i, b, f),
    nearest_avx2, nearest_portable => nearest_tile_portable::<ROWS_PORTABLE>,
    isa of targets (
    x: &[f32], targets: &TargetSet, out: &mut [Nearest]
));
dispatch!(knn_chunk, knn_chunk_with,
    knn_avx512 => |x, d, t, n, o| tile_avx512(x, d, t, n, o),
    knn_avx2, knn_portable => tile_portable::<ROWS_PORTABLE>,
    isa of targets (
    x: &[f32], base: u32, targets: &TargetSet, acc: &mut TopK
));

// After `dispatch!`, which it uses.
pub mod density;

/// Under Miri (an interpreter, thousands of times slower than the compiled tests), test cases
/// of more than this many multiply-adds (rows x targets x dimensions) are left out: each took
/// minutes there, while the smaller cases reach the same code (full and partial tiles, the
/// remainder rows).
#[cfg(test)]
pub(crate) const MIRI_MAX_CASE_WORK: usize = 20_000;

/// Whether a test case of `work` multiply-adds is left out under Miri.
#[cfg(test)]
pub(crate) fn too_slow_for_miri(work: usize) -> bool {
    cfg!(miri) && work > MIRI_MAX_CASE_WORK
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rng;

    fn random(n: usize, d: usize, seed: u64) -> Vec<f32> {
        (0..n * d).map(|i| rng::normal(seed, 0, i as u64)).collect()
    }

    fn brute_nearest(prior: &[f32], targets: &[f32], d: usize) -> Vec<(f32, u32)> {
        prior
            .chunks_exact(d)
            .map(|x| {
                targets
                    .chunks_exact(d)
                    .enumerate()
                    .map(|(j, y)| (l2(x, y), j as u32))
                    .fold(
                        (f32::INFINITY, u32::MAX),
                        |a, b| if b.0 < a.0 { b } else { a },
                    )
            })
            .collect()
    }

    #[test]
    fn nearest_matches_brute_force_on_every_isa() {
        for &(n, m, d) in &[
            (1, 1, 1),
            (37, 5, 3),
            (300, 70, 17),
            (1000, 100, 64),
            (129, 33, 128),
            // A full tile of 32 targets and a partial one, small enough for Miri.
            (13, 33, 3),
        ] {
            if too_slow_for_miri(n * m * d) {
                continue;
            }
            let prior = random(n, d, 1);
            let targets = random(m, d, 2);
            let want = brute_nearest(&prior, &targets, d);
            for isa in Isa::available() {
                let set = TargetSet::with_isa(&targets, d, isa).unwrap();
                let got = nearest(&prior, &set).unwrap();
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let tol = 1e-5 * w.0.max(1.0);
                    assert!(
                        (g.distance - w.0).abs() <= tol,
                        "{isa:?} n={n} m={m} d={d} row {i}: {} vs {}",
                        g.distance,
                        w.0
                    );
                    // The chosen target is exactly as near as the best, to rounding.
                    let chosen = l2(
                        &prior[i * d..(i + 1) * d],
                        &targets[g.target as usize * d..][..d],
                    );
                    assert!((chosen - w.0).abs() <= tol);
                }
            }
        }
    }

    #[test]
    fn small_distances_survive_cancellation() {
        // Prior rows a hair away from large-norm targets: the GEMM form alone would lose them.
        let d = 64;
        let targets: Vec<f32> = random(50, d, 3).iter().map(|v| v * 100.0 + 500.0).collect();
        let prior: Vec<f32> = targets
            .iter()
            .enumerate()
            .map(|(i, v)| v + if i % d == 0 { 1e-3 } else { 0.0 })
            .collect();
        let set = TargetSet::new(&targets, d).unwrap();
        for (i, g) in nearest(&prior, &set).unwrap().iter().enumerate() {
            assert_eq!(g.target as usize, i);
            assert!((g.distance - 1e-3).abs() < 1e-4, "{}", g.distance);
        }
    }

    #[test]
    // Several chunks of 2,048 rows per thread: millions of multiply-adds, hours under Miri; the
    // cases above run the same code on one chunk.
    #[cfg_attr(miri, ignore = "too slow under Miri")]
    fn ties_break_to_the_lower_index_whatever_the_thread_count() {
        let d = 8;
        let mut targets = random(64, d, 4);
        let copy = targets[..d].to_vec();
        targets[40 * d..41 * d].copy_from_slice(&copy);
        let prior = random(5000, d, 5);
        let set = TargetSet::new(&targets, d).unwrap();
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    (
                        nearest(&prior, &set).unwrap(),
                        knn(&prior, &set, 7).unwrap(),
                    )
                })
        };
        let (a, ka) = run(1);
        let (b, kb) = run(2);
        assert_eq!(a, b);
        assert_eq!(ka, kb);
        assert!(a.iter().all(|x| x.target != 40));
    }

    #[test]
    fn knn_matches_brute_force_on_every_isa() {
        for &(n, m, d, k) in &[
            (10, 3, 2, 4),
            (5000, 40, 16, 10),
            (300, 33, 64, 300),
            (7, 2, 5, 20),
            (13, 33, 3, 5),
        ] {
            if too_slow_for_miri(n * m * d) {
                continue;
            }
            let prior = random(n, d, 6);
            let targets = random(m, d, 7);
            for isa in Isa::available() {
                let set = TargetSet::with_isa(&targets, d, isa).unwrap();
                let got = knn(&prior, &set, k).unwrap();
                assert_eq!(got.len(), m);
                for (j, list) in got.iter().enumerate() {
                    let y = &targets[j * d..(j + 1) * d];
                    let mut all: Vec<(f32, u32)> = prior
                        .chunks_exact(d)
                        .enumerate()
                        .map(|(i, x)| (l2(x, y), i as u32))
                        .collect();
                    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    assert_eq!(list.len(), k.min(n));
                    for (g, w) in list.iter().zip(&all) {
                        assert!(
                            (g.distance - w.0).abs() <= 1e-5 * w.0.max(1.0),
                            "{isa:?} {j}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn bad_input_is_refused_with_its_position() {
        assert_eq!(
            TargetSet::new(&[], 4).unwrap_err(),
            KernelError::EmptyTargets
        );
        assert_eq!(
            TargetSet::new(&[1.0; 4], 0).unwrap_err(),
            KernelError::ZeroDimension
        );
        assert!(matches!(
            TargetSet::new(&[1.0; 5], 2),
            Err(KernelError::Ragged { .. })
        ));
        let err = TargetSet::new(&[1.0, 2.0, f32::NAN, 4.0], 2).unwrap_err();
        assert_eq!(
            err.to_string(),
            "target vector 1 has a non-finite value (NaN) at position 0"
        );
        let set = TargetSet::new(&[1.0, 2.0], 2).unwrap();
        assert!(matches!(
            nearest(&[1.0, 2.0, 3.0], &set),
            Err(KernelError::Ragged { .. })
        ));
        assert!(nearest(&[f32::INFINITY, 0.0], &set)
            .unwrap_err()
            .to_string()
            .contains("prior vector 0"));
    }
}
