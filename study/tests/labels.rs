//! The phase labeler (§3.2; `docs/conventions.md#phase-labeler-details`): every branch of the state machine on hand-made paths, and the
//! real VLN-CE R2R files (episodes and teacher paths).

use navheads_heads::ActionKind::{self, Forward as F, Stop as S, TurnLeft as L, TurnRight as R};
use navheads_study::labels::{EpisodeCategory, GtLabel, LabelerConfig, label_episode};
use navheads_study::r2r::{read_episodes, read_gt};

const DATA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../shared/data/R2R_VLNCE_v1-3_preprocessed"
);

/// Waypoints every metre along x; the agent moves along x too.
fn line_path() -> Vec<[f64; 3]> {
    (0..5).map(|i| [i as f64, 0.0, 0.0]).collect()
}

fn steps(xs: &[(ActionKind, f64)]) -> Vec<(ActionKind, [f64; 3])> {
    xs.iter().map(|(a, x)| (*a, [*x, 0.0, 0.0])).collect()
}

fn codes(xs: &[(ActionKind, f64)]) -> (Vec<i8>, EpisodeCategory, Option<usize>) {
    let out = label_episode(&line_path(), &steps(xs), &LabelerConfig::default()).unwrap();
    (
        out.labels.iter().map(|l| l.code()).collect(),
        out.category,
        out.truncated_at,
    )
}

#[test]
fn on_track_and_waypoint_advance() {
    // Target starts at waypoint 1 (x = 1). 0.5: first step, Δd = 0. 1.0: d 0.5 → 0. 2.0 and 3.0 reach
    // new waypoints (advanced, Δd = 0).
    let out = label_episode(
        &line_path(),
        &steps(&[(F, 0.5), (F, 1.0), (F, 2.0), (F, 3.0)]),
        &LabelerConfig::default(),
    )
    .unwrap();
    assert_eq!(out.labels, vec![GtLabel::Normal; 4]);
    assert_eq!(
        out.progress.iter().map(|p| p.target_wp).collect::<Vec<_>>(),
        vec![1, 1, 2, 3]
    );
    assert_eq!(
        out.progress.iter().map(|p| p.advanced).collect::<Vec<_>>(),
        vec![false, false, true, true]
    );
    assert!((out.progress[1].dist_delta + 0.5).abs() < 1e-12);
    assert_eq!(out.category, EpisodeCategory::OnlyNormal);
}

#[test]
fn short_deviation_is_flushed_as_normal_and_end_leftovers_stay_normal() {
    // 0.3 deviates (d 0.5 → 0.7), 0.6 is on track again: both normal. 0.4, 0.2 deviate (2 < P) and
    // the episode ends: still normal.
    let (labels, cat, trunc) = codes(&[(F, 0.5), (F, 0.3), (F, 0.6), (F, 0.4), (F, 0.2)]);
    assert_eq!(labels, vec![0, 0, 0, 0, 0]);
    assert_eq!((cat, trunc), (EpisodeCategory::OnlyNormal, None));
}

#[test]
fn full_state_machine_with_rotation_truncation() {
    let xs = [
        (F, 0.5), // 0: first step → 0
        (F, 0.8), // 1: d 0.5 → 0.2 → 0
        (F, 0.6), // 2: deviated (pending 1)
        (L, 0.6), // 3: rotation in 𝒩: skipped, count unchanged
        (F, 0.4), // 4: deviated (pending 2)
        (F, 0.2), // 5: deviated (3 = P) → 𝒜, steps 2, 4, 5 labelled 1 retroactively
        (R, 0.2), // 6: rotation in 𝒜 → 1
        (F, 0.4), // 7: on track in 𝒜 → pending good
        (F, 0.1), // 8: deviated → pending 7 flushed as 1, this one 1
        (F, 0.3), // 9: on track (pending 1)
        (S, 0.3), // 10: STOP, Δd = 0, counts as on track (pending 2)
        (F, 0.5), // 11: on track (3 = P) → truncate at 9
        (F, 0.0), // 12: dropped
    ];
    let (labels, cat, trunc) = codes(&xs);
    assert_eq!(labels, vec![0, 0, 1, -1, 1, 1, 1, 1, 1, -1, -1, -1, -1]);
    assert_eq!(trunc, Some(9));
    assert_eq!(cat, EpisodeCategory::NormalToAnomaly);
}

#[test]
fn anomaly_end_leftovers_and_only_anomaly() {
    // Deviates from the second step: first anomaly label at labelled index 1 → only_anomaly.
    // Two on-track steps at the end (< P) stay anomalous.
    let (labels, cat, trunc) = codes(&[(F, 0.5), (F, 0.3), (F, 0.2), (F, 0.1), (F, 0.3), (F, 0.5)]);
    assert_eq!(labels, vec![0, 1, 1, 1, 1, 1]);
    assert_eq!((cat, trunc), (EpisodeCategory::OnlyAnomaly, None));
}

