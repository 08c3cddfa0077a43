//! The demo's figures: the map of the episode (obstacles, the driven and the rollback path, the
//! VLA steps, the checkpoints) and R_t over the VLA calls.

use std::path::Path;

use navheads_api::TraceEvent;
use navheads_controller::RollbackPhase;
use navheads_sim::Terrain;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::{Attempt, Tick};

/// Registers the figures' TrueType font once; false when none is found, and the figures are drawn
/// without text.
pub(super) fn font() -> bool {
    navheads_study::font::register_font().is_ok()
}

type Draw = anyhow::Result<()>;

fn save(path: &Path, buf: &[u8], (w, h): (u32, u32)) -> Draw {
    image::save_buffer(path, buf, w, h, image::ExtendedColorType::Rgb8)?;
    Ok(())
}

const PATH_BLUE: RGBColor = RGBColor(40, 90, 200);
const ROLLBACK_RED: RGBColor = RGBColor(215, 40, 40);
const CHECKPOINT_ORANGE: RGBColor = RGBColor(240, 150, 20);
const START_GREEN: RGBColor = RGBColor(30, 160, 60);

/// A chart in metres on both axes.
type MapChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The map: obstacles near the path, the driven path (blue), the rollback path (red), the VLA
/// step poses, the start and each rollback's checkpoint, at equal scale on both axes.
pub(super) fn draw_map(
    path: &Path,
    terrain: &Terrain,
    ticks: &[Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    text: bool,
) -> Draw {
    let size = (900u32, 900u32);
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    let (margin, labels) = (20u32, 40u32);
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE)?;
        let area = if text {
            root.titled(
                "demo episode: driven path, checkpoint and rollback path (m)",
                (navheads_study::font::FONT_FAMILY, 20),
            )?
        } else {
            root.clone()
        };
        let (x, y) = map_ranges(ticks, area.dim_in_pixel(), 2 * margin + labels);
        let mut chart = ChartBuilder::on(&area)
            .margin(margin)
            .x_label_area_size(labels)
            .y_label_area_size(labels)
            .build_cartesian_2d(x, y)?;
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.label_style((navheads_study::font::FONT_FAMILY, 13));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
        draw_obstacles(&mut chart, terrain)?;
        draw_paths(&mut chart, ticks, text)?;
        draw_markers(&mut chart, ticks, attempts, trace, text)?;
        if text {
            chart
                .configure_series_labels()
                .label_font((navheads_study::font::FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperLeft)
                .draw()?;
        }
        root.present()?;
    }
    save(path, &buf, size)
}

/// The x and y ranges (m) around the driven path, 2.5 m beyond it and at least 6 m across, at
/// equal scale on both axes: they follow the aspect of the plot area, `(w, h)` pixels less the
/// `reserved` ones of the margins and labels.
fn map_ranges(
    ticks: &[Tick],
    (w, h): (u32, u32),
    reserved: u32,
) -> (std::ops::Range<f64>, std::ops::Range<f64>) {
    let first = ticks
        .first()
        .map_or(nalgebra::Vector2::zeros(), |t| t.pose.translation.vector);
    let (lo, hi) = ticks.iter().fold((first, first), |(lo, hi), t| {
        (
            lo.inf(&t.pose.translation.vector),
            hi.sup(&t.pose.translation.vector),
        )
    });
    let centre = (lo + hi) / 2.0;
    let half = ((hi - lo).max() / 2.0 + 2.5).max(3.0);
    let (pw, ph) = (
        f64::from(w.saturating_sub(reserved).max(1)),
        f64::from(h.saturating_sub(reserved).max(1)),
    );
    let (hx, hy) = if pw >= ph {
        (half * pw / ph, half)
    } else {
        (half, half * ph / pw)
    };
    (centre.x - hx..centre.x + hx, centre.y - hy..centre.y + hy)
}

/// The obstacles within a metre of the chart.
fn draw_obstacles(chart: &mut MapChart, terrain: &Terrain) -> Draw {
    let (x, y) = (chart.x_range(), chart.y_range());
    for o in terrain.obstacles() {
        let c = o.shape.center();
        if c.x + 1.0 < x.start || c.x - 1.0 > x.end || c.y + 1.0 < y.start || c.y - 1.0 > y.end {
            continue;
        }
        let pts: Vec<(f64, f64)> = o.shape.vertices().iter().map(|v| (v.x, v.y)).collect();
        chart.draw_series(std::iter::once(Polygon::new(
            pts,
            RGBColor(150, 150, 150).filled(),
        )))?;
    }
    Ok(())
}

/// The driven path and the rollback path: runs of consecutive ticks of one kind form polylines;
/// the rollback runs are drawn thinner and on top, since a rollback often drives back along the
/// path it came by.
fn draw_paths(chart: &mut MapChart, ticks: &[Tick], text: bool) -> Draw {
    let rolling = |p: RollbackPhase| p != RollbackPhase::Navigating;
    let mut runs: Vec<(bool, Vec<(f64, f64)>)> = Vec::new();
    for pair in ticks.windows(2) {
        let kind = rolling(pair[1].phase);
        let p = |t: &Tick| (t.pose.translation.x, t.pose.translation.y);
        match runs.last_mut() {
            Some((k, pts)) if *k == kind => pts.push(p(&pair[1])),
            _ => runs.push((kind, vec![p(&pair[0]), p(&pair[1])])),
        }
    }
    for (kind, colour, width, label) in [
        (false, PATH_BLUE, 6, "driven path"),
        (true, ROLLBACK_RED, 2, "rollback path"),
    ] {
        let mut labelled = false;
        for (_, pts) in runs.iter().filter(|(k, _)| *k == kind) {
            let series = chart.draw_series(LineSeries::new(
                pts.iter().copied(),
                colour.stroke_width(width),
            ))?;
            if text && !std::mem::replace(&mut labelled, true) {
                series.label(label).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(width))
                });
            }
        }
    }
    Ok(())
}

