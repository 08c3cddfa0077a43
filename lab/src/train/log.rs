//! The per-iteration CSV log and its PNG learning curve (return and success rate against
//! environment steps). The CSV is appended to, so a resumed run continues the same file.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

/// One CSV row.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    /// Global iteration (BC rounds, then PPO updates).
    pub iteration: usize,
    /// `bc` or `ppo`.
    pub stage: String,
    /// Environment steps so far.
    pub timesteps: u64,
    /// Episodes finished in this iteration.
    pub episodes: usize,
    /// Mean return of those episodes (NaN when none finished).
    pub mean_return: f64,
    /// Their success rate.
    pub success_rate: f64,
    /// Their collision rate.
    pub collision_rate: f64,
    /// PPO policy loss (0 in BC).
    pub policy_loss: f64,
    /// PPO value loss (0 in BC).
    pub value_loss: f64,
    /// PPO entropy loss (0 in BC).
    pub entropy_loss: f64,
    /// Behaviour-cloning MSE (0 in PPO).
    pub bc_loss: f64,
    /// Mean KL estimate of the last epoch (0 in BC).
    pub kl: f64,
    /// Learning rate after the iteration.
    pub learning_rate: f64,
    /// Curriculum level.
    pub curriculum: f64,
    /// Wall time since the run started, summed over resumes (s).
    pub wall_s: f64,
}

const HEADER: &str = "iteration,stage,timesteps,episodes,mean_return,success_rate,collision_rate,policy_loss,value_loss,entropy_loss,bc_loss,kl,learning_rate,curriculum,wall_s";

/// Appends one line to the CSV at `path`, writing `header` into a new file.
pub fn append_line(path: &Path, header: &str, line: &str) -> std::io::Result<()> {
    let fresh = !path.exists();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    if fresh {
        writeln!(f, "{header}")?;
    }
    writeln!(f, "{line}")
}

/// Appends `row` to the CSV at `path`, writing the header into a new file.
pub fn append(path: &Path, row: &LogRow) -> std::io::Result<()> {
    let line = format!(
        "{},{},{},{},{:.4},{:.4},{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.3e},{:.3},{:.1}",
        row.iteration,
        row.stage,
        row.timesteps,
        row.episodes,
        row.mean_return,
        row.success_rate,
        row.collision_rate,
        row.policy_loss,
        row.value_loss,
        row.entropy_loss,
        row.bc_loss,
        row.kl,
        row.learning_rate,
        row.curriculum,
        row.wall_s
    );
    append_line(path, HEADER, &line)
}

/// Reads the CSV back (for the plot).
pub fn read(path: &Path) -> std::io::Result<Vec<LogRow>> {
    let text = std::fs::read_to_string(path)?;
    Ok(text
        .lines()
        .skip(1)
        .filter_map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            let num = |i: usize| {
                f.get(i)
                    .and_then(|s| s.parse::<f64>().ok())
                    .unwrap_or(f64::NAN)
            };
            (f.len() == 15).then(|| LogRow {
                iteration: num(0) as usize,
                stage: f[1].to_string(),
                timesteps: num(2) as u64,
                episodes: num(3) as usize,
                mean_return: num(4),
                success_rate: num(5),
                collision_rate: num(6),
                policy_loss: num(7),
                value_loss: num(8),
                entropy_loss: num(9),
                bc_loss: num(10),
                kl: num(11),
                learning_rate: num(12),
                curriculum: num(13),
                wall_s: num(14),
            })
        })
        .collect())
}

/// Errors of drawing the curve.
#[derive(Debug, thiserror::Error)]
#[error("learning curve {path}: {message}")]
pub struct PlotError {
    /// The PNG being written.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

/// Draws mean return (left axis) and success rate ×100 (same axis, %) against timesteps.
pub fn plot(rows: &[LogRow], path: &Path) -> Result<(), PlotError> {
    let err = |message: String| PlotError {
        path: path.to_path_buf(),
        message,
    };
    navheads_study::font::register_font().map_err(|e| err(e.to_string()))?;
    let (w, h) = (900u32, 520u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let pts: Vec<&LogRow> = rows.iter().filter(|r| r.mean_return.is_finite()).collect();
    let x_max = rows.iter().map(|r| r.timesteps).max().unwrap_or(1).max(1) as f64;
    let y_lo = pts
        .iter()
        .map(|r| r.mean_return)
        .fold(0.0, f64::min)
        .min(0.0);
    let y_hi = pts.iter().map(|r| r.mean_return).fold(100.0, f64::max);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "navheads policy: return and success rate",
                (navheads_study::font::FONT_FAMILY, 22),
            )
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..x_max, y_lo..y_hi)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("environment steps")
            .y_desc("mean episode return / success %")
            .label_style((navheads_study::font::FONT_FAMILY, 13))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(LineSeries::new(
                pts.iter().map(|r| (r.timesteps as f64, r.mean_return)),
                BLUE.stroke_width(2),
            ))
            .map_err(|e| err(e.to_string()))?
            .label("mean return")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE));
        chart
            .draw_series(LineSeries::new(
                pts.iter()
                    .map(|r| (r.timesteps as f64, 100.0 * r.success_rate)),
                RED.stroke_width(2),
            ))
            .map_err(|e| err(e.to_string()))?
            .label("success %")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], RED));
        chart
            .configure_series_labels()
            .label_font((navheads_study::font::FONT_FAMILY, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    image::save_buffer(path, &buf, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| err(e.to_string()))
}
