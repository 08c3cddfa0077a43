//! One episode end to end: the simulator's camera frames go to the server over HTTP, the tiny
//! model answers, the navigator drives the simulated robot through the pilot, and the episode ends
//! on the model's `stop`.

use navheads_controller::client::episode_request;
use navheads_controller::geometry::{wrap_angle, yaw};
use navheads_controller::{TickOutcome, Twist};
use navheads_heads::log::{ReadOptions, read_logs};
use navheads_server::api::{ActionKind, FinishRequest, TraceEvent};
use navheads_tests::Drive;
use navheads_tests::server::{any_port, client, loopback_config, serve, stopping_model};
use navheads_tests::world::{sim_robot, world};

#[test]
fn an_episode_runs_to_stop() {
    let model_dir = tempfile::tempdir().unwrap();
    let logs = tempfile::tempdir().unwrap();
    let model = stopping_model(model_dir.path()).unwrap();
    let srv = serve(loopback_config(any_port(), model, Some(logs.path()))).unwrap();
    let api = client(&srv.url()).unwrap();
    let (terrain, start) = world().unwrap();
    let mut drive = Drive::open(
        &srv.url(),
        &episode_request("Walk forward along the clear way and stop.", None),
        sim_robot(terrain, start).unwrap(),
    )
    .unwrap();
    let id = drive.episode_id().to_string();
    let last = drive
        .run_until("the episode's stop", |s| s.outcome == TickOutcome::Stopped)
        .unwrap();

    // The stopping model answers `forward 25 cm` until it says `stop`; every answer was executed.
    let view = api.episode(&id).unwrap();
    let steps: Vec<_> = view
        .trace
        .iter()
        .filter_map(|e| match e {
            TraceEvent::Step { pose, action, .. } => Some((*pose, action.kind)),
            _ => None,
        })
        .collect();
    let n = steps.len();
    assert!(n >= 2, "{steps:?}");
    assert_eq!(steps[n - 1].1, ActionKind::Stop);
    assert!(
        steps[..n - 1].iter().all(|s| s.1 == ActionKind::Forward),
        "{steps:?}"
    );
    assert_eq!(last.stats.actions, n as u64, "{:?}", last.stats);
    assert_eq!(last.stats.rollbacks, 0);
    // The server saw one frame per step, each with the pose it was taken at.
    assert_eq!((view.next_step, view.frames), (n as u64, n));
    assert!((steps[0].0.x - start.translation.x).abs() < 1e-9);
    assert!((steps[n - 1].0.x - last.pose.translation.x).abs() < 1e-9);

    // Each forward subgoal is 0.25 m ahead and reached within its 0.15 m arrival tolerance,
    // straight along the clear heading, without touching anything.
    let forwards = (n - 1) as f64;
    let travelled = (last.pose.translation.vector - start.translation.vector).norm();
    assert!(
        travelled >= 0.10 * forwards - 1e-9 && travelled <= 0.25 * forwards + 1e-9,
        "travelled {travelled} m in {forwards} forwards"
    );
    let turned = wrap_angle(yaw(&last.pose) - yaw(&start));
    assert!(turned.abs() < 0.05, "turned {turned} rad driving straight");
    assert!(!drive.sim().collided());
    assert_eq!(last.cmd, Twist::ZERO);

    let finished = api
        .finish(
            &id,
            &FinishRequest {
                success: true,
                spl: 1.0,
                extra: Default::default(),
            },
        )
        .unwrap();
    assert_eq!(finished.steps, n as u64);
    let episodes: Vec<_> = read_logs(&[logs.path().to_path_buf()], None, ReadOptions::default())
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(episodes.len(), 1);
    assert_eq!(episodes[0].steps.len(), n);
    assert_eq!(episodes[0].spl, Some(1.0));
}
