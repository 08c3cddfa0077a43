//! The server stops mid-episode and comes back.
//!
//! What the contract promises, and so what this tests: the server stops while the robot drives an
//! answer it already holds, a committed primitive, which it finishes; from the tick it asks for
//! its next plan and gets no answer it holds zero through the smoother (at rest within 0.5 s of
//! simulated time: 0.5 m/s at 1 m/s²; in practice it is already at rest, since it brakes into
//! each subgoal) and stays at rest while the link retries with backoff. Episodes live in the server's
//! memory, so a restarted server (a new instance on the same port) answers the old episode id with
//! 404 `episode_not_found`, a failure retrying cannot fix: the robot then opens a new episode on
//! the new server from where it stands and drives it to `stop`.
//!
//! The episode logs of the run (the interrupted one, closed at shutdown without a summary, and the
//! resumed one) then go through the study's label, select and sweep stages.

use std::collections::BTreeSet;
use std::path::Path;

use navheads_controller::client::{ClientError, episode_request};
use navheads_controller::geometry::{Pose2, yaw};
use navheads_controller::navigator::NavigatorError;
use navheads_controller::{TickOutcome, Twist};
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::api::{ErrorCode, FinishRequest};
use navheads_study::labels::{LabelerConfig, Labels};
use navheads_study::r2r::{R2rEpisode, R2rIndex};
use navheads_study::study;
use navheads_study::sweep::SweepGrid;
use navheads_tests::server::{
    WALL_LIMIT, any_port, client, loopback_config, serve, stopping_model,
};
use navheads_tests::world::{sim_robot, world};
use navheads_tests::{Drive, Sample};

const INSTRUCTION: &str = "Walk forward along the clear way and stop.";
/// The smoother brings 0.5 m/s to rest at 1 m/s² in this long (s).
const STOP_WITHIN_S: f64 = 0.5;
/// Simulated time the robot spends without a server before the new one starts (s).
const OUTAGE_S: f64 = 3.0;

#[test]
fn the_server_stops_mid_episode_and_the_robot_holds_then_resumes() {
    let model_dir = tempfile::tempdir().unwrap();
    let logs = tempfile::tempdir().unwrap();
    let model = stopping_model(model_dir.path()).unwrap();
    let first = serve(loopback_config(
        any_port(),
        model.clone(),
        Some(logs.path()),
    ))
    .unwrap();
    let addr = first.addr();
    let url = first.url();
    let (terrain, start) = world().unwrap();
    let mut drive = Drive::open(
        &url,
        &episode_request(INSTRUCTION, None),
        sim_robot(terrain, start).unwrap(),
    )
    .unwrap();
    let interrupted = drive.episode_id().to_string();
    // The first answer is in and the robot is driving it: the server goes away now.
    let moving = drive
        .run_until("driving the first action", |s| {
            s.stats.actions == 1 && s.cmd.v >= 0.15
        })
        .unwrap();
    first.shutdown().unwrap();
    let down_at = drive.samples.len();
    let sent_before = moving.link.sent;

    // The robot finishes its primitive, asks for the next plan, gets no answer, retries.
    drive
        .run_until("a failed call to the stopped server", |s| {
            s.link.retryable_errors >= 1
        })
        .unwrap();
    let asked = drive.samples[down_at..]
        .iter()
        .position(|s| s.link.sent > sent_before)
        .map(|k| down_at + k)
        .expect("the robot asked the stopped server");
    let t_asked = drive.samples[asked].t_s;

    // The robot waits out the outage on simulated time: the link retries on the wall clock.
    drive
        .run_until("the outage", |s| s.t_s >= t_asked + OUTAGE_S)
        .unwrap();

    // A new server instance on the same port.
    let second = serve(loopback_config(addr, model, Some(logs.path()))).unwrap();
    let lost = loop {
        match drive.tick() {
            Ok(_) => {}
            Err(NavigatorError::Planner(ClientError::Api { code, status, .. })) => {
                break (code, status);
            }
            Err(other) => panic!("the navigator failed otherwise: {other}"),
        }
        assert!(
            drive.clock_s() - t_asked < WALL_LIMIT.as_secs_f64() * 100.0,
            "the robot never reached the new server"
        );
    };
    assert_eq!(lost, (ErrorCode::EpisodeNotFound, 404));
    let outage: Vec<Sample> = drive.samples[asked..].to_vec();
    assert_at_rest_after(&outage, t_asked + STOP_WITHIN_S);
    // Between the shutdown and the request it only finished its 0.25 m primitive.
    let finished_primitive =
        (drive.samples[asked].pose.translation.vector - moving.pose.translation.vector).norm();
    assert!(finished_primitive < 0.25, "drove {finished_primitive} m");

    // Resume: a new episode on the new server, from where the robot stands, driven to `stop`.
    let held_at = drive.sim().pose();
    let api = client(&second.url()).unwrap();
    drive
        .reopen(&second.url(), &episode_request(INSTRUCTION, None))
        .unwrap();
    let resumed = drive.episode_id().to_string();
    assert_ne!(
        resumed, interrupted,
        "the restarted server reissued an old id"
    );
    let last = drive
        .run_until("the resumed episode's stop", |s| {
            s.outcome == TickOutcome::Stopped
        })
        .unwrap();
    assert!(last.stats.actions >= 2, "{:?}", last.stats);
    let view = api.episode(&resumed).unwrap();
    let first_pose = view
        .trace
        .iter()
        .find_map(|e| match e {
            navheads_server::api::TraceEvent::Step { pose, .. } => Some(*pose),
            _ => None,
        })
        .unwrap();
    assert!((first_pose.x - held_at.translation.x).abs() < 1e-9);
    assert!((first_pose.y - held_at.translation.y).abs() < 1e-9);
    assert!(!drive.sim().collided());
    api.finish(
        &resumed,
        &FinishRequest {
            success: true,
            spl: 1.0,
            extra: Default::default(),
        },
    )
    .unwrap();
    second.shutdown().unwrap();

    study_goes_through(logs.path(), &[&interrupted, &resumed], &start);
}

