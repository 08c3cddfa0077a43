//! The drive of `navheads-robot drive --ros2` in process: the same episode runner and the same
//! options from the same config file (`ros2::drive::plan` on `DriveConfig::default()`), with the
//! simulated robot in place of the ROS 2 topics and a manual clock moved at the control rate. What
//! the DDS peer (`scripts/ros2-peer.sh`) checks from outside is checked here from inside: a late
//! input keeps the start waiting with zero commanded, a stale input holds zero until it is back, a
//! server that stops answering holds zero, the model's `stop` ends the episode with zero commanded
//! last, and a drive that ends while a step is in flight still finishes its episode on the server.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3};
use navheads_api::EpisodeStatus;
use navheads_controller::client::episode_request;
use navheads_controller::clock::{Clock, ManualClock};
use navheads_controller::geometry::Pose2;
use navheads_controller::heartbeat::HeartbeatConfig;
use navheads_controller::recording::RecordingRobot;
use navheads_controller::robot::{CameraFrame, Robot};
use navheads_controller::ros2::DriveConfig;
use navheads_controller::ros2::drive::{DriveOptions, plan};
use navheads_controller::runner::{self, FINAL_ZEROS, Hold, RunOptions, Status, Tick};
use navheads_controller::{
    ClientConfig, End, Navigator, NavigatorConfig, NetworkWeights, PURSUIT_GAIN, PolicyConfig,
    Runner, Station, Twist,
};
use navheads_server::ModelChoice;
use navheads_sim::SimRobot;
use navheads_tests::server::{
    WALL_LIMIT, any_port, client, loopback_config, serve, stopping_model,
};
use navheads_tests::world::{sim_robot, world};

const INSTRUCTION: &str = "Walk forward along the clear way and stop.";
/// How long the camera is withheld once the robot moves (s), as the peer withholds each input.
const OUTAGE: Duration = Duration::from_millis(1200);

/// What the robot was told, in order.
#[derive(Debug, Clone)]
enum Event {
    /// A zero command outside a tick (the start, the end).
    Zero,
    Tick {
        tick: Tick,
        pose: Pose2,
        status: serde_json::Value,
    },
}

/// When the camera is withheld.
enum Outage {
    /// Never.
    None,
    /// From the first tick that drives at 0.15 m/s or more, for [`OUTAGE`].
    OnceMoving,
}

/// The simulated robot where the ROS 2 topics would be: the camera arrives late and can be
/// withheld, the waits keep the control rate on the wall clock (so the server's pulse, asked every
/// 0.1 s of wall time, is measured against a clock that keeps pace) while moving the manual clock
/// to each deadline, and every zero, tick and status is recorded.
struct Bench {
    sim: SimRobot,
    clock: ManualClock,
    woke: Instant,
    camera_from: Duration,
    outage: Outage,
    withheld: Option<(Duration, Duration)>,
    /// Set once a step request is in flight, if given.
    stop_when_asking: Option<Arc<AtomicBool>>,
    events: Vec<Event>,
}

impl Bench {
    fn new(sim: SimRobot, clock: &ManualClock) -> Self {
        Self {
            sim,
            clock: clock.clone(),
            woke: Instant::now(),
            camera_from: Duration::ZERO,
            outage: Outage::None,
            withheld: None,
            stop_when_asking: None,
            events: Vec::new(),
        }
    }

    fn ticks(&self) -> impl Iterator<Item = (&Tick, &Pose2, &serde_json::Value)> {
        self.events.iter().filter_map(|e| match e {
            Event::Tick { tick, pose, status } => Some((tick, pose, status)),
            Event::Zero => None,
        })
    }
}

impl Robot for Bench {
    type Error = std::convert::Infallible;
    fn odometry(&mut self) -> Result<Isometry3<f64>, Self::Error> {
        self.sim.odometry()
    }
    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Self::Error> {
        self.sim.lidar(points)
    }
    fn camera(&mut self) -> Result<CameraFrame, Self::Error> {
        self.sim.camera()
    }
    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Self::Error> {
        self.sim.apply(cmd, dt)
    }
}