#[test]
fn patience_and_threshold_are_parameters() {
    let cfg = LabelerConfig {
        patience: 1,
        dist_delta_threshold: 0.0,
    };
    let out = label_episode(&line_path(), &steps(&[(F, 0.5), (F, 0.8), (F, 0.7)]), &cfg).unwrap();
    assert_eq!(
        out.labels,
        vec![GtLabel::Normal, GtLabel::Normal, GtLabel::Anomaly]
    );
    // With a 0.2 m threshold the 0.1 m setback is not a deviation.
    let cfg = LabelerConfig {
        patience: 1,
        dist_delta_threshold: 0.2,
    };
    let out = label_episode(&line_path(), &steps(&[(F, 0.5), (F, 0.8), (F, 0.7)]), &cfg).unwrap();
    assert_eq!(out.category, EpisodeCategory::OnlyNormal);
    assert!(label_episode(&[], &steps(&[(F, 0.0)]), &LabelerConfig::default()).is_err());
    assert!(
        label_episode(
            &line_path(),
            &[],
            &LabelerConfig {
                patience: 0,
                dist_delta_threshold: 0.0
            }
        )
        .is_err()
    );
    // A one-waypoint path tracks waypoint 0.
    let out = label_episode(
        &[[0.0; 3]],
        &steps(&[(F, 1.0), (F, 2.0)]),
        &LabelerConfig::default(),
    )
    .unwrap();
    assert_eq!(out.progress[1].target_wp, 0);
}

/// Groups the teacher's 0.25 m / 15° primitives into VLA-sized steps the way NaVILA acts: up to
/// three equal primitives per step ("move forward 75 cm", "turn left 45 degrees"). The labeler is
/// meant for that granularity: at 0.25 m per step, walking from a reached waypoint towards the next
/// one takes more than P steps of growing distance to the old target.
fn vla_steps(dense: &[(ActionKind, [f64; 3])]) -> Vec<(ActionKind, [f64; 3])> {
    let mut out: Vec<(ActionKind, [f64; 3])> = Vec::new();
    let mut run = 0;
    for (i, (a, p)) in dense.iter().enumerate() {
        if i > 0 && dense[i - 1].0 == *a && run < 3 && *a != ActionKind::Stop {
            out.last_mut().unwrap().1 = *p;
            run += 1;
        } else {
            out.push((*a, *p));
            run = 1;
        }
    }
    out
}

#[test]
fn real_r2r_episodes_and_teacher_paths() {
    let episodes = read_episodes(format!("{DATA}/val_seen/val_seen.json.gz")).unwrap();
    assert_eq!(episodes.len(), 778);
    assert!(
        episodes
            .iter()
            .all(|e| e.reference_path.len() >= 2 && !e.instruction.is_empty())
    );
    let gt = read_gt(format!("{DATA}/val_seen/val_seen_gt.json.gz")).unwrap();
    assert_eq!(gt.len(), 778);
    let cfg = LabelerConfig::default();
    let (mut normal, mut caught) = (0, 0);
    for ep in &episodes {
        let path = &gt[&ep.episode_id];
        let dense = path.trajectory().unwrap();
        assert_eq!(
            dense
                .iter()
                .filter(|(a, _)| *a == ActionKind::Forward)
                .count(),
            path.forward_steps
        );
        assert_eq!(dense.last().map(|(a, _)| *a), Some(ActionKind::Stop));
        let traj = vla_steps(&dense);
        // The teacher following the reference path.
        let out = label_episode(&ep.reference_path, &traj, &cfg).unwrap();
        if out.category != EpisodeCategory::OnlyNormal {
            continue;
        }
        normal += 1;
        // The teacher walking the first half, then retracing its steps back to the start.
        let half = traj.len() / 2;
        let mut astray: Vec<_> = traj[..half].to_vec();
        // Only the forward steps' positions: a turn's repeated position would read as "no setback".
        astray.extend(
            traj[..half]
                .iter()
                .rev()
                .filter(|(a, _)| *a == ActionKind::Forward)
                .map(|(_, p)| (ActionKind::Forward, *p)),
        );
        let out = label_episode(&ep.reference_path, &astray, &cfg).unwrap();
        caught += usize::from(out.category == EpisodeCategory::NormalToAnomaly);
    }
    let total = episodes.len();
    eprintln!("teacher only_normal {normal}/{total}, retracing N→A {caught}/{normal}");
    // About 60 % of teacher paths come out only-normal (Table 1 reports 56–62 % for NaVILA): the rest
    // pause near a waypoint long enough for P growing distances to the old target.
    assert!(
        normal * 100 >= total * 50,
        "teacher paths labelled normal: {normal}/{total}"
    );
    assert!(
        caught * 100 >= normal * 85,
        "retracing detected: {caught}/{normal}"
    );
}
