//! Stage 6: report figures (PNG, drawn with plotters) and a Markdown summary.
//!
//! Text needs a TrueType font, loaded at run time so no C font library is linked: `$NAVHEADS_FONT`
//! if set, else DejaVu Sans from Debian's `fonts-dejavu-core` package.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{StudySet, detect, r_t_series};
use crate::error::{DrawError, StudyError};
use crate::evaluate::score_episode;
use crate::font::FONT_FAMILY;
use crate::labels::EpisodeCategory;
use crate::select::HeadRanking;
use crate::sweep::{FER_BAND, SweepGrid, SweepRow, evaluate_setting, run_sweep};
use navheads_heads::config::head_key;
use navheads_heads::{AlarmRule, DetectorConfig};

/// τ values of the threshold ablation: 0.85 to 1.05 in steps of 0.005 (the paper's threshold ablation).
const TAU_ABLATION: (f64, f64, f64) = (0.85, 1.05, 0.005);
const SIZE: (u32, u32) = (900, 540);

/// The files a report wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportFiles {
    pub figures: Vec<PathBuf>,
    pub summary: PathBuf,
}

/// Writes the figures and `summary.md` into `out_dir`:
/// `cohens_d.png` (Fig. 6a), `ablation_k.png` (Fig. 6b), `ablation_w.png`, `ablation_p.png`,
/// `ablation_tau.png` (Fig. 7), `trace.png` (R_t of one episode with its GT phases and the alarm).
///
/// `set` must be built over the ranking's head order and `config.heads` must be its first K heads
/// (as `study sweep` writes them). `trace_episode` picks the traced episode; by default the first
/// N→A episode the detector catches (else the first N→A episode, else the first).
pub fn report(
    set: &StudySet,
    ranking: &HeadRanking,
    config: &DetectorConfig,
    trace_episode: Option<&str>,
    out_dir: &Path,
) -> Result<ReportFiles, StudyError> {
    config.validate()?;
    let k = config.heads.len();
    if set.heads != ranking.head_order() || set.heads.get(..k) != Some(&config.heads[..]) {
        return Err(StudyError::config(
            "heads",
            "the config's heads must be the first K heads of the ranking, and the study set built over the ranking",
        ));
    }
    crate::font::register_font()?;
    std::fs::create_dir_all(out_dir).map_err(|e| StudyError::io(out_dir, e))?;
    let (w, p, tau) = (config.window, config.patience, config.threshold);
    let mut figures = Vec::new();
    let mut md = String::from("# navheads study report\n\n");

    // Fig. 6a: Cohen's d per head.
    let path = out_dir.join("cohens_d.png");
    let labels: Vec<String> = ranking.ranking.iter().map(|h| head_key(h.head)).collect();
    let ds: Vec<f64> = ranking.ranking.iter().map(|h| h.d).collect();
    bar_chart(
        &path,
        "Cohen's d of s_peak per head (selected K highlighted)",
        &labels,
        &ds,
        k,
    )?;
    figures.push(path);
    md += "## Head ranking\n\n| rank | head | d | n normal | n anomaly |\n|---|---|---|---|---|\n";
    for (i, h) in ranking.ranking.iter().enumerate() {
        let _ = writeln!(
            md,
            "| {} | {} | {:.4} | {} | {} |",
            i + 1,
            head_key(h.head),
            h.d,
            h.n_normal,
            h.n_anomaly
        );
    }
    let _ = writeln!(md, "\nElbow K = {}; config K = {k}.\n", ranking.k);

    // Fig. 6b: best τ per K at the config's W and P, from the full sweep.
    let sweep = run_sweep(set, &SweepGrid::default(), &|_| ())?;
    let mut k_rows: Vec<SweepRow> = Vec::new();
    for kk in 1..=set.heads.len().min(10) {
        let pick = |band: bool| {
            sweep
                .rows
                .iter()
                .filter(|r| r.k == kk && r.w == w && r.p == p)
                .filter(|r| {
                    if band {
                        r.metrics.fer >= FER_BAND.0 && r.metrics.fer <= FER_BAND.1
                    } else {
                        r.metrics.fer > 0.0 && r.metrics.fer <= FER_BAND.1
                    }
                })
                .fold(None::<&SweepRow>, |best, r| match best {
                    Some(b) if b.metrics.gap >= r.metrics.gap => Some(b),
                    _ => Some(r),
                })
        };
        if let Some(r) = pick(true).or_else(|| pick(false)) {
            k_rows.push(*r);
        }
    }
    let path = out_dir.join("ablation_k.png");
    rates_chart(
        &path,
        &format!("Best τ per K (W = {w}, P = {p})"),
        "K (heads)",
        &k_rows,
    )?;
    figures.push(path);
    md += &ablation_table("K", &k_rows, |r| r.k.to_string());

    // Fig. 7: one parameter at a time around the config.
    let w_rows: Vec<SweepRow> = (1..=10)
        .map(|ww| evaluate_setting(set, k, ww, p, tau))
        .collect();
    let path = out_dir.join("ablation_w.png");
    rates_chart(
        &path,
        &format!("Effect of window W (K = {k}, P = {p}, τ = {tau})"),
        "W (steps)",
        &w_rows,
    )?;
    figures.push(path);
    md += &ablation_table("W", &w_rows, |r| r.w.to_string());
    let p_rows: Vec<SweepRow> = (1..=10)
        .map(|pp| evaluate_setting(set, k, w, pp, tau))
        .collect();
    let path = out_dir.join("ablation_p.png");
    rates_chart(
        &path,
        &format!("Effect of patience P (K = {k}, W = {w}, τ = {tau})"),
        "P (steps)",
        &p_rows,
    )?;
    figures.push(path);
    md += &ablation_table("P", &p_rows, |r| r.p.to_string());
    let scores: Vec<Vec<f64>> = set.signal(k).iter().map(|s| r_t_series(s, w)).collect();
    let (t0, t1, dt) = TAU_ABLATION;
    let n_tau = ((t1 - t0) / dt).round() as usize;
    let tau_rows: Vec<SweepRow> = (0..=n_tau)
        .map(|i| {
            let t = ((t0 + i as f64 * dt) * 1e6).round() / 1e6;
            let rule = AlarmRule {
                threshold: t,
                direction: config.direction,
                patience: p,
            };
            SweepRow {
                k,
                w,
                p,
                tau: t,
                natural: false,
                direction: config.direction,
                metrics: detect(set, &scores, rule, None),
            }
        })
        .collect();
    let path = out_dir.join("ablation_tau.png");
    rates_chart(
        &path,
        &format!("Effect of threshold τ (K = {k}, W = {w}, P = {p})"),
        "τ",
        &tau_rows,
    )?;
    figures.push(path);

    // R_t trace of one episode.
    let rule = AlarmRule::from(config);
    let pick = trace_episode
        .map(|id| {
            set.episodes
                .iter()
                .position(|e| e.episode_id == id)
                .ok_or_else(|| {
                    StudyError::Data(format!(
                        "episode {id} has no labelled steps in the study set"
                    ))
                })
        })
        .transpose()?
        .or_else(|| {
            set.episodes.iter().zip(&scores).position(|(e, s)| {
                e.category == EpisodeCategory::NormalToAnomaly && {
                    let o = score_episode(&e.anomaly, s, rule);
                    o.fire.is_some_and(|f| o.onset.is_some_and(|on| f >= on))
                }
            })
        })
        .or_else(|| {
            set.episodes
                .iter()
                .position(|e| e.category == EpisodeCategory::NormalToAnomaly)
        })
        .unwrap_or(0);
    let ep = &set.episodes[pick];
    let outcome = score_episode(&ep.anomaly, &scores[pick], rule);
    let path = out_dir.join("trace.png");
    trace_chart(
        &path,
        &ep.episode_id,
        &scores[pick],
        &ep.anomaly,
        tau,
        outcome.fire,
    )?;
    figures.push(path);
    let _ = writeln!(
        md,
        "## Trace\n\nEpisode {} ({}): onset at labelled step {}, alarm at {}.\n",
        ep.episode_id,
        ep.category.short(),
        outcome.onset.map_or("-".into(), |o| o.to_string()),
        outcome.fire.map_or("-".into(), |f| f.to_string())
    );
    md += "## Figures\n\n";
    for f in &figures {
        let name = f.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let _ = writeln!(md, "![{name}]({name})");
    }
    let summary = out_dir.join("summary.md");
    std::fs::write(&summary, md).map_err(|e| StudyError::io(&summary, e))?;
    Ok(ReportFiles { figures, summary })
}

