//! Deterministic weight initialisation from a seed (candle's CPU RNG cannot be seeded).
//!
//! Element `k` of tensor number `t` is a pure function of `(seed, t, k)`: SplitMix64's
//! finaliser over `seed ^ (t << 40) ^ k`, the top 24 bits mapped exactly to [−1, 1), times
//! PyTorch's default bound 1/√fan_in (`kaiming_uniform(a=√5)` for weights and biases alike).
//! Being counter based, the same numbers are cheap to reproduce elsewhere:
//! `tests/fixtures/make_policy_fixture.py` does so with numpy, bit for bit.

/// One value of the stream in [−1, 1), exact in f32.
pub fn unit_uniform(seed: u64, tensor: u64, element: u64) -> f32 {
    let mut z = (seed ^ (tensor << 40) ^ element).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 * (1.0 / 8_388_608.0) - 1.0
}

/// `len` values for tensor number `tensor`, uniform in [−1/√fan_in, 1/√fan_in).
pub fn uniform_fan_in(seed: u64, tensor: u64, len: usize, fan_in: usize) -> Vec<f32> {
    let bound = 1.0f32 / (fan_in as f32).sqrt();
    (0..len as u64)
        .map(|k| unit_uniform(seed, tensor, k) * bound)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_is_deterministic_bounded_and_seed_dependent() {
        let a = uniform_fan_in(7, 3, 1000, 64);
        assert_eq!(a, uniform_fan_in(7, 3, 1000, 64));
        assert_ne!(a, uniform_fan_in(8, 3, 1000, 64));
        assert_ne!(a, uniform_fan_in(7, 4, 1000, 64));
        assert!(a.iter().all(|v| v.abs() <= 0.125));
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!(mean.abs() < 0.01, "mean {mean}");
        let spread = a.iter().map(|v| v * v).sum::<f32>() / a.len() as f32;
        // Uniform on [−b, b) has variance b²/3.
        assert!(
            (spread - 0.125f32.powi(2) / 3.0).abs() < 0.001,
            "variance {spread}"
        );
    }

    #[test]
    fn first_values_are_pinned() {
        // The same numbers that numpy computes in the fixture generator, so the two cannot drift
        // apart silently.
        assert_eq!(unit_uniform(0, 0, 0), 0.766_621_6);
        assert_eq!(unit_uniform(0, 0, 1), 0.133_123_04);
        assert_eq!(unit_uniform(0, 0, 2), 0.182_379_36);
        assert_eq!(unit_uniform(42, 5, 0), 0.711_219_1);
        assert_eq!(unit_uniform(42, 5, 1), -0.514_128_45);
    }
}
