//! GAE and the PPO losses against values computed by hand.

use candle_core::{Device, Tensor};
use navheads_lab::train::ppo::{PpoConfig, gae, losses};

#[test]
fn gae_matches_the_recursion_by_hand() {
    // Two environments, three steps, layout [t][env]; env 1 ends its episode at t = 1.
    let rewards = [1.0f32, 0.5, 0.0, 2.0, 1.0, -1.0];
    let values = [0.5f32, 0.2, 0.4, 0.1, 0.3, 0.6];
    let dones = [false, false, false, true, false, false];
    let last = [0.8f32, -0.2];
    let (g, l) = (0.9f32, 0.5f32);
    let (returns, adv) = gae(&rewards, &values, &dones, &last, 0.9, 0.5);
    // Env 0: t=2: 1 − 0.3 + 0.9·0.8 = 1.42; t=1: 0 − 0.4 + 0.9·(0.3 + 0.5·1.42) = 0.509;
    // t=0: 1 − 0.5 + 0.9·(0.4 + 0.5·0.509) = 1.08905.
    let a0 = [
        1.0 - 0.5 + g * (0.4 + l * (0.0 - 0.4 + g * (0.3 + l * 1.42))),
        0.0 - 0.4 + g * (0.3 + l * 1.42),
        1.42,
    ];
    // Env 1: t=2: −1 − 0.6 + 0.9·(−0.2) = −1.78; t=1 is terminal: 2 − 0.1 = 1.9;
    // t=0: 0.5 − 0.2 + 0.9·(0.1 + 0.5·1.9) = 1.245.
    let a1 = [
        0.5 - 0.2 + g * (0.1 + l * 1.9),
        2.0 - 0.1,
        -1.0 - 0.6 + g * -0.2,
    ];
    let raw = [a0[0], a1[0], a0[1], a1[1], a0[2], a1[2]];
    for i in 0..6 {
        assert!(
            (returns[i] - (raw[i] + values[i])).abs() < 1e-5,
            "return {i}"
        );
    }
    let mean = raw.iter().sum::<f32>() / 6.0;
    let std = (raw.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / 5.0).sqrt();
    for i in 0..6 {
        assert!(
            (adv[i] - (raw[i] - mean) / (std + 1e-8)).abs() < 1e-5,
            "advantage {i}"
        );
    }
}

#[test]
fn ppo_losses_by_hand() {
    let dev = Device::Cpu;
    let cfg = PpoConfig::default();
    let t = |v: &[f32]| Tensor::new(v, &dev).unwrap();
    // Ratios e^{0.1}, e^{−0.5}, e^{0.3}; advantages 1, −2, −1.
    let old = t(&[-1.0, -1.0, -2.0]);
    let new = t(&[-0.9, -1.5, -1.7]);
    let adv = t(&[1.0, -2.0, -1.0]);
    let values = t(&[0.5, 0.0, -1.0]);
    let returns = t(&[1.0, 1.0, 0.0]);
    let ent = Tensor::new(2.5f32, &dev).unwrap();
    let l = losses(&cfg, &new, &old, &adv, &values, &returns, &ent).unwrap();
    let r = [0.1f64.exp(), (-0.5f64).exp(), 0.3f64.exp()];
    let a = [1.0, -2.0, -1.0];
    let surrogate: f64 = (0..3)
        .map(|i| (r[i] * a[i]).min(r[i].clamp(0.8, 1.2) * a[i]))
        .sum::<f64>()
        / 3.0;
    let scalar = |x: &Tensor| f64::from(x.to_scalar::<f32>().unwrap());
    assert!((scalar(&l.policy) + surrogate).abs() < 1e-5);
    // Sample 2: r = 0.607 clipped to 0.8 for A < 0 takes min(−1.213, −1.6) = −1.6.
    assert!(((r[1] * a[1]).min(0.8 * a[1]) + 1.6).abs() < 1e-12);
    assert!((scalar(&l.value) - (0.25 + 1.0 + 1.0) / 3.0).abs() < 1e-6);
    assert!((scalar(&l.entropy) + 0.025).abs() < 1e-6);
    let kl: f64 = r
        .iter()
        .zip([0.1f64, -0.5, 0.3])
        .map(|(r, lr)| (r - 1.0) - lr)
        .sum::<f64>()
        / 3.0;
    assert!((l.kl - kl).abs() < 1e-6);
}