/// From `t_s` on, until the last sample, every command is zero and the robot does not move.
fn assert_at_rest_after(samples: &[Sample], t_s: f64) {
    let rest: Vec<&Sample> = samples.iter().filter(|s| s.t_s >= t_s - 1e-9).collect();
    assert!(rest.len() > 5, "the outage lasted {} ticks", rest.len());
    let first = rest[0].pose;
    for s in &rest {
        assert_eq!(
            s.cmd,
            Twist::ZERO,
            "moving at t = {:.1} s: {:?}",
            s.t_s,
            s.cmd
        );
        assert!((s.pose.translation.vector - first.translation.vector).norm() < 1e-12);
    }
}

/// label → select → sweep on the logs, against a reference path straight along the start heading.
fn study_goes_through(logs: &Path, episode_ids: &[&str], start: &Pose2) {
    let heading = nalgebra::Vector2::new(yaw(start).cos(), yaw(start).sin());
    let reference_path: Vec<[f64; 3]> = (0..=4)
        .map(|k| {
            let p = start.translation.vector + heading * (0.5 * k as f64);
            [p.x, p.y, 0.0]
        })
        .collect();
    let mut r2r = R2rIndex::default();
    r2r.extend(episode_ids.iter().map(|id| R2rEpisode {
        episode_id: id.to_string(),
        instruction: INSTRUCTION.to_string(),
        reference_path: reference_path.clone(),
        start_position: reference_path[0],
        scene_id: "sim/evaluation-tile-seed-10".to_string(),
    }));
    let read = || read_logs(&[logs.to_path_buf()], None, ReadOptions::default()).unwrap();
    let logged: Vec<String> = read().map(|e| e.unwrap().episode_id).collect();
    assert_eq!(
        logged.iter().map(String::as_str).collect::<BTreeSet<_>>(),
        episode_ids.iter().copied().collect::<BTreeSet<_>>()
    );

    let labelled = study::label(&r2r, read(), &LabelerConfig::default()).unwrap();
    assert!(labelled.missing.is_empty(), "{:?}", labelled.missing);
    assert!(labelled.counts.normal_steps > 0, "{:?}", labelled.counts);
    let labels = Labels::from_rows(&labelled.rows);

    let ranking = study::select(read(), &labels, None, 20).unwrap();
    assert!(!ranking.ranking.is_empty() && ranking.k >= 1);

    let set = study::study_set(read(), &labels, &ranking.head_order()).unwrap();
    assert_eq!(set.episodes.len(), episode_ids.len());
    let swept = study::sweep(&set, &SweepGrid::default(), &|_| {}).unwrap();
    assert!(!swept.rows.is_empty());
    let best = swept.best.detector_config();
    best.validate().unwrap();
    assert!(best.heads.iter().all(|h| ranking.head_order().contains(h)));
}