impl Station for Bench {
    fn watched(&self) -> Vec<&'static str> {
        vec!["odometry", "points", "camera"]
    }

    fn stale(&self) -> Option<&'static str> {
        let now = self.clock.now();
        let withheld = self
            .withheld
            .is_some_and(|(from, to)| (from..to).contains(&now));
        (now < self.camera_from || withheld).then_some("camera")
    }

    fn command_zero(&mut self) {
        self.events.push(Event::Zero);
    }

    fn wait_until(&mut self, deadline: Duration, _idle: bool, stop: &AtomicBool) {
        let period = deadline.saturating_sub(self.clock.now());
        if !stop.load(Ordering::Relaxed) {
            thread::sleep(period.saturating_sub(self.woke.elapsed()));
        }
        self.clock.advance(period);
        self.woke = Instant::now();
    }

    fn publish(&mut self, tick: &Tick, nav: &Navigator) {
        let pose = self.sim.pose();
        let status = serde_json::to_value(Status::new(tick, nav, Some(pose))).unwrap();
        self.events.push(Event::Tick {
            tick: *tick,
            pose,
            status,
        });
        if matches!(self.outage, Outage::OnceMoving)
            && self.withheld.is_none()
            && tick.cmd.v >= 0.15
        {
            let now = self.clock.now();
            self.withheld = Some((now, now + OUTAGE));
        }
        if let Some(stop) = &self.stop_when_asking
            && nav.link_stats().sent >= 1
            && nav.stats().actions == 0
        {
            stop.store(true, Ordering::Relaxed);
        }
    }
}

/// The config file's defaults, with the simulation's policy config for the pursuit actor.
fn config() -> DriveConfig {
    DriveConfig {
        policy: PolicyConfig::simulation(),
        ..DriveConfig::default()
    }
}

fn options(url: &str) -> DriveOptions {
    DriveOptions {
        client: ClientConfig {
            base_url: url.to_string(),
            ..ClientConfig::default()
        },
        instruction: INSTRUCTION.to_string(),
        start_timeout_s: 60.0,
        max_duration_s: None,
        record: None,
    }
}

#[test]
fn a_late_then_stale_camera_holds_zero_and_stop_ends_with_zeros() {
    let model_dir = tempfile::tempdir().unwrap();
    let model = stopping_model(model_dir.path()).unwrap();
    let srv = serve(loopback_config(any_port(), model, None)).unwrap();
    let (terrain, start) = world().unwrap();
    let clock = ManualClock::new();
    let mut bench = Bench::new(sim_robot(terrain, start).unwrap(), &clock);
    bench.camera_from = Duration::from_millis(500);
    bench.outage = Outage::OnceMoving;
    let cfg = config();
    let summary = runner::drive(
        &mut bench,
        &client(&srv.url()).unwrap(),
        &plan(&cfg, &options(&srv.url())).unwrap(),
        &NetworkWeights::pursuit(PURSUIT_GAIN),
        &cfg.navigator(),
        Arc::new(clock.clone()),
        &AtomicBool::new(false),
    )
    .unwrap();

    // The start waited for the camera, commanding zero once per control period.
    let before_first_tick = bench
        .events
        .iter()
        .take_while(|e| matches!(e, Event::Zero))
        .count();
    assert!(before_first_tick >= 5, "{before_first_tick} zeros");

    // Every tick of the outage held zero and the robot did not move.
    let held: Vec<(&Tick, &Pose2, &serde_json::Value)> = bench
        .ticks()
        .filter(|(t, ..)| t.hold == Some(Hold::Stale("camera")))
        .collect();
    assert!(held.len() >= 11, "{} held ticks", held.len());
    assert_eq!(summary.held.stale("camera"), held.len() as u64);
    for (tick, pose, status) in &held {
        assert_eq!(tick.cmd, Twist::ZERO);
        assert!(tick.idle);
        assert!((pose.translation.vector - held[0].1.translation.vector).norm() < 1e-12);
        assert_eq!(status["hold"], "camera stale");
        assert_eq!(status["cmd"]["v"], 0.0);
    }
    let (first, ..) = held[0];
    let (last, ..) = held[held.len() - 1];
    let outage_s = (last.at - first.at).as_secs_f64();
    assert!((1.0..=1.3).contains(&outage_s), "held {outage_s} s");
    // Then the episode went on, drove again and ended on the model's stop.
    assert!(
        bench
            .ticks()
            .any(|(t, ..)| t.number > last.number && t.cmd.v > 0.1),
        "never drove again after the outage"
    );
    assert_eq!(summary.end, End::Stopped);
    assert!(summary.actions >= 2, "{summary:?}");
    assert_eq!(summary.ticks, bench.ticks().count() as u64);

    // Zero last: after the final tick (itself at rest), one zero and the final ones.
    let (final_tick, ..) = bench.ticks().last().unwrap();
    assert_eq!(final_tick.cmd, Twist::ZERO);
    let after = bench
        .events
        .iter()
        .rev()
        .take_while(|e| matches!(e, Event::Zero))
        .count();
    assert_eq!(after, 1 + FINAL_ZEROS);

    // The episode is closed on the server, with the way it ended.
    let view = client(&srv.url())
        .unwrap()
        .episode(&summary.episode_id)
        .unwrap();
    assert_eq!(view.status, EpisodeStatus::Finished);
    srv.shutdown().unwrap();
}

