//! The detector in q8_0 against f32: the same episodes (three instructions, twelve steps of
//! different frames each) served by an f32 server and by a q8_0 server give the same answers, R_t
//! within `R_T_TOLERANCE` and E_t within `E_T_TOLERANCE`, and fire at the same steps. The
//! threshold is set between two of the f32 run's R_t values that lie further apart than the
//! tolerance allows either precision to move, so firing is decided by the detector, not by
//! rounding; a threshold no R_t crosses would make "fired at the same steps" vacuous, so the test
//! checks that some steps fire and some do not.

mod common;

use common::{TestServer, test_config};
use navheads_api::StepResponse;
use navheads_model::{DeviceChoice, LoadOptions, Precision};
use navheads_server::ServeConfig;
use serde_json::{Value, json};

/// Largest |R_t(q8_0) − R_t(f32)| allowed. R_t is E_t over its window's mean, near 1 here (the
/// tiny model's random heads spread it over ±2e-3); measured worst 2.1e-5 on these episodes.
const R_T_TOLERANCE: f64 = 5e-5;
/// Largest |E_t(q8_0) − E_t(f32)| allowed (E_t is a normalised entropy in [0, 1]).
const E_T_TOLERANCE: f64 = 5e-5;
const STEPS: u8 = 12;

const INSTRUCTIONS: [&str; 3] = [
    "Walk past the sofa and stop at the door.",
    "Turn left at the blue wall, then go straight until you reach the kitchen table.",
    "Go up the stairs.",
];

fn server(precision: Precision) -> TestServer {
    TestServer::start(ServeConfig {
        load: LoadOptions::new(DeviceChoice::Cpu, Some(precision)).unwrap(),
        ..test_config()
    })
}

/// One episode's steps on a server, with the detector's threshold `tau` (direction above).
fn episode(t: &TestServer, e: usize, tau: f64) -> Vec<StepResponse> {
    let id = t.create(json!({
        "instruction": INSTRUCTIONS[e],
        "detector": {"heads": [[1, 0], [1, 2], [0, 3]], "window": 2, "patience": 1,
                     "threshold": tau, "direction": "above"},
    }));
    (0..STEPS)
        .map(|s| {
            let v: Value = t.step_ok(
                &id,
                s.wrapping_mul(23).wrapping_add(e as u8 * 7),
                f64::from(s) * 0.25,
                json!({}),
            );
            serde_json::from_value(v).unwrap()
        })
        .collect()
}

fn r_ts(steps: &[StepResponse]) -> Vec<Option<f64>> {
    steps
        .iter()
        .map(|s| s.anomaly.as_ref().unwrap().r_t)
        .collect()
}

#[test]
fn q8_0_detector_agrees_with_f32_on_the_same_episodes() {
    let (f32_server, q8_server) = (server(Precision::F32), server(Precision::Q8_0));

    // A threshold no R_t reaches: the probe run that places the real one.
    let probe: Vec<f64> = (0..INSTRUCTIONS.len())
        .flat_map(|e| r_ts(&episode(&f32_server, e, 1e9)))
        .flatten()
        .collect();
    let mut sorted = probe.clone();
    sorted.sort_by(f64::total_cmp);
    // The widest gap in the middle half of the values, so several steps fall on each side.
    let (lo, hi) = (sorted.len() / 4, 3 * sorted.len() / 4);
    let k = (lo..hi)
        .max_by(|&a, &b| (sorted[a + 1] - sorted[a]).total_cmp(&(sorted[b + 1] - sorted[b])))
        .unwrap();
    let gap = sorted[k + 1] - sorted[k];
    assert!(
        gap > 2.0 * R_T_TOLERANCE,
        "R_t values too close to place a threshold: gap {gap:.2e} among {sorted:?}"
    );
    let tau = (sorted[k] + sorted[k + 1]) / 2.0;

    let (mut worst_r, mut worst_e, mut fired, mut scored) = (0f64, 0f64, 0, 0);
    for e in 0..INSTRUCTIONS.len() {
        let want = episode(&f32_server, e, tau);
        let got = episode(&q8_server, e, tau);
        for (s, (w, g)) in want.iter().zip(&got).enumerate() {
            let (wa, ga) = (w.anomaly.as_ref().unwrap(), g.anomaly.as_ref().unwrap());
            assert_eq!(
                g.action.as_ref().unwrap().raw_text,
                w.action.as_ref().unwrap().raw_text,
                "episode {e} step {s}: answer"
            );
            assert_eq!(ga.fired, wa.fired, "episode {e} step {s}: fired");
            assert_eq!(ga.r_t.is_some(), wa.r_t.is_some(), "episode {e} step {s}");
            if let (Some(a), Some(b)) = (ga.r_t, wa.r_t) {
                assert!(
                    (b - tau).abs() > R_T_TOLERANCE,
                    "episode {e} step {s}: R_t {b} within the tolerance of τ {tau}"
                );
                worst_r = worst_r.max((a - b).abs());
                scored += 1;
            }
            worst_e = worst_e.max((ga.e_t - wa.e_t).abs());
            fired += usize::from(wa.fired);
        }
    }
    println!(
        "q8_0 vs f32: worst |ΔR_t| {worst_r:.2e}, |ΔE_t| {worst_e:.2e}; {fired} of {scored} scored steps fired (τ {tau:.4})"
    );
    assert!(worst_r <= R_T_TOLERANCE, "R_t differs by {worst_r:.2e}");
    assert!(worst_e <= E_T_TOLERANCE, "E_t differs by {worst_e:.2e}");
    assert!(
        fired > 0 && fired < scored,
        "{fired} of {scored} steps fired"
    );
}
