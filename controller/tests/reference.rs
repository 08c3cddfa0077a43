//! Checks against values computed by PyTorch (`tests/fixtures/make_policy_fixture.py` wrote the
//! fixture; CI only reads it).

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use nalgebra::Point3;
use navheads_controller::costmap::{CELLS, Costmap, CostmapConfig};
use navheads_controller::geometry::pose2;
use navheads_controller::policy::{Actor, CpuActor, Critic, FusionPrecision};

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/reference.safetensors"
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

/// `cpu`'s actions on the fixture's policy inputs are within `tolerance` of `expect` (`[B, 2]`).
fn assert_cpu_actions(cpu: &mut CpuActor, expect: &Tensor, tolerance: f32, what: &str) {
    let t = fixture();
    let maps = t["policy.costmap"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let goals = t["policy.goal"].to_vec2::<f32>().unwrap();
    for (k, want) in expect.to_vec2::<f32>().unwrap().iter().enumerate() {
        let got = cpu
            .forward(
                &maps[k * CELLS..(k + 1) * CELLS],
                [goals[k][0], goals[k][1]],
            )
            .unwrap();
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() < tolerance,
                "sample {k}: {got:?} vs {what} {want:?}"
            );
        }
    }
}

#[test]
fn the_robots_cpu_path_matches_pytorch() {
    let mut cpu = CpuActor::new(&Actor::seeded(2026, &Device::Cpu).unwrap()).unwrap();
    assert_eq!(cpu.fusion_precision(), FusionPrecision::F32);
    assert_cpu_actions(&mut cpu, &fixture()["policy.action"], 2e-5, "torch");
}

#[test]
fn the_shipped_actor_runs_its_fusion_layer_in_f16_and_agrees_with_candle() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/policy/actor.safetensors");
    let actor = Actor::load(std::path::Path::new(path), "", &Device::Cpu).unwrap();
    let mut cpu = CpuActor::new(&actor).unwrap();
    assert_eq!(cpu.fusion_precision(), FusionPrecision::F16);
    let t = fixture();
    let expect = actor
        .forward(&t["policy.costmap"], &t["policy.goal"])
        .unwrap();
    assert_cpu_actions(&mut cpu, &expect, 2e-6, "candle");
}

#[test]
fn costmap_sequence_matches_pytorch_grid_sample() {
    let t = fixture();
    let poses = t["costmap.poses"].to_vec2::<f32>().unwrap();
    let stored = t["costmap.stored"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let policy = t["costmap.policy_input"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let mut map = Costmap::new(CostmapConfig::default()).unwrap();
    for (step, p) in poses.iter().enumerate() {
        let points: Vec<Point3<f32>> = t[&format!("costmap.points_{step}")]
            .to_vec2::<f32>()
            .unwrap()
            .iter()
            .map(|q| Point3::new(q[0], q[1], q[2]))
            .collect();
        map.update(&pose2(p[0].into(), p[1].into(), p[2].into()), &points);
        let range = step * CELLS..(step + 1) * CELLS;
        let expect_stored = &stored[range.clone()];
        let expect_policy = &policy[range];
        // Float rounding may flip a nearest-neighbour choice whose source lies within ~1e-6 of a
        // cell edge; allow one such cell per step, everything else exact.
        let differ = |got: &[f32], want: &[f32]| {
            got.iter()
                .zip(want)
                .filter(|(a, b)| (*a - *b).abs() > 1e-6)
                .count()
        };
        let ds = differ(map.stored(), expect_stored);
        assert!(ds <= 1, "step {step}: {ds} stored cells differ from torch");
        let dp = differ(map.policy_input(), expect_policy);
        assert!(dp <= 9, "step {step}: {dp} policy cells differ from torch");
        assert!(expect_stored.iter().filter(|&&v| v > 0.0).count() > 100);
    }
}
