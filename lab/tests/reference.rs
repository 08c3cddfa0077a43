//! The lab's candle networks against PyTorch (the robot runtime's fixture,
//! `controller/tests/fixtures/make_policy_fixture.py`), and the robot's CPU path against them.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use navheads_controller::policy::{Actor, CpuActor, Critic, FusionPrecision, NetworkWeights};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../controller/tests/fixtures/reference.safetensors"
);

fn fixture() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(FIXTURE, &Device::Cpu).expect("fixture loads")
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn actor_and_critic_forward_match_pytorch() {
    let t = fixture();
    let dev = Device::Cpu;
    let (costmap, goal) = (&t["policy.costmap"], &t["policy.goal"]);
    let actor = Actor::seeded(2026, &dev).unwrap();
    let critic = Critic::seeded(2027, &dev).unwrap();
    let action = actor.forward(costmap, goal).unwrap();
    let value = critic.forward(costmap, goal).unwrap();
    // The samples differ by ~1e-3 in the reference, so 2e-5 tells them apart.
    let da = max_abs_diff(&action, &t["policy.action"]);
    let dv = max_abs_diff(&value, &t["policy.value"]);
    assert!(da < 2e-5, "actor differs from torch by {da}");
    assert!(dv < 2e-5, "critic differs from torch by {dv}");
    // A different seed is a different network: the comparison above is not vacuous.
    let other = Actor::seeded(2027, &dev)
        .unwrap()
        .forward(costmap, goal)
        .unwrap();
    assert!(max_abs_diff(&other, &t["policy.action"]) > 1e-3);
}

#[test]
fn the_shipped_actor_agrees_with_candle_on_the_robots_cpu_path() {
    let weights = NetworkWeights::shipped_actor();
    let actor = Actor::from_weights(&weights, &Device::Cpu).unwrap();
    let mut cpu = CpuActor::new(&weights).unwrap();
    assert_eq!(cpu.fusion_precision(), FusionPrecision::F16);
    let t = fixture();
    let expect = actor
        .forward(&t["policy.costmap"], &t["policy.goal"])
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    let maps = t["policy.costmap"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let goals = t["policy.goal"].to_vec2::<f32>().unwrap();
    let cells = maps.len() / goals.len();
    for (k, want) in expect.iter().enumerate() {
        let got = cpu
            .forward(
                &maps[k * cells..(k + 1) * cells],
                [goals[k][0], goals[k][1]],
            )
            .unwrap();
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() < 2e-6,
                "sample {k}: {got:?} vs candle {want:?}"
            );
        }
    }
}
