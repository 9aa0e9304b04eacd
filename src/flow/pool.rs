//! Block-mean pooling of flow fields: how a field is stored on a coarser grid than it was
//! estimated at, and how consumers pool stored fields down to their own input size.
//!
//! Values are averaged, not rescaled: a pooled field is still in pixels of the resolution the
//! flow was estimated at, so pooling the same field in the flow stage or in a reader gives the
//! same numbers (the same additions in the same order).

/// Averages `pool x pool` blocks of `n` interleaved `(u, v)` fields of `height x width`,
/// each field becoming `(height / pool) x (width / pool)`; rows and columns past the last
/// whole block are dropped. `pool == 1` returns the fields as they are.
///
/// Each output value is the sum of its block in row-major order, times `1 / pool²`.
pub fn pool_fields(raw: &[f32], n: usize, height: usize, width: usize, pool: usize) -> Vec<f32> {
    if pool <= 1 {
        return raw.to_vec();
    }
    let (ph, pw) = (height / pool, width / pool);
    let norm = 1.0 / (pool * pool) as f32;
    let mut out = vec![0.0f32; n * ph * pw * 2];
    for (field, dst) in raw
        .chunks_exact(2 * height * width)
        .zip(out.chunks_exact_mut(2 * ph * pw))
    {
        for y in 0..ph * pool {
            let row = &field[y * width * 2..][..pw * pool * 2];
            let drow = &mut dst[(y / pool) * pw * 2..][..pw * 2];
            for (x, uv) in row.chunks_exact(2).enumerate() {
                drow[(x / pool) * 2] += uv[0];
                drow[(x / pool) * 2 + 1] += uv[1];
            }
        }
        for v in dst.iter_mut() {
            *v *= norm;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooling_averages_blocks_per_channel() {
        // One 2x4 field: u = x, v = 10 y.
        let raw: Vec<f32> = (0..2)
            .flat_map(|y| (0..4).flat_map(move |x| [x as f32, 10.0 * y as f32]))
            .collect();
        let p = pool_fields(&raw, 1, 2, 4, 2);
        assert_eq!(p, vec![0.5, 5.0, 2.5, 5.0]);
        assert_eq!(pool_fields(&raw, 1, 2, 4, 1), raw);
    }

    #[test]
    fn pooling_twice_by_two_is_close_to_pooling_once_by_four() {
        let raw: Vec<f32> = (0..2 * 8 * 8)
            .map(|i| ((i * 37) % 11) as f32 * 0.3)
            .collect();
        let once = pool_fields(&raw, 1, 8, 8, 4);
        let twice = pool_fields(&pool_fields(&raw, 1, 8, 8, 2), 1, 4, 4, 2);
        for (a, b) in once.iter().zip(&twice) {
            assert!((a - b).abs() < 1e-5, "{a} {b}");
        }
    }
}
