//! A forced anomaly end to end: a detector that must fire (τ = 0, patience 1) on the embedded tiny
//! model, the navigator drives the simulated robot back to the checkpoint pose, the server restores
//! its frame history, step counter and entropy buffer, and the next step is scored against the
//! restored buffer.

use navheads_controller::RollbackPhase;
use navheads_controller::client::episode_request;
use navheads_controller::geometry::{wrap_angle, yaw};
use navheads_heads::detector::relative_entropy;
use navheads_server::ModelChoice;
use navheads_server::api::{Checkpoint, TraceEvent};
use navheads_tests::Drive;
use navheads_tests::server::{any_port, client, firing_detector, loopback_config, serve};
use navheads_tests::world::{sim_robot, world};

/// W of the forced detector: steps 0 and 1 fill the buffer, step 2 fires, the checkpoint is step 1.
const WINDOW: usize = 2;

/// The rollback test's tolerances, as the rollback state machine promises them (m, rad).
const POSITION_TOLERANCE_M: f64 = 0.10;
const HEADING_TOLERANCE_RAD: f64 = 0.05;

#[test]
fn a_forced_anomaly_rolls_back_to_the_checkpoint() {
    let srv = serve(loopback_config(any_port(), ModelChoice::EmbeddedTiny, None)).unwrap();
    let api = client(&srv.url()).unwrap();
    let server_heads = api
        .create_episode(&episode_request("probe", None))
        .unwrap()
        .detector
        .heads;
    let (terrain, start) = world().unwrap();
    let mut drive = Drive::open(
        &srv.url(),
        &episode_request(
            "Walk forward along the clear way.",
            Some(firing_detector(&server_heads, WINDOW)),
        ),
        sim_robot(terrain, start).unwrap(),
    )
    .unwrap();
    assert_eq!(drive.runner.episode().detector.threshold, 0.0);
    let id = drive.episode_id().to_string();
    // Until the server's rollback answer has been applied: Restoring, then Navigating again.
    let mut restoring = false;
    let restored = drive
        .run_until("the rollback", |s| {
            restoring |= s.phase == RollbackPhase::Restoring;
            restoring && s.phase == RollbackPhase::Navigating
        })
        .unwrap();
    assert_eq!(restored.stats.rollbacks, 1);
    assert!(!drive.sim().collided());

    let view = api.episode(&id).unwrap();
    let checkpoint: Checkpoint = view
        .trace
        .iter()
        .find_map(|e| match e {
            TraceEvent::Rollback { checkpoint } => Some(checkpoint.clone()),
            _ => None,
        })
        .expect("the server recorded the rollback");
    assert_eq!((checkpoint.step, checkpoint.frames), (1, 2));

    // The robot went somewhere (the executed forwards) and came back to the checkpoint pose.
    let cp = checkpoint.pose;
    let dist = |p: &navheads_controller::geometry::Pose2| {
        ((p.translation.x - cp.x).powi(2) + (p.translation.y - cp.y).powi(2)).sqrt()
    };
    let farthest = drive
        .samples
        .iter()
        .map(|s| dist(&s.pose))
        .fold(0.0, f64::max);
    assert!(
        farthest > 0.3,
        "the robot never left the checkpoint ({farthest} m)"
    );
    assert!(
        dist(&restored.pose) <= POSITION_TOLERANCE_M,
        "{} m from the checkpoint",
        dist(&restored.pose)
    );
    let heading = wrap_angle(yaw(&restored.pose) - cp.yaw).abs();
    assert!(
        heading <= HEADING_TOLERANCE_RAD,
        "{heading} rad off the checkpoint heading"
    );

    // The next step: the forced detector fires again on it (τ = 0), so a second rollback starts
    // once its answer is in. Everything about that step is in the server's trace.
    drive
        .run_until("the step after the rollback", |s| s.stats.rollbacks == 2)
        .unwrap();
    let trace = api.episode(&id).unwrap().trace;
    let rollback_at = trace
        .iter()
        .position(|e| matches!(e, TraceEvent::Rollback { .. }))
        .unwrap();
    let steps_before: Vec<(u64, usize, f64)> = trace[..rollback_at]
        .iter()
        .filter_map(|e| match e {
            TraceEvent::Step {
                step,
                frames,
                anomaly,
                ..
            } => Some((*step, *frames, anomaly.e_t)),
            _ => None,
        })
        .collect();
    assert_eq!(
        steps_before.iter().map(|s| (s.0, s.1)).collect::<Vec<_>>(),
        [(0, 1), (1, 2), (2, 3)],
        "steps 0 and 1 fill the buffer, step 2 fires"
    );
    let (step, frames, anomaly, action) = trace[rollback_at + 1..]
        .iter()
        .find_map(|e| match e {
            TraceEvent::Step {
                step,
                frames,
                anomaly,
                action,
                ..
            } => Some((*step, *frames, *anomaly, action.clone())),
            _ => None,
        })
        .expect("a step after the rollback");
    // History and step counter continue from the checkpoint: its step + 1, its frames + this one.
    assert_eq!(step, checkpoint.step + 1);
    assert_eq!(frames, checkpoint.frames + 1);
    // R_t is E_t over the checkpoint's buffer (the E of steps 0 and 1), not the one that held the
    // rolled-back step 2.
    let mean = |es: &[f64]| es.iter().sum::<f64>() / es.len() as f64;
    let restored_buffer = [steps_before[0].2, steps_before[1].2];
    let stale_buffer = [steps_before[1].2, steps_before[2].2];
    let r_t = anomaly.r_t.expect("a scored step");
    let want = relative_entropy(anomaly.e_t, mean(&restored_buffer));
    let stale = relative_entropy(anomaly.e_t, mean(&stale_buffer));
    assert!(
        (r_t - want).abs() < 1e-12,
        "R_t {r_t}, restored buffer gives {want}"
    );
    assert!(
        (stale - want).abs() > 1e-9,
        "the buffers must differ for this check to mean anything"
    );
    assert!(anomaly.fired, "τ = 0 fires on every scored step");
    // The checkpoint step's answer was banned once after the rollback.
    let checkpoint_answer = trace[..rollback_at]
        .iter()
        .find_map(|e| match e {
            TraceEvent::Step {
                step: 1, action, ..
            } => Some(action.raw_text.clone()),
            _ => None,
        })
        .unwrap();
    assert_ne!(action.raw_text, checkpoint_answer);
}
