//! The online detector (Eq. 5; `docs/method.md#the-detector`): hand-checked R_t, patience, firing, the safe checkpoint and
//! restore, errors on bad input; the patience rule ([`AlarmRule`]) against the sweep's one-pass
//! scoring on every step, and the online detector against the offline R_t and scoring.

use navheads_heads::detector::relative_entropy;
use navheads_heads::{
    AlarmRule, AnomalyState, Detector, DetectorConfig, Direction, FieldError,
    FrameInstructionMatrix, HeadsError, Pose,
};
use navheads_study::dataset::r_t_series;
use navheads_study::evaluate::{Scratch, score_episode_patiences};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn cfg(window: usize, patience: usize, threshold: f64) -> DetectorConfig {
    DetectorConfig {
        heads: vec![(0, 0)],
        window,
        patience,
        threshold,
        direction: Direction::Above,
    }
}

fn pose(x: f64) -> Pose {
    Pose {
        x,
        y: 0.0,
        z: 0.0,
        yaw: 0.0,
    }
}

#[test]
fn r_t_patience_and_checkpoint_by_hand() {
    // W = 2, P = 2, τ = 1.1. E: 0.5, 0.5, 0.5, 0.6, 0.7, 0.5.
    let mut d: Detector<&str> = Detector::new(cfg(2, 2, 1.1)).unwrap();
    let es = [0.5, 0.5, 0.5, 0.6, 0.7, 0.5];
    let tags = ["a", "b", "c", "d", "e", "f"];
    let mut out = Vec::new();
    for (t, (e, tag)) in es.iter().zip(tags).enumerate() {
        out.push(d.update_signal(t, pose(t as f64), *e, tag).unwrap());
    }
    // Steps 0, 1: warm-up, no R_t; the checkpoint follows them.
    assert!(out[0].r_t.is_none() && out[1].r_t.is_none());
    // Step 2: 0.5 / (0.5 + 1e-6) = 0.999998 → not suspicious.
    assert!((out[2].r_t.unwrap() - relative_entropy(0.5, 0.5)).abs() < 1e-15);
    assert_eq!(out[2].consecutive, 0);
    // Step 3: 0.6 / 0.5 = 1.2 > 1.1 → 1. Step 4: 0.7 / 0.55 = 1.2727 → 2 = P: fires, anomaly.
    assert_eq!(
        (out[3].consecutive, out[3].state, out[3].fired),
        (1, AnomalyState::Normal, false)
    );
    assert_eq!(
        (out[4].consecutive, out[4].state, out[4].fired),
        (2, AnomalyState::Anomaly, true)
    );
    // Step 5: 0.5 / 0.65 → back to 0, normal, checkpoint moves to 5.
    assert_eq!(
        (out[5].consecutive, out[5].state, out[5].fired),
        (0, AnomalyState::Normal, false)
    );
    let cp = d.checkpoint().unwrap().clone();
    assert_eq!(
        (cp.step, cp.attachment, cp.buffer.clone()),
        (5, "f", vec![0.7, 0.5])
    );
    assert_eq!(out[4].e_t, 0.7);
    let json = serde_json::to_value(out[4]).unwrap();
    assert_eq!(json["state"], "anomaly");
    assert!(serde_json::to_value(out[0]).unwrap()["r_t"].is_null());
}

#[test]
fn checkpoint_stays_before_a_suspicious_run_and_restore_replays() {
    let mut d: Detector<usize> = Detector::new(cfg(2, 3, 1.1)).unwrap();
    let es = [0.5, 0.5, 0.5, 0.6, 0.7, 0.8];
    let mut fired_at = None;
    for (t, e) in es.iter().enumerate() {
        let dec = d.update_signal(t, pose(t as f64), *e, t * 10).unwrap();
        if dec.fired {
            fired_at = Some(t);
        }
    }
    // Suspicious from step 3; fires at 5; the checkpoint is the last clean step, 2.
    assert_eq!(fired_at, Some(5));
    let cp = d.checkpoint().unwrap().clone();
    assert_eq!((cp.step, cp.pose, cp.attachment), (2, pose(2.0), 20));
    assert_eq!(cp.buffer, vec![0.5, 0.5]);
    // Restored, the detector continues as if steps 3.. never happened.
    d.restore(&cp).unwrap();
    assert!(matches!(
        d.update_signal(2, pose(0.0), 0.5, 0),
        Err(HeadsError::StepOrder { step: 2, last: 2 })
    ));
    let again = d.update_signal(3, pose(3.0), 0.6, 30).unwrap();
    assert_eq!(again.consecutive, 1);
    assert!((again.r_t.unwrap() - relative_entropy(0.6, 0.5)).abs() < 1e-15);
    // A checkpoint from a detector with a larger window is refused.
    let mut small: Detector<usize> = Detector::new(cfg(1, 1, 1.1)).unwrap();
    assert!(small.restore(&cp).is_err());
}

