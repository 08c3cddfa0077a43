//! The episode loop end to end over loopback HTTP: actions become motion, `stop` ends the episode,
//! and `anomaly.fired` runs the rollback through to the server's rollback call.

mod common;

use std::f64::consts::PI;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::{KinematicRobot, ORIGIN, ScriptedServer, pilot, rollback_answer, step_answer};
use navheads_api::ActionKind;
use navheads_controller::motion::MotionConfig;
use navheads_controller::{
    ClientConfig, Navigator, PlannerClient, PlannerLink, RecorderConfig, Rollback, RollbackConfig,
    RollbackPhase, TickOutcome, TrajectoryRecorder, WatchdogConfig,
};

fn navigator(url: &str) -> Navigator {
    let client = PlannerClient::new(&ClientConfig {
        base_url: url.to_string(),
        ..ClientConfig::default()
    })
    .unwrap();
    Navigator::new(
        pilot(),
        PlannerLink::new(client, WatchdogConfig::default()).unwrap(),
        "ep",
        MotionConfig::default(),
        Rollback::new(RollbackConfig::default(), MotionConfig::default()).unwrap(),
        TrajectoryRecorder::new(RecorderConfig::default()).unwrap(),
    )
    .unwrap()
}

/// Ticks until `stop` (bounded by wall time, since answers come over loopback).
fn run(nav: &mut Navigator, robot: &mut KinematicRobot) -> Vec<RollbackPhase> {
    let start = Instant::now();
    let mut phases = Vec::new();
    loop {
        let outcome = nav.tick(robot).unwrap();
        phases.push(nav.rollback_phase());
        if outcome == TickOutcome::Stopped {
            return phases;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "episode did not stop"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn turn_then_stop() {
    let steps = Arc::new(AtomicUsize::new(0));
    let n = steps.clone();
    let server = ScriptedServer::start(Box::new(move |_| {
        let k = n.fetch_add(1, Ordering::SeqCst);
        let action = match k {
            0 => (ActionKind::TurnLeft, None, Some(30.0)),
            _ => (ActionKind::Stop, None, None),
        };
        (
            200,
            step_answer(k as u64, Some(action), false, ORIGIN),
            Duration::ZERO,
        )
    }));
    let mut nav = navigator(&server.url);
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    run(&mut nav, &mut robot);
    assert!((robot.yaw - PI / 6.0).abs() < 0.05, "yaw {}", robot.yaw);
    assert!(
        robot.x.abs() < 1e-12 && robot.y.abs() < 1e-12,
        "turned in place"
    );
    assert_eq!(nav.stats().actions, 2);
    assert_eq!(steps.load(Ordering::SeqCst), 2);
    assert_eq!(robot.commands.last().unwrap().omega, 0.0);
}

#[test]
fn anomaly_rolls_back_to_the_checkpoint_then_resumes() {
    let steps = Arc::new(AtomicUsize::new(0));
    let n = steps.clone();
    let server = ScriptedServer::start(Box::new(move |seen| {
        if seen.path.ends_with("/rollback") {
            return (200, rollback_answer(ORIGIN), Duration::ZERO);
        }
        let k = n.fetch_add(1, Ordering::SeqCst);
        match k {
            // A normal turn of 45°, then the alarm fires with the checkpoint at the start pose.
            0 => (
                200,
                step_answer(
                    0,
                    Some((ActionKind::TurnLeft, None, Some(45.0))),
                    false,
                    ORIGIN,
                ),
                Duration::ZERO,
            ),
            1 => (
                200,
                step_answer(
                    1,
                    Some((ActionKind::Forward, Some(0.75), None)),
                    true,
                    ORIGIN,
                ),
                Duration::ZERO,
            ),
            _ => (
                200,
                step_answer(2, Some((ActionKind::Stop, None, None)), false, ORIGIN),
                Duration::ZERO,
            ),
        }
    }));
    let mut nav = navigator(&server.url);
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    let phases = run(&mut nav, &mut robot);
    // The fired step's forward action was never executed; the robot turned back to 0 rad.
    assert!(robot.x.abs() < 1e-12 && robot.y.abs() < 1e-12);
    assert!(robot.yaw.abs() < 0.05, "yaw {}", robot.yaw);
    assert_eq!(nav.stats().rollbacks, 1);
    assert_eq!(nav.stats().actions, 2);
    assert!(phases.contains(&RollbackPhase::Aligning));
    assert!(phases.contains(&RollbackPhase::Restoring));
    assert_eq!(*phases.last().unwrap(), RollbackPhase::Navigating);
    let seen = server.seen.lock().unwrap();
    let paths: Vec<&str> = seen.iter().map(|s| s.path.as_str()).collect();
    assert_eq!(
        paths,
        vec![
            "/v1/episodes/ep/steps",
            "/v1/episodes/ep/steps",
            "/v1/episodes/ep/rollback",
            "/v1/episodes/ep/steps"
        ]
    );
    // Each step carried a PNG frame and the pose it was taken at.
    let body: serde_json::Value = serde_json::from_str(&seen[1].body).unwrap();
    assert!((body["pose"]["yaw"].as_f64().unwrap() - PI / 4.0).abs() < 0.05);
    assert!(!body["image"].as_str().unwrap().is_empty());
}
