//! The planner link against loopback servers that never answer, answer late, or refuse. Its
//! timeouts and backoff run on a manual clock, so every timing below is exact: the tests wait
//! for answers over loopback, never for time to pass.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use common::{
    KinematicRobot, ORIGIN, ScriptedServer, SilentServer, pilot, pilot_with, step_answer,
};
use navheads_api::ActionKind;
use navheads_controller::clock::{Clock, ManualClock};
use navheads_controller::geometry::pose2;
use navheads_controller::kinematics::Twist;
use navheads_controller::motion::MotionConfig;
use navheads_controller::robot::Robot;
use navheads_controller::watchdog::{CallKind, LinkEvent};
use navheads_controller::{
    ClientConfig, Navigator, PilotConfig, PlannerClient, PlannerLink, RecorderConfig, Rollback,
    RollbackConfig, SmootherConfig, TrajectoryRecorder, WatchdogConfig,
};

/// A link on `clock` whose answer timeout and client request timeout are `timeout_s`, with a
/// backoff of 1 s, 3 s, 9 s, …
fn link(url: &str, timeout_s: f64, clock: &ManualClock) -> PlannerLink {
    let client = PlannerClient::new(&ClientConfig {
        base_url: url.to_string(),
        request_timeout_s: timeout_s,
        ..ClientConfig::default()
    })
    .unwrap();
    PlannerLink::with_clock(
        client,
        WatchdogConfig {
            answer_timeout_s: timeout_s,
            backoff_initial_s: 1.0,
            backoff_factor: 3.0,
            backoff_max_s: 60.0,
            ..WatchdogConfig::default()
        },
        Arc::new(clock.clone()),
    )
    .unwrap()
}

