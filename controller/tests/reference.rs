//! The robot's policy path and costmap against values computed by PyTorch
//! (`tests/fixtures/make_policy_fixture.py` wrote the fixture; CI only reads it). The lab's candle
//! networks are checked against the same fixture in `lab/tests/reference.rs`.

use std::path::Path;

use nalgebra::Point3;
use navheads_controller::costmap::{CELLS, Costmap, CostmapConfig};
use navheads_controller::geometry::pose2;
use navheads_controller::policy::{ACTION_DIM, CpuActor, FusionPrecision, NetworkWeights};
use navheads_controller::tensors::TensorFile;

const FIXTURE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/reference.safetensors"
);

fn fixture() -> TensorFile {
    TensorFile::open(Path::new(FIXTURE)).expect("fixture loads")
}

fn values(t: &TensorFile, name: &str) -> Vec<f32> {
    t.f32(name, &[]).unwrap().1
}

/// `cpu`'s actions on the fixture's policy inputs, one row per sample.
fn cpu_actions(cpu: &mut CpuActor) -> Vec<[f32; 2]> {
    let t = fixture();
    let maps = values(&t, "policy.costmap");
    let goals = values(&t, "policy.goal");
    maps.chunks_exact(CELLS)
        .zip(goals.chunks_exact(2))
        .map(|(m, g)| cpu.forward(m, [g[0], g[1]]).unwrap())
        .collect()
}

fn max_diff(got: &[[f32; 2]], want: &[f32]) -> f32 {
    got.iter()
        .flatten()
        .zip(want)
        .map(|(g, w)| (g - w).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_robots_cpu_path_matches_pytorch() {
    let mut cpu = CpuActor::new(&NetworkWeights::seeded(ACTION_DIM, 2026)).unwrap();
    assert_eq!(cpu.fusion_precision(), FusionPrecision::F32);
    let want = values(&fixture(), "policy.action");
    let got = cpu_actions(&mut cpu);
    assert_eq!(got.len() * 2, want.len());
    // The samples differ by ~1e-3 in the reference, so 2e-5 tells them apart.
    let d = max_diff(&got, &want);
    assert!(d < 2e-5, "the CPU actor differs from torch by {d}");
    // A different seed is a different network: the comparison above is not vacuous.
    let mut other = CpuActor::new(&NetworkWeights::seeded(ACTION_DIM, 2027)).unwrap();
    assert!(max_diff(&cpu_actions(&mut other), &want) > 1e-3);
}

#[test]
fn the_shipped_actor_is_embedded_and_runs_its_fusion_layer_in_f16() {
    let on_disk = NetworkWeights::load(
        Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/policy/actor.safetensors"
        )),
        "",
        ACTION_DIM,
    )
    .unwrap();
    assert_eq!(NetworkWeights::shipped_actor(), on_disk);
    let cpu = CpuActor::new(&on_disk).unwrap();
    assert_eq!(cpu.fusion_precision(), FusionPrecision::F16);
}

#[test]
fn costmap_sequence_matches_pytorch_grid_sample() {
    let t = fixture();
    let poses = values(&t, "costmap.poses");
    let stored = values(&t, "costmap.stored");
    let policy = values(&t, "costmap.policy_input");
    let mut map = Costmap::new(CostmapConfig::default()).unwrap();
    for (step, p) in poses.chunks_exact(3).enumerate() {
        let points: Vec<Point3<f32>> = values(&t, &format!("costmap.points_{step}"))
            .chunks_exact(3)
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
