//! `policy`: the robot-side hot path: policy forward at batch 1 (the robot's CPU path with the
//! shipped f16 actor and with f32 weights, and candle's forward for comparison) and at batch 64
//! (training), a costmap update from a full 57,632-point LiDAR scan, and one smoother step.

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use clap::Args;
use nalgebra::Point3;
use navheads_controller::costmap::GRID;
use navheads_controller::geometry::pose2;
use navheads_controller::policy::{ACTION_DIM, CpuActor, FusionPrecision, NetworkWeights};
use navheads_controller::{Actor, Costmap, CostmapConfig, Smoother, SmootherConfig, Twist};

use crate::stats::{Summary, table};

#[derive(Args)]
pub struct PolicyArgs {
    /// The f16 actor for the robot-path row (safetensors); the shipped actor, embedded in the
    /// binary, when omitted.
    #[arg(long)]
    weights: Option<std::path::PathBuf>,
    /// Repetitions of each measurement.
    #[arg(long, default_value_t = 200)]
    runs: usize,
    #[arg(long)]
    json: bool,
}

/// A Helios-like scan: 32 channels from −55° to +15°, 1801 azimuths at 0.2° (57,632 rays), mounted
/// 0.63 m up, hitting the ground or a wavy wall ring 2.5–3.5 m away.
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

fn time_ms(runs: usize, mut f: impl FnMut(usize) -> Result<()>) -> Result<Summary> {
    for i in 0..runs.min(10) {
        f(i)?;
    }
    let mut samples = Vec::with_capacity(runs);
    for i in 0..runs {
        let t = Instant::now();
        f(i)?;
        samples.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(Summary::of(&samples, "ms"))
}

pub fn run(args: PolicyArgs) -> Result<()> {
    let points = scan();
    let mut map = Costmap::new(CostmapConfig::default())?;
    // Moving and turning every update, so the ego-motion warp does real work.
    let costmap = time_ms(args.runs, |k| {
        map.update(
            &pose2(0.03 * k as f64, 0.01 * k as f64, 0.05 * k as f64),
            &points,
        );
        Ok(())
    })?;
    let dev = Device::Cpu;
    let actor = Actor::seeded(0, &dev)?;
    let input = Tensor::from_slice(map.policy_input(), (1, 1, GRID, GRID), &dev)?;
    let goal = Tensor::new(&[[0.3f32, -0.1]], &dev)?;
    let batch1 = time_ms(args.runs, |_| {
        actor.forward(&input, &goal)?.to_vec2::<f32>()?;
        Ok(())
    })?;
    let mut cpu_f32 = CpuActor::new(&actor.weights()?)?;
    let shipped = match &args.weights {
        Some(path) => NetworkWeights::load(path, "", ACTION_DIM)?,
        None => NetworkWeights::shipped_actor(),
    };
    let mut cpu_f16 = CpuActor::new(&shipped)?;
    anyhow::ensure!(
        cpu_f16.fusion_precision() == FusionPrecision::F16,
        "the actor given by --weights is not an f16 actor"
    );
    let isa = cpu_f16.instruction_set();
    let robot_f16 = time_ms(args.runs, |_| {
        cpu_f16.forward(map.policy_input(), [0.3, -0.1])?;
        Ok(())
    })?;
    let robot_f32 = time_ms(args.runs, |_| {
        cpu_f32.forward(map.policy_input(), [0.3, -0.1])?;
        Ok(())
    })?;
    let batch = 64;
    let inputs = Tensor::from_vec(
        map.policy_input().repeat(batch),
        (batch, 1, GRID, GRID),
        &dev,
    )?;
    let goals = goal.repeat((batch, 1))?;
    let batch64 = time_ms((args.runs / 10).max(3), |_| {
        actor.forward(&inputs, &goals)?.to_vec2::<f32>()?;
        Ok(())
    })?;
    let mut smoother = Smoother::new(SmootherConfig::default())?;
    let smooth = time_ms(args.runs * 10, |k| {
        smoother.command(Twist::new(if k % 2 == 0 { 0.5 } else { -0.2 }, 0.3))?;
        smoother.step(0.1);
        Ok(())
    })?;
    let rows = [
        ("costmap update, 57,632 points", costmap),
        ("policy forward, batch 1, robot path, f16 actor", robot_f16),
        (
            "policy forward, batch 1, robot path, f32 weights",
            robot_f32,
        ),
        ("policy forward, batch 1, candle", batch1),
        ("policy forward, batch 64", batch64),
        ("smoother step", smooth),
    ];
    let threads = candle_core::utils::get_num_threads();
    if args.json {
        let doc: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|(name, s)| {
                (
                    name.to_string(),
                    serde_json::to_value(s).expect("serializable"),
                )
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({"threads": threads, "instruction_set": isa, "timings": doc})
        );
        return Ok(());
    }
    println!("threads: {threads} (set RAYON_NUM_THREADS=1 for one core); robot path: {isa}\n");
    let rows: Vec<Vec<String>> = rows
        .iter()
        .map(|(name, s)| {
            vec![
                name.to_string(),
                format!("{:.1}", s.median * 1e3),
                format!("{:.1}", s.p90 * 1e3),
                s.runs.to_string(),
            ]
        })
        .collect();
    print!(
        "{}",
        table(&["stage", "median µs", "p90 µs", "runs"], &rows)
    );
    println!(
        "\nbatch 64 per sample: {:.3} ms",
        batch64.median / batch as f64
    );
    Ok(())
}