/// Polls until something other than Waiting arrives over loopback (bounded in wall time; the
/// link's clock does not move, so no timeout can fire meanwhile).
fn wait(link: &mut PlannerLink, at: &navheads_controller::geometry::Pose2) -> LinkEvent {
    let start = Instant::now();
    loop {
        match link.poll(at) {
            LinkEvent::Waiting => {}
            other => return other,
        }
        assert!(start.elapsed() < Duration::from_secs(10), "no event");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn silent_server_holds_zero_and_retries_with_growing_backoff() {
    // A server that accepts and never answers; the client gives up on its own after 30 s of
    // wall time, far beyond this test, so every retry below is the watchdog's.
    let server = SilentServer::start();
    let clock = ManualClock::new();
    let mut robot = KinematicRobot::at(1.0, 2.0, 0.3);
    let mut nav = Navigator::new(
        pilot(),
        link(&server.url, 30.0, &clock),
        "ep",
        MotionConfig::default(),
        Rollback::new(RollbackConfig::default(), MotionConfig::default()).unwrap(),
        TrajectoryRecorder::new(RecorderConfig::default()).unwrap(),
    )
    .unwrap();
    let tick = Duration::from_millis(500);
    let mut sends = Vec::new();
    while sends.len() < 4 {
        nav.tick(&mut robot).unwrap();
        if nav.link_stats().sent as usize > sends.len() {
            sends.push(clock.now().as_secs_f64());
        }
        clock.advance(tick);
        assert!(clock.now() < Duration::from_secs(300), "no retries");
    }
    // Every command the robot got was zero; it never moved.
    assert!(!robot.commands.is_empty());
    assert!(robot.commands.iter().all(|c| *c == Twist::ZERO));
    assert_eq!((robot.x, robot.y, robot.yaw), (1.0, 2.0, 0.3));
    assert_eq!(nav.stats().actions, 0);
    assert_eq!(nav.stats().held_ticks, nav.stats().ticks);
    let stats = nav.link_stats();
    assert_eq!((stats.sent, stats.timeouts), (4, 3), "{stats:?}");
    // Gaps between attempts: the 30 s answer timeout (to the next tick) plus a backoff of 1, 3 and
    // 9 s, exactly.
    let gaps: Vec<f64> = sends.windows(2).map(|w| w[1] - w[0]).collect();
    assert!((30.0..=31.5).contains(&(gaps[0] - 1.0)), "{gaps:?}");
    assert_eq!(gaps[1] - gaps[0], 2.0, "{gaps:?}");
    assert_eq!(gaps[2] - gaps[1], 6.0, "{gaps:?}");
    assert_eq!(
        server.accepts.lock().unwrap().len(),
        1,
        "one call, still blocked"
    );
}

#[test]
fn a_moving_robot_ramps_down_while_the_answer_is_late() {
    // Held through the smoother, not cut: with a 1 rad/s² decel limit a 0.5 rad/s turn winds
    // down over five ticks while the answer is outstanding.
    let server = SilentServer::start();
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    let mut p = pilot_with(PilotConfig {
        smoother: SmootherConfig {
            max_angular_decel: 1.0,
            ..SmootherConfig::default()
        },
        ..PilotConfig::default()
    });
    for _ in 0..10 {
        p.sense(&mut robot).unwrap();
        p.drive(
            &mut robot,
            navheads_controller::motion::Directive::Rotate(0.5),
        )
        .unwrap();
    }
    let clock = ManualClock::new();
    let mut link = link(&server.url, 30.0, &clock);
    let pose = p.sense(&mut robot).unwrap();
    let frame = robot.camera().unwrap();
    let odom = robot.odometry().unwrap();
    assert!(link.request_step("ep", &frame, &odom).unwrap());
    assert!(matches!(link.poll(&pose), LinkEvent::Waiting));
    let held: Vec<f64> = (0..6)
        .map(|_| {
            p.drive(&mut robot, navheads_controller::motion::Directive::Hold)
                .unwrap()
                .omega
        })
        .collect();
    for (got, want) in held.iter().zip([0.4, 0.3, 0.2, 0.1, 0.0, 0.0]) {
        assert!((got - want).abs() < 1e-9, "{held:?}");
    }
    // Just inside the answer timeout nothing happens; just past it the call is retried.
    clock.advance(Duration::from_secs(30));
    assert!(matches!(link.poll(&pose), LinkEvent::Waiting));
    clock.advance(Duration::from_millis(1));
    assert!(matches!(
        link.poll(&pose),
        LinkEvent::Retry {
            kind: CallKind::Step,
            ..
        }
    ));
    assert_eq!(link.stats().timeouts, 1);
}

#[test]
fn stale_answer_for_a_pose_the_robot_left_is_dropped() {
    let server = ScriptedServer::start(Box::new(|_| {
        (
            200,
            step_answer(
                0,
                Some((ActionKind::Forward, Some(0.5), None)),
                false,
                ORIGIN,
            ),
            Duration::from_millis(50),
        )
    }));
    let clock = ManualClock::new();
    let mut link = link(&server.url, 5.0, &clock);
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    let frame = robot.camera().unwrap();
    let odom = robot.odometry().unwrap();
    assert!(link.request_step("ep", &frame, &odom).unwrap());
    // Pushed 0.5 m while waiting: the answer was planned for another place.
    let event = wait(&mut link, &pose2(0.5, 0.0, 0.0));
    assert!(matches!(event, LinkEvent::Idle), "{event:?}");
    assert_eq!(link.stats().stale, 1);
    // Asked again from where it stands, the answer is used.
    assert!(link.ready());
    assert!(link.request_step("ep", &frame, &odom).unwrap());
    assert!(matches!(
        wait(&mut link, &pose2(0.02, 0.0, 0.01)),
        LinkEvent::Step(_)
    ));
    assert_eq!(server.seen.lock().unwrap()[0].path, "/v1/episodes/ep/steps");
}

#[test]
fn busy_server_is_retried_and_a_bad_request_is_not() {
    let server = ScriptedServer::start(Box::new(|seen| {
        let body = |code: &str| format!(r#"{{"error": {{"code": "{code}", "message": "x"}}}}"#);
        match seen.path.as_str() {
            "/v1/episodes/busy/steps" => (503, body("not_ready"), Duration::ZERO),
            _ => (404, body("episode_not_found"), Duration::ZERO),
        }
    }));
    let clock = ManualClock::new();
    let mut link = link(&server.url, 5.0, &clock);
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    let frame = robot.camera().unwrap();
    let odom = robot.odometry().unwrap();
    let here = pose2(0.0, 0.0, 0.0);
    link.request_step("busy", &frame, &odom).unwrap();
    assert!(matches!(
        wait(&mut link, &here),
        LinkEvent::Retry {
            kind: CallKind::Step,
            ..
        }
    ));
    // Backing off for 1 s: no new request may go out before it has passed.
    clock.advance(Duration::from_millis(999));
    assert!(!link.ready());
    assert!(!link.request_step("busy", &frame, &odom).unwrap());
    clock.advance(Duration::from_millis(1));
    assert!(link.request_step("gone", &frame, &odom).unwrap());
    match wait(&mut link, &here) {
        LinkEvent::Failed { error, .. } => {
            assert!(!error.is_retryable());
            assert!(error.to_string().contains("episode_not_found"), "{error}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn answer_timeout_must_cover_the_request_timeout() {
    let client = PlannerClient::new(&ClientConfig::default()).unwrap();
    let err = PlannerLink::new(
        client,
        WatchdogConfig {
            answer_timeout_s: 1.0,
            ..WatchdogConfig::default()
        },
    )
    .err()
    .unwrap();
    assert_eq!(err.parameter, "answer_timeout_s");
}

#[test]
fn a_step_keeps_its_seq_until_an_answer_arrives() {
    // The first try dies at a gateway (502, HTML body as HAProxy sends it), the second is
    // answered, the third is answered but dropped as stale: seq 0, 0, 1, then 2 for the next.
    let tries = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counter = Arc::clone(&tries);
    let server = ScriptedServer::start(Box::new(move |_| {
        match counter.fetch_add(1, std::sync::atomic::Ordering::SeqCst) {
            0 => (502, "<html>502 Bad Gateway</html>".into(), Duration::ZERO),
            n => (
                200,
                step_answer(
                    n as u64 - 1,
                    Some((ActionKind::Forward, Some(0.25), None)),
                    false,
                    ORIGIN,
                ),
                Duration::ZERO,
            ),
        }
    }));
    let clock = ManualClock::new();
    let mut link = link(&server.url, 5.0, &clock);
    let mut robot = KinematicRobot::at(0.0, 0.0, 0.0);
    let frame = robot.camera().unwrap();
    let odom = robot.odometry().unwrap();
    let here = pose2(0.0, 0.0, 0.0);
    link.request_step("ep", &frame, &odom).unwrap();
    match wait(&mut link, &here) {
        LinkEvent::Retry { error, .. } => assert!(error.contains("502"), "{error}"),
        other => panic!("a gateway error is retried: {other:?}"),
    }
    clock.advance(Duration::from_secs(1));
    link.request_step("ep", &frame, &odom).unwrap();
    assert!(matches!(wait(&mut link, &here), LinkEvent::Step(_)));
    link.request_step("ep", &frame, &odom).unwrap();
    assert!(matches!(
        wait(&mut link, &pose2(0.5, 0.0, 0.0)),
        LinkEvent::Idle
    ));
    link.request_step("ep", &frame, &odom).unwrap();
    assert!(matches!(wait(&mut link, &here), LinkEvent::Step(_)));
    // A new episode counts from 0 again.
    link.request_step("other", &frame, &odom).unwrap();
    assert!(matches!(wait(&mut link, &here), LinkEvent::Step(_)));
    let seqs: Vec<Option<u64>> = server
        .seen
        .lock()
        .unwrap()
        .iter()
        .map(|s| serde_json::from_str::<serde_json::Value>(&s.body).unwrap()["seq"].as_u64())
        .collect();
    assert_eq!(seqs, [Some(0), Some(0), Some(1), Some(2), Some(0)]);
}