/// The VLA step poses, each rollback's checkpoint and the start.
fn draw_markers(
    chart: &mut MapChart,
    ticks: &[Tick],
    attempts: &[Attempt],
    trace: &[TraceEvent],
    text: bool,
) -> Draw {
    let steps: Vec<(f64, f64)> = trace
        .iter()
        .filter_map(|e| match e {
            TraceEvent::Step { pose, .. } => Some((pose.x, pose.y)),
            _ => None,
        })
        .collect();
    let s = chart.draw_series(steps.iter().map(|&p| Circle::new(p, 3, BLACK.filled())))?;
    if text {
        s.label("VLA step")
            .legend(|(x, y)| Circle::new((x + 9, y), 3, BLACK.filled()));
    }
    let checkpoints: Vec<(f64, f64)> = attempts
        .iter()
        .map(|a| (a.checkpoint.translation.x, a.checkpoint.translation.y))
        .collect();
    let s = chart.draw_series(
        checkpoints
            .iter()
            .map(|&p| TriangleMarker::new(p, 11, CHECKPOINT_ORANGE.filled())),
    )?;
    if text && !checkpoints.is_empty() {
        s.label("checkpoint")
            .legend(|(x, y)| TriangleMarker::new((x + 9, y), 8, CHECKPOINT_ORANGE.filled()));
    }
    if let Some(start) = ticks.first().map(|t| t.pose) {
        let s = chart.draw_series(std::iter::once(Circle::new(
            (start.translation.x, start.translation.y),
            7,
            START_GREEN.filled(),
        )))?;
        if text {
            s.label("start")
                .legend(|(x, y)| Circle::new((x + 9, y), 5, START_GREEN.filled()));
        }
    }
    Ok(())
}

/// R_t over the VLA calls in order (a rolled-back step is asked again, so server step indices
/// repeat): τ as a line, fired steps in red, a dashed line where each rollback happened.
pub(super) fn draw_r_t(path: &Path, trace: &[TraceEvent], tau: f64, text: bool) -> Draw {
    let size = (900u32, 420u32);
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    let mut points = Vec::new();
    let mut fired = Vec::new();
    let mut rollbacks = Vec::new();
    let mut calls = 0usize;
    for e in trace {
        match e {
            TraceEvent::Step { anomaly, .. } => {
                if let Some(r) = anomaly.r_t {
                    points.push((calls as f64, r));
                    if anomaly.fired {
                        fired.push((calls as f64, r));
                    }
                }
                calls += 1;
            }
            TraceEvent::Rollback { .. } => rollbacks.push(calls as f64 - 0.5),
            _ => {}
        }
    }
    let values = points.iter().map(|p| p.1).chain(std::iter::once(tau));
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let (y0, y1) = (lo - pad, hi + pad);
    let x1 = calls.max(2) as f64 - 0.5;
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE)?;
        let mut builder = ChartBuilder::on(&root);
        builder
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(70);
        if text {
            builder.caption(
                "R_t (Eq. 5) per VLA call",
                (navheads_study::font::FONT_FAMILY, 20),
            );
        }
        let mut chart = builder.build_cartesian_2d(-0.5..x1, y0..y1)?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("VLA call (a rolled-back step is asked again)")
                .y_desc("R_t")
                .x_label_formatter(&|x| format!("{x:.0}"))
                .label_style((navheads_study::font::FONT_FAMILY, 13));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
        for &x in &rollbacks {
            chart.draw_series(DashedLineSeries::new(
                [(x, y0), (x, y1)],
                6,
                4,
                ROLLBACK_RED.stroke_width(1),
            ))?;
        }
        let s = chart.draw_series(LineSeries::new(
            [(-0.5, tau), (x1, tau)],
            CHECKPOINT_ORANGE.stroke_width(2),
        ))?;
        if text {
            s.label(format!("τ = {tau}")).legend(|(x, y)| {
                PathElement::new([(x, y), (x + 18, y)], CHECKPOINT_ORANGE.stroke_width(2))
            });
        }
        let s = chart.draw_series(LineSeries::new(
            points.iter().copied(),
            PATH_BLUE.stroke_width(2),
        ))?;
        if text {
            s.label("R_t").legend(|(x, y)| {
                PathElement::new([(x, y), (x + 18, y)], PATH_BLUE.stroke_width(2))
            });
        }
        chart.draw_series(
            points
                .iter()
                .map(|&p| Circle::new(p, 3, PATH_BLUE.filled())),
        )?;
        let s = chart.draw_series(
            fired
                .iter()
                .map(|&p| Circle::new(p, 7, ROLLBACK_RED.filled())),
        )?;
        if text {
            s.label("fired (rollback)")
                .legend(|(x, y)| Circle::new((x + 9, y), 5, ROLLBACK_RED.filled()));
            chart
                .configure_series_labels()
                .label_font((navheads_study::font::FONT_FAMILY, 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::LowerRight)
                .draw()?;
        }
        root.present()?;
    }
    save(path, &buf, size)
}