fn ablation_table(name: &str, rows: &[SweepRow], x: impl Fn(&SweepRow) -> String) -> String {
    let mut s = format!(
        "## Ablation over {name}\n\n| {name} | τ | EDR | FER | Gap | latency | F1 (instant) |\n|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let m = &r.metrics;
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.3} | {:.3} | {:.3} | {} | {:.3} |",
            x(r),
            r.tau,
            m.edr,
            m.fer,
            m.gap,
            m.latency_mean.map_or("-".into(), |l| format!("{l:.2}")),
            m.instant.f1
        );
    }
    s.push('\n');
    s
}

/// Draws into an RGB buffer and saves it as PNG with `image` (plotters' own encoder would pull in
/// a second `image` version).
fn render(
    path: &Path,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<(), DrawError>,
) -> Result<(), StudyError> {
    let (w, h) = SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)
            .and_then(|()| draw(&root))
            .and_then(|()| root.present())
            .map_err(|source| StudyError::Draw {
                path: path.into(),
                source,
            })?;
    }
    image::save_buffer(path, &buf, w, h, image::ExtendedColorType::Rgb8).map_err(|source| {
        StudyError::Save {
            path: path.into(),
            source,
        }
    })
}

fn bar_chart(
    path: &Path,
    title: &str,
    labels: &[String],
    values: &[f64],
    highlight: usize,
) -> Result<(), StudyError> {
    let top = values.iter().copied().fold(0.0, f64::max).max(1e-6) * 1.1;
    render(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT_FAMILY, 22))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(60)
            .build_cartesian_2d((0..labels.len().max(1)).into_segmented(), 0.0..top)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(labels.len().max(1))
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
                _ => String::new(),
            })
            .x_desc("head (layer,head)")
            .y_desc("Cohen's d")
            .label_style((FONT_FAMILY, 13))
            .draw()?;
        chart.draw_series(values.iter().enumerate().map(|(i, d)| {
            let color = if i < highlight {
                RED.mix(1.0)
            } else {
                BLUE.mix(0.6)
            };
            let mut bar = Rectangle::new(
                [
                    (SegmentValue::Exact(i), 0.0),
                    (SegmentValue::Exact(i + 1), *d),
                ],
                color.filled(),
            );
            bar.set_margin(0, 0, 6, 6);
            bar
        }))?;
        Ok(())
    })
}

