//! Counter-based random numbers: every draw is a pure function of `(seed, stream, index)`.
//!
//! Training needs randomness (initial weights, the VAE's reparameterisation noise, batch
//! order) that is reproducible whatever the thread count and that a resumed run continues
//! exactly. With a counter-based generator the "RNG state" is the step counter: a checkpoint
//! that records the step resumes the same stream, and parallel draws need no shared state.

/// SplitMix64's finaliser (Steele, Lea, Flood 2014): a bijective 64-bit mixer whose output
/// passes BigCrush when fed a counter.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// SplitMix64's increment (the golden ratio in 64 bits), separating the streams' counters.
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// 64 random bits for draw `index` of `stream` under `seed`.
#[inline]
pub fn bits(seed: u64, stream: u64, index: u64) -> u64 {
    mix(mix(seed ^ mix(stream.wrapping_mul(GOLDEN))).wrapping_add(index.wrapping_mul(GOLDEN)))
}

/// A uniform draw in `[0, 1)` with 53 random bits.
#[inline]
pub fn uniform(seed: u64, stream: u64, index: u64) -> f64 {
    (bits(seed, stream, index) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal draw (Box-Muller on two independent uniforms of the same counter).
#[inline]
pub fn normal(seed: u64, stream: u64, index: u64) -> f32 {
    let u1 = 1.0 - uniform(seed, stream, 2 * index);
    let u2 = uniform(seed, stream, 2 * index + 1);
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// A uniformly random permutation of `0..n` (Fisher-Yates driven by `(seed, stream)`).
pub fn permutation(seed: u64, stream: u64, n: usize) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        // Lemire's multiply-shift maps 64 bits onto 0..=i with negligible bias for i < 2^32.
        let j = ((bits(seed, stream, i as u64) as u128 * (i as u128 + 1)) >> 64) as usize;
        p.swap(i, j);
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_have_unit_moments_and_streams_differ() {
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|i| normal(7, 1, i) as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
        assert_ne!(normal(7, 1, 0), normal(7, 2, 0));
        assert_ne!(normal(7, 1, 0), normal(8, 1, 0));
        assert_eq!(normal(7, 1, 5), normal(7, 1, 5));
    }

    #[test]
    fn permutations_are_permutations() {
        let mut p = permutation(1, 2, 1000);
        assert_ne!(p, (0..1000).collect::<Vec<_>>());
        p.sort();
        assert_eq!(p, (0..1000).collect::<Vec<_>>());
    }
}