#[test]
fn matrices_are_checked_not_trusted() {
    let mut d: Detector = Detector::new(DetectorConfig::default()).unwrap();
    let good = FrameInstructionMatrix::new(8, 4, vec![0.1; 32]).unwrap();
    let err = d
        .update(0, Pose::default(), &[good.clone(), good.clone()], ())
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("2 matrices for 3 configured heads"),
        "{err}"
    );
    let bad = FrameInstructionMatrix {
        frames: 8,
        tokens: 4,
        values: vec![0.1; 31],
    };
    let err = d
        .update(0, Pose::default(), &[good.clone(), bad, good.clone()], ())
        .unwrap_err();
    assert!(err.to_string().contains("head 16,1"), "{err}");
    // Nothing was consumed by the failed calls.
    assert!(d.checkpoint().is_none());
    let dec = d
        .update(0, Pose::default(), &[good.clone(), good.clone(), good], ())
        .unwrap();
    // Uniform rows: E_t = 1.
    assert!((dec.e_t - 1.0).abs() < 1e-9);
    assert!(matches!(
        Detector::<()>::new(DetectorConfig {
            window: 0,
            ..DetectorConfig::default()
        }),
        Err(HeadsError::Config(FieldError {
            field: "window",
            ..
        }))
    ));
}

#[test]
fn never_fires_before_w_plus_p_steps() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..300 {
        let w = rng.random_range(1..=10);
        let p = rng.random_range(1..=10);
        let threshold = rng.random_range(0.5..1.5);
        let direction = if rng.random::<bool>() {
            Direction::Above
        } else {
            Direction::Below
        };
        let c = DetectorConfig {
            heads: vec![(1, 2), (3, 4)],
            window: w,
            patience: p,
            threshold,
            direction,
        };
        let mut d: Detector = Detector::new(c).unwrap();
        for t in 0..40 {
            let mats: Vec<FrameInstructionMatrix> = (0..2)
                .map(|_| {
                    FrameInstructionMatrix::new(
                        8,
                        6,
                        (0..48).map(|_| rng.random::<f32>()).collect(),
                    )
                    .unwrap()
                })
                .collect();
            let dec = d.update(t, Pose::default(), &mats, ()).unwrap();
            if t < w + p - 1 {
                // Steps 0..W−1 have no R_t; the P-th suspicious step is at index ≥ W + P − 1.
                assert!(
                    !dec.fired && dec.state == AnomalyState::Normal,
                    "fired at step {t} with W={w} P={p}"
                );
            }
            assert_eq!(dec.r_t.is_some(), t >= w);
        }
    }
}

/// What the sweep's one-pass scoring says about each step, for each of `patiences`: whether the
/// step is alarmed, and the first step that fired so far. The one-pass form reports only counts and
/// the first firing step of an episode, so step i is read off the episode cut after it: it is
/// alarmed when that cut has one more alarmed step (instant scoring, `tt + ft`) than the cut
/// before it.
fn sweep_per_step(
    anomaly: &[bool],
    scores: &[f64],
    threshold: f64,
    direction: Direction,
    patiences: &[usize],
) -> Vec<Vec<(bool, Option<usize>)>> {
    let mut scratch = Scratch::default();
    let mut cut = |n: usize| {
        let mut out = Vec::new();
        score_episode_patiences(
            &anomaly[..n],
            &scores[..n],
            threshold,
            direction,
            patiences,
            &mut scratch,
            |_, o| out.push((o.instant.tt + o.instant.ft, o.fire)),
        );
        out
    };
    let mut before = cut(0);
    (1..=scores.len())
        .map(|n| {
            let now = cut(n);
            let step = now
                .iter()
                .zip(&before)
                .map(|(&(alarmed, fire), &(alarmed_before, _))| {
                    assert!(alarmed - alarmed_before <= 1);
                    (alarmed > alarmed_before, fire)
                })
                .collect();
            before = now;
            step
        })
        .collect()
}

fn random_direction(rng: &mut ChaCha8Rng) -> Direction {
    if rng.random::<bool>() {
        Direction::Above
    } else {
        Direction::Below
    }
}

