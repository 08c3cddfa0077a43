//! `costmap-replay`: run recorded poses and scans through the costmap.

use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::Point3;
use navheads_controller::costmap::{CELLS, GRID};
use navheads_controller::geometry::pose2;
use navheads_controller::tensors::{TensorFile, write_f32};
use navheads_controller::{Costmap, CostmapConfig};

/// Replay a scan log through the costmap.
///
/// Input: safetensors with `poses` [T, 3] (x, y, yaw in the odometry frame; m, rad) and
/// `points_{t}` [n_t, 3] for t = 0..T (LiDAR points in the robot frame, z above the ground; m).
/// Output: safetensors with `stored` [T, 128, 128] (raw orientation: row = +y, column = +x,
/// before inflation) and `policy_input` [T, 128, 128] (what the policy sees: top row ahead,
/// left column robot-left, inflated).
#[derive(clap::Args)]
pub struct Args {
    /// Input scan log (safetensors).
    #[arg(long)]
    scans: PathBuf,
    /// Output file (safetensors), overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Also write `policy_{t:04}.png` per step into this folder (obstacles dark, ahead up).
    #[arg(long)]
    png: Option<PathBuf>,
    /// CostmapConfig as JSON (any subset of its fields); the paper's values otherwise.
    #[arg(long)]
    config: Option<PathBuf>,
}

pub fn run(args: &Args) -> anyhow::Result<()> {
    let cfg: CostmapConfig = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading costmap config {}", path.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("parsing costmap config {}", path.display()))?
        }
        None => CostmapConfig::default(),
    };
    let mut costmap = Costmap::new(cfg)?;
    let tensors = TensorFile::open(&args.scans)?;
    let (_, poses) = tensors.f64("poses", &[None, Some(3)])?;
    let poses: Vec<[f64; 3]> = poses.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
    if let Some(dir) = &args.png {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("creating PNG folder {}", dir.display()))?;
    }
    let steps = poses.len();
    let mut stored = Vec::with_capacity(steps * CELLS);
    let mut policy = Vec::with_capacity(steps * CELLS);
    for (t, p) in poses.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            anyhow::bail!("{}: pose {t} is not finite: {p:?}", args.scans.display());
        }
        let points = read_points(&tensors, t)?;
        costmap.update(&pose2(p[0], p[1], p[2]), &points);
        stored.extend_from_slice(costmap.stored());
        policy.extend_from_slice(costmap.policy_input());
        if let Some(dir) = &args.png {
            write_png(
                &dir.join(format!("policy_{t:04}.png")),
                costmap.policy_input(),
            )?;
        }
    }
    let shape = vec![steps, GRID, GRID];
    write_f32(
        &args.out,
        &[
            ("stored", shape.clone(), &stored),
            ("policy_input", shape, &policy),
        ],
    )?;
    eprintln!("{steps} updates → {}", args.out.display());
    Ok(())
}

fn read_points(tensors: &TensorFile, t: usize) -> anyhow::Result<Vec<Point3<f32>>> {
    let (_, rows) = tensors.f32(&format!("points_{t}"), &[None, Some(3)])?;
    Ok(rows
        .chunks_exact(3)
        .map(|r| Point3::new(r[0], r[1], r[2]))
        .collect())
}

fn write_png(path: &Path, cells: &[f32]) -> anyhow::Result<()> {
    let pixels: Vec<u8> = cells
        .iter()
        .map(|v| 255 - (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::GrayImage::from_raw(GRID as u32, GRID as u32, pixels)
        .context("a 128×128 image")?
        .save(path)
        .with_context(|| format!("writing {}", path.display()))
}
