//! `overhead`: one full VLA step with taps and the detector against the same step without, on the
//! same model and inputs, interleaved A/B/B/A so drift and cache effects fall on both sides equally.
//!
//! A step is what the server does per robot request: encode the new frame (the 7 history frames are
//! cached), prefill with the prompt, decode the answer, and (A only) reduce the tapped heads and
//! update the detector.

use std::time::Instant;

use anyhow::{Result, bail};
use clap::Args;
use navheads_heads::{Detector, DetectorConfig, FrameInstructionMatrix, Pose};
use navheads_model::StepOptions;
use serde::Serialize;

use crate::events::EventsProbe;
use crate::frames::{INSTRUCTION, frame};
use crate::model::{ModelArgs, default_heads};
use crate::stats::{MeanInterval, Summary, table};

#[derive(Args)]
pub struct OverheadArgs {
    #[command(flatten)]
    model: ModelArgs,
    /// Heads to tap, LAYER:HEAD,… (default: three heads spread over the model's layers).
    #[arg(long)]
    heads: Option<String>,
    /// Measured A/B pairs (after 2 warm-up pairs), at least 2.
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// `both` times A and B interleaved. `with` / `without` run only one side, `runs` times, for
    /// counting instructions (`valgrind --tool=callgrind`), which wall-clock noise does not touch.
    #[arg(long, value_enum, default_value_t = Variant::Both)]
    variant: Variant,
    /// Also publish each tapped step to an episode's live event stream, as the server does, with
    /// N listener threads taking each event's JSON (0: nobody listening); timed inside the step.
    #[arg(long, value_name = "N")]
    listeners: Option<usize>,
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Variant {
    Both,
    With,
    Without,
}

#[derive(Serialize)]
struct Report {
    model: serde_json::Value,
    heads: Vec<(usize, usize)>,
    sequence_tokens: usize,
    without_taps: Summary,
    with_taps_and_detector: Summary,
    diff_median_ms: f64,
    ratio_percent: f64,
    /// Median over pairs of (A − B) of the same pair: less sensitive to drift than the difference
    /// of the two medians.
    paired_diff_median_ms: f64,
    /// Mean of the paired differences with its 95 % interval: what the A/B can resolve.
    paired_diff_ms: MeanInterval,
    /// The cost measured inside the tapped steps themselves, which the A/B's noise cannot hide.
    instrumented: Instrumented,
    /// With `--listeners`: publishing each step to the live event stream.
    #[serde(skip_serializing_if = "Option::is_none")]
    events: Option<EventsCost>,
    tap_output_bytes: usize,
    transient_pool_bytes: usize,
}

/// Medians over the tapped steps of the time spent in the taps (plan, per-layer reduction, gather;
/// `StepTiming::taps_ms`) and in the detector (matrices + update), and their sum as a share of the
/// median untapped step.
#[derive(Serialize)]
struct Instrumented {
    taps_ms: f64,
    detector_ms: f64,
    share_percent: f64,
}

/// Publishing to the live event stream, inside the tapped steps: median and p90 (ms) with
/// `listeners` listeners, as a share of the median untapped step, and the JSON they took.
#[derive(Serialize)]
struct EventsCost {
    listeners: usize,
    publish: Summary,
    share_percent: f64,
    json_bytes_taken: u64,
}

/// One timed step: wall time, sequence length, and for a tapped step the time inside the taps and
/// the detector.
struct Timed {
    events_ms: f64,
    ms: f64,
    tokens: usize,
    taps_ms: f64,
    detector_ms: f64,
}

pub fn run(args: OverheadArgs) -> Result<()> {
    if args.runs < 2 {
        bail!("--runs must be at least 2 (the interval needs two pairs)");
    }
    let model = args.model.load()?;
    let heads = match &args.heads {
        Some(text) => navheads_heads::config::parse_head_list(text)?,
        None => default_heads(&model),
    };
    let detector_cfg = DetectorConfig {
        heads: heads.clone(),
        ..DetectorConfig::default()
    };
    let probe = args
        .listeners
        .map(|n| EventsProbe::new(&detector_cfg, n, &frame(7)))
        .transpose()?;
    let mut detector: Detector = Detector::new(detector_cfg)?;
    let history: Vec<_> = (0..7)
        .map(|i| model.encode_frame(&frame(i)))
        .collect::<Result<_, _>>()?;
    let current = frame(7);
    let plain = StepOptions::default();
    let tapped = StepOptions {
        taps: heads.clone(),
        ..StepOptions::default()
    };
    let mut step_index = 0usize;
    let mut one_step = |with_taps: bool| -> Result<Timed> {
        let started = Instant::now();
        let mut frames = history.clone();
        frames.push(model.encode_frame(&current)?);
        let out = model.step(
            INSTRUCTION,
            &frames,
            if with_taps { &tapped } else { &plain },
        )?;
        let mut detector_ms = 0.0;
        let mut events_ms = 0.0;
        if with_taps {
            let detecting = Instant::now();
            let a = &out.attention;
            let matrices = (0..a.heads.len())
                .map(|h| FrameInstructionMatrix::new(a.frames, a.tokens, a.head(h).to_vec()))
                .collect::<Result<Vec<_>, _>>()?;
            step_index += 1;
            let anomaly = detector.update(step_index, Pose::default(), &matrices, ())?;
            detector_ms = detecting.elapsed().as_secs_f64() * 1e3;
            if let Some(probe) = &probe {
                events_ms = probe.publish(step_index as u64, &out, &heads, &matrices, anomaly);
            }
        }
        Ok(Timed {
            ms: started.elapsed().as_secs_f64() * 1e3,
            tokens: out.sequence_len,
            taps_ms: out.timing.taps_ms,
            detector_ms,
            events_ms,
        })
    };
    if args.variant != Variant::Both {
        let with_taps = args.variant == Variant::With;
        for i in 0..args.runs + 2 {
            one_step(with_taps)?;
            eprint!("\r{}/{} steps", i + 1, args.runs + 2);
        }
        eprintln!();
        return Ok(());
    }
    for _ in 0..2 {
        one_step(true)?;
        one_step(false)?;
    }
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let (mut taps_ms, mut detector_ms, mut events_ms) = (Vec::new(), Vec::new(), Vec::new());
    let mut tokens = 0;
    for i in 0..args.runs {
        // A B, then B A: each side goes first half of the time.
        for with_taps in if i % 2 == 0 {
            [true, false]
        } else {
            [false, true]
        } {
            let t = one_step(with_taps)?;
            tokens = t.tokens;
            if with_taps {
                a.push(t.ms);
                taps_ms.push(t.taps_ms);
                detector_ms.push(t.detector_ms);
                events_ms.push(t.events_ms);
            } else {
                b.push(t.ms)
            }
        }
        eprint!("\r{}/{} pairs", i + 1, args.runs);
    }
    eprintln!();
    let (with, without) = (Summary::of(&a, "ms"), Summary::of(&b, "ms"));
    let layout = model.layout(INSTRUCTION)?;
    let diffs: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
    let report = Report {
        model: serde_json::to_value(model.summary())?,
        tap_output_bytes: heads.len()
            * layout.frame_spans.len()
            * layout.instruction_span.len()
            * 4,
        transient_pool_bytes: layout.expanded_len * layout.frame_spans.len() * 4,
        heads,
        sequence_tokens: tokens,
        diff_median_ms: with.median - without.median,
        paired_diff_median_ms: Summary::of(&diffs, "ms").median,
        ratio_percent: 100.0 * (with.median - without.median) / without.median,
        paired_diff_ms: MeanInterval::of(&diffs),
        instrumented: {
            let taps = Summary::of(&taps_ms, "ms").median;
            let det = Summary::of(&detector_ms, "ms").median;
            Instrumented {
                taps_ms: taps,
                detector_ms: det,
                share_percent: 100.0 * (taps + det) / without.median,
            }
        },
        events: args.listeners.map(|listeners| {
            let publish = Summary::of(&events_ms, "ms");
            EventsCost {
                listeners,
                share_percent: 100.0 * publish.median / without.median,
                publish,
                json_bytes_taken: 0,
            }
        }),
        without_taps: without,
        with_taps_and_detector: with,
    };
    let mut report = report;
    if let (Some(probe), Some(events)) = (probe, report.events.as_mut()) {
        events.json_bytes_taken = probe.finish();
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let row = |name: &str, s: &Summary| {
        vec![
            name.to_string(),
            format!("{:.2}", s.median),
            format!("{:.2}", s.p90),
            s.runs.to_string(),
        ]
    };
    println!(
        "model {} ({} parameters, {}), {} tokens per step, taps {:?}\n",
        report.model["name"],
        report.model["parameters"],
        report.model["device"],
        report.sequence_tokens,
        report.heads
    );
    print!(
        "{}",
        table(
            &["step", "median ms", "p90 ms", "runs"],
            &[
                row("without taps", &report.without_taps),
                row("with taps + detector", &report.with_taps_and_detector)
            ]
        )
    );
    let ci = &report.paired_diff_ms;
    let pct = |ms: f64| 100.0 * ms / report.without_taps.median;
    println!(
        "\ndifference of medians: {:+.3} ms ({:+.3} %); median paired difference: {:+.3} ms ({:+.3} %)",
        report.diff_median_ms,
        report.ratio_percent,
        report.paired_diff_median_ms,
        pct(report.paired_diff_median_ms)
    );
    println!(
        "mean paired difference: {:+.3} ms, 95 % interval [{:+.3}, {:+.3}] ms ([{:+.3}, {:+.3}] %) over {} pairs",
        ci.mean,
        ci.low,
        ci.high,
        pct(ci.low),
        pct(ci.high),
        ci.n
    );
    let inst = &report.instrumented;
    println!(
        "instrumented inside the tapped step (medians): taps {:.3} ms + detector {:.3} ms = {:.4} % of the untapped step\npaper: +19.8 ms on 583.5 ms (+3.4 %)",
        inst.taps_ms, inst.detector_ms, inst.share_percent
    );
    if let Some(e) = &report.events {
        println!(
            "live event stream with {} listener(s): publishing {:.4} ms median (p90 {:.4} ms) = {:.4} % of the untapped step; the listeners took {} B of JSON",
            e.listeners, e.publish.median, e.publish.p90, e.share_percent, e.json_bytes_taken
        );
    }
    println!(
        "memory: {} B of tapped matrices returned, {} B pooling matrix alive during the prefill only",
        report.tap_output_bytes, report.transient_pool_bytes
    );
    Ok(())
}