#[test]
fn sweep_scoring_matches_the_rule_on_every_step_in_both_directions() {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    // P = 0 acts as 1; P up to past the episode length, so the count itself is read back.
    let patiences: Vec<usize> = (0..=42).collect();
    let mut seen = [[0usize; 2]; 2];
    for case in 0..600 {
        let direction = if case % 2 == 0 {
            Direction::Above
        } else {
            Direction::Below
        };
        let n = rng.random_range(1..=40);
        let warm_up = rng.random_range(0..=5);
        let anomaly: Vec<bool> = (0..n).map(|_| rng.random::<f64>() < 0.4).collect();
        // R_t around τ, NaN in the warm-up and on one step in ten.
        let scores: Vec<f64> = (0..n)
            .map(|i| {
                if i < warm_up || rng.random::<f64>() < 0.1 {
                    f64::NAN
                } else {
                    rng.random_range(0.8..1.2)
                }
            })
            .collect();
        let threshold = rng.random_range(0.9..1.1);
        let sweep = sweep_per_step(&anomaly, &scores, threshold, direction, &patiences);
        for (j, &patience) in patiences.iter().enumerate() {
            let rule = AlarmRule {
                threshold,
                direction,
                patience,
            };
            let (mut consecutive, mut first_fire) = (0, None);
            for (i, s) in scores.iter().enumerate() {
                let score = (!s.is_nan()).then_some(*s);
                let want = rule.step(consecutive, score);
                if want.fired {
                    first_fire.get_or_insert(i);
                }
                let (alarmed, fire) = sweep[i][j];
                assert_eq!(
                    (alarmed, fire),
                    (want.alarmed, first_fire),
                    "case {case}, {direction:?}, P = {patience}, step {i}: score {s}, count {consecutive} -> {}",
                    want.consecutive
                );
                // An unscored step keeps the count; a scored one sets it by τ alone.
                match score {
                    None => assert_eq!(want.consecutive, consecutive),
                    Some(r) => assert_eq!(
                        want.consecutive,
                        if direction.holds(r, threshold) {
                            consecutive + 1
                        } else {
                            0
                        }
                    ),
                }
                consecutive = want.consecutive;
                seen[usize::from(direction == Direction::Below)][usize::from(want.alarmed)] += 1;
            }
        }
        // On a scored step the count is the number of P ≥ 1 the step is alarmed for.
        let mut consecutive = 0;
        let rule = AlarmRule {
            threshold,
            direction,
            patience: 1,
        };
        for (i, s) in scores.iter().enumerate() {
            let score = (!s.is_nan()).then_some(*s);
            consecutive = rule.count(consecutive, score);
            let alarmed_for = sweep[i][1..].iter().filter(|(a, _)| *a).count();
            assert_eq!(
                alarmed_for,
                if score.is_some() { consecutive } else { 0 },
                "case {case}, step {i}"
            );
        }
    }
    // Both directions saw alarmed and quiet steps.
    assert!(seen.iter().flatten().all(|&n| n > 1000), "{seen:?}");
}

#[test]
fn online_detector_matches_offline_scoring_on_every_step() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let patiences: Vec<usize> = (1..=12).collect();
    let mut fired = [0usize; 2];
    for case in 0..300 {
        let (w, p) = (rng.random_range(1..=6), rng.random_range(1..=5));
        let direction = random_direction(&mut rng);
        let tau = rng.random_range(0.95..1.05);
        // E_t with steps the study has no signal for (NaN): the offline R_t skips them and the
        // online detector never sees them.
        let signal: Vec<f64> = (0..30)
            .map(|_| {
                if rng.random::<f64>() < 0.1 {
                    f64::NAN
                } else {
                    rng.random_range(0.4..0.6)
                }
            })
            .collect();
        let mut d: Detector = Detector::new(DetectorConfig {
            heads: vec![(0, 0)],
            window: w,
            patience: p,
            threshold: tau,
            direction,
        })
        .unwrap();
        let online: Vec<_> = signal
            .iter()
            .enumerate()
            .map(|(t, e)| {
                (!e.is_nan()).then(|| d.update_signal(t, Pose::default(), *e, ()).unwrap())
            })
            .collect();
        let offline = r_t_series(&signal, w);
        let anomaly = vec![false; signal.len()];
        let sweep = sweep_per_step(&anomaly, &offline, tau, direction, &patiences);
        let mut first_fire = None;
        for (t, (dec, r)) in online.iter().zip(&offline).enumerate() {
            let (alarmed, fire) = sweep[t][p - 1];
            let alarmed_for = sweep[t].iter().filter(|(a, _)| *a).count();
            let Some(dec) = dec else {
                assert!(r.is_nan() && !alarmed, "case {case}, step {t}");
                assert_eq!(fire, first_fire, "case {case}, step {t}");
                continue;
            };
            let at = format!("case {case}, {direction:?}, W = {w}, P = {p}, step {t}");
            assert_eq!(dec.r_t.unwrap_or(f64::NAN).to_bits(), r.to_bits(), "{at}");
            assert_eq!(dec.state == AnomalyState::Anomaly, alarmed, "{at}");
            if dec.fired {
                first_fire.get_or_insert(t);
                fired[usize::from(direction == Direction::Below)] += 1;
            }
            assert_eq!(fire, first_fire, "{at}");
            let count = if dec.r_t.is_some() {
                dec.consecutive
            } else {
                0
            };
            assert_eq!(alarmed_for, count.min(patiences.len()), "{at}");
        }
    }
    assert!(fired.iter().all(|&n| n > 50), "{fired:?}");
}