/// A plotted rate: its legend name, colour and value per row.
type Series = (&'static str, RGBColor, fn(&SweepRow) -> f64);

fn rates_chart(
    path: &Path,
    title: &str,
    x_desc: &str,
    rows: &[SweepRow],
) -> Result<(), StudyError> {
    let xs: Vec<f64> = rows
        .iter()
        .map(|r| match x_desc.chars().next() {
            Some('K') => r.k as f64,
            Some('W') => r.w as f64,
            Some('P') => r.p as f64,
            _ => r.tau,
        })
        .collect();
    let (x0, x1) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(*x), b.max(*x))
        });
    let (x0, x1) = if x0.is_finite() && x1 > x0 {
        (x0, x1)
    } else {
        (0.0, 1.0)
    };
    let y0 = rows
        .iter()
        .map(|r| r.metrics.gap)
        .fold(0.0, f64::min)
        .min(0.0);
    render(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT_FAMILY, 22))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(x0..x1, y0..1.0)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("rate")
            .label_style((FONT_FAMILY, 14))
            .draw()?;
        let series: [Series; 3] = [
            ("EDR", BLUE, |r| r.metrics.edr),
            ("FER", RED, |r| r.metrics.fer),
            ("Gap", GREEN, |r| r.metrics.gap),
        ];
        for (name, color, f) in series {
            let pts: Vec<(f64, f64)> = xs.iter().zip(rows).map(|(x, r)| (*x, f(r))).collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
        }
        chart
            .configure_series_labels()
            .label_font((FONT_FAMILY, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        Ok(())
    })
}

fn trace_chart(
    path: &Path,
    id: &str,
    r_t: &[f64],
    anomaly: &[bool],
    tau: f64,
    fire: Option<usize>,
) -> Result<(), StudyError> {
    let finite: Vec<f64> = r_t.iter().copied().filter(|v| v.is_finite()).collect();
    let lo = finite.iter().copied().fold(tau, f64::min) - 0.05;
    let hi = finite.iter().copied().fold(tau, f64::max) + 0.05;
    let n = r_t.len().max(2) as f64;
    render(path, |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("R_t of episode {id}: GT anomaly shaded, τ dashed, alarm red"),
                (FONT_FAMILY, 20),
            )
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..n - 1.0, lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("labelled step")
            .y_desc("R_t")
            .label_style((FONT_FAMILY, 14))
            .draw()?;
        chart.draw_series(
            anomaly
                .iter()
                .enumerate()
                .filter(|(_, a)| **a)
                .map(|(i, _)| {
                    Rectangle::new(
                        [(i as f64 - 0.5, lo), (i as f64 + 0.5, hi)],
                        RGBColor(255, 200, 120).mix(0.5).filled(),
                    )
                }),
        )?;
        let pts: Vec<(f64, f64)> = r_t
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(i, v)| (i as f64, *v))
            .collect();
        chart.draw_series(LineSeries::new(pts.clone(), BLUE.stroke_width(2)))?;
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, BLUE.filled())))?;
        chart.draw_series(DashedLineSeries::new(
            vec![(0.0, tau), (n - 1.0, tau)],
            8,
            6,
            BLACK.stroke_width(1),
        ))?;
        if let Some(f) = fire {
            chart.draw_series(LineSeries::new(
                vec![(f as f64, lo), (f as f64, hi)],
                RED.stroke_width(3),
            ))?;
        }
        Ok(())
    })
}
