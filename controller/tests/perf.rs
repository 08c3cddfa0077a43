//! Timings for the closing note (never asserted): run with
//! `RAYON_NUM_THREADS=1 taskset -c 0 cargo test -p navheads-controller --release --test perf -- --ignored --nocapture`.

use std::time::Instant;

use candle_core::{Device, Tensor};
use nalgebra::Point3;
use navheads_controller::costmap::{CELLS, GRID};
use navheads_controller::geometry::pose2;
use navheads_controller::{Actor, Costmap, CostmapConfig};

/// A Helios-like scan: 32 channels from −55° to +15°, 1801 azimuths (57,632 rays), 0.63 m up,
/// hitting the ground or a wall ring 2.5–3.5 m away.
fn scan() -> Vec<Point3<f32>> {
    let mut points = Vec::with_capacity(57_632);
    for c in 0..32 {
        let elevation = (-55.0 + 70.0 * c as f32 / 31.0).to_radians();
        for a in 0..1801 {
            let azimuth = (-180.0 + 0.2 * a as f32).to_radians();
            let wall = 3.0 + 0.5 * (3.0 * azimuth).sin();
            let down = -elevation.sin();
            let ground = if down > 1e-3 {
                0.63 / down
            } else {
                f32::INFINITY
            };
            let r = (wall / elevation.cos()).min(ground).min(10.0);
            let horizontal = r * elevation.cos();
            points.push(Point3::new(
                horizontal * azimuth.cos(),
                horizontal * azimuth.sin(),
                0.63 + r * elevation.sin(),
            ));
        }
    }
    points
}

#[test]
#[ignore = "timing; run by hand (see the module doc)"]
fn print_costmap_and_policy_timings() {
    let points = scan();
    assert_eq!(points.len(), 57_632);
    let mut map = Costmap::new(CostmapConfig::default()).unwrap();
    let n = 300;
    for k in 0..20 {
        map.update(&pose2(0.01 * k as f64, 0.0, 0.02 * k as f64), &points);
    }
    let start = Instant::now();
    for k in 0..n {
        // Moving and turning every update, so the warp does real work.
        map.update(
            &pose2(
                0.2 + 0.03 * k as f64,
                0.01 * k as f64,
                0.4 + 0.05 * k as f64,
            ),
            &points,
        );
    }
    let costmap_ms = start.elapsed().as_secs_f64() * 1e3 / n as f64;

    let dev = Device::Cpu;
    let actor = Actor::seeded(0, &dev).unwrap();
    let costmap = Tensor::from_slice(map.policy_input(), (1, 1, GRID, GRID), &dev).unwrap();
    let goal = Tensor::new(&[[0.3f32, -0.1]], &dev).unwrap();
    for _ in 0..10 {
        actor.forward(&costmap, &goal).unwrap();
    }
    let m = 200;
    let start = Instant::now();
    for _ in 0..m {
        let a = actor.forward(&costmap, &goal).unwrap();
        a.to_vec2::<f32>().unwrap();
    }
    let policy_ms = start.elapsed().as_secs_f64() * 1e3 / m as f64;
    let batch = 64;
    let maps = Tensor::from_vec(
        map.policy_input().repeat(batch),
        (batch, 1, GRID, GRID),
        &dev,
    )
    .unwrap();
    let goals = goal.repeat((batch, 1)).unwrap();
    let start = Instant::now();
    for _ in 0..10 {
        actor
            .forward(&maps, &goals)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
    }
    let batch_ms = start.elapsed().as_secs_f64() * 1e3 / 10.0;
    println!(
        "threads {} | costmap update, 57,632 points: {costmap_ms:.3} ms | policy forward batch 1: {policy_ms:.3} ms | batch {batch}: {batch_ms:.2} ms ({:.3} ms/sample) | {} cells",
        candle_core::utils::get_num_threads(),
        batch_ms / batch as f64,
        CELLS
    );
}