#[test]
fn a_drive_that_ends_while_a_step_is_in_flight_still_finishes_its_episode() {
    let srv = serve(loopback_config(any_port(), ModelChoice::EmbeddedTiny, None)).unwrap();
    let (terrain, start) = world().unwrap();
    let clock = ManualClock::new();
    let mut bench = Bench::new(sim_robot(terrain, start).unwrap(), &clock);
    let stop = Arc::new(AtomicBool::new(false));
    bench.stop_when_asking = Some(stop.clone());
    let cfg = config();
    let summary = runner::drive(
        &mut bench,
        &client(&srv.url()).unwrap(),
        &plan(&cfg, &options(&srv.url())).unwrap(),
        &NetworkWeights::pursuit(PURSUIT_GAIN),
        &cfg.navigator(),
        Arc::new(clock.clone()),
        &stop,
    )
    .unwrap();
    assert_eq!(summary.end, End::Signal);
    assert_eq!(summary.actions, 0);
    let after = bench
        .events
        .iter()
        .rev()
        .take_while(|e| matches!(e, Event::Zero))
        .count();
    assert_eq!(after, 1 + FINAL_ZEROS);
    // The step asked for just before the signal is still running when the finish comes (it takes
    // over 100 ms, the way out well under one): the server refuses the finish as busy, the runner
    // asks again, and the episode closes after the step. Should the finish ever overtake the step
    // on its way to the server, the episode closes first and the step is refused.
    let metrics = ureq::get(&format!("{}/metrics", srv.url()))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    let finishes = |status: &str| {
        let key = format!(
            "navheads_http_requests_total{{method=\"POST\",route=\"/v1/episodes/{{id}}/finish\",status=\"{status}\"}} "
        );
        metrics
            .lines()
            .find_map(|l| l.strip_prefix(&key))
            .map_or(0, |n| n.trim().parse::<u64>().unwrap())
    };
    let view = client(&srv.url())
        .unwrap()
        .episode(&summary.episode_id)
        .unwrap();
    assert_eq!(view.status, EpisodeStatus::Finished);
    assert_eq!(finishes("200"), 1, "{metrics}");
    let busy = finishes("409");
    assert!(
        (busy >= 1 && view.next_step == 1) || (busy == 0 && view.next_step == 0),
        "{busy} busy answers, next step {}",
        view.next_step
    );
    srv.shutdown().unwrap();
}

#[test]
fn a_server_that_stops_answering_holds_the_robot_at_zero() {
    let model_dir = tempfile::tempdir().unwrap();
    let model = stopping_model(model_dir.path()).unwrap();
    let srv = serve(loopback_config(any_port(), model, None)).unwrap();
    let (terrain, start) = world().unwrap();
    let clock = ManualClock::new();
    let cfg = config();
    let heartbeat = plan(&cfg, &options(&srv.url()))
        .unwrap()
        .run
        .heartbeat
        .unwrap();
    assert_eq!(
        heartbeat,
        HeartbeatConfig {
            period: Duration::from_millis(100),
            timeout: Duration::from_millis(300),
        }
    );
    let mut runner = Runner::open(
        client(&srv.url()).unwrap(),
        &episode_request(INSTRUCTION, None),
        &NetworkWeights::pursuit(PURSUIT_GAIN),
        &NavigatorConfig::simulation(),
        Arc::new(clock.clone()),
        RunOptions {
            heartbeat: Some(heartbeat),
            ..RunOptions::default()
        },
    )
    .unwrap();
    let mut robot =
        RecordingRobot::unrecorded(Bench::new(sim_robot(terrain, start).unwrap(), &clock));
    let never = AtomicBool::new(false);
    let started = Instant::now();
    let mut tick_until =
        |robot: &mut RecordingRobot<Bench>, what: &str, done: &dyn Fn(&Tick) -> bool| loop {
            let tick = runner.tick(robot).unwrap();
            runner.wait_next_tick(robot, &tick, &never);
            if done(&tick) {
                return tick;
            }
            assert!(started.elapsed() < WALL_LIMIT, "{what} did not happen");
        };
    tick_until(&mut robot, "driving the first action", &|t| t.cmd.v >= 0.15);
    srv.shutdown().unwrap();
    let lost = tick_until(&mut robot, "a server hold", &|t| {
        t.hold == Some(Hold::Server)
    });
    // From the first server hold on, every tick holds zero and the robot stays where it is.
    let at = robot.inner().sim.pose();
    for _ in 0..10 {
        let tick = tick_until(&mut robot, "a tick", &|_| true);
        assert_eq!(tick.hold, Some(Hold::Server));
        assert_eq!(tick.cmd, Twist::ZERO);
    }
    assert!((robot.inner().sim.pose().translation.vector - at.translation.vector).norm() < 1e-12);
    let (_, _, status) = robot.inner().ticks().last().unwrap();
    assert_eq!(status["hold"], "server unreachable");
    assert!(runner.held().server >= 11, "{:?}", runner.held());
    assert_eq!(lost.cmd, Twist::ZERO);
}
