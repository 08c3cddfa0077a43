//! The episode runner's start and finish against loopback servers, on a manual clock: the start
//! waits with zero commanded and names its limit, a server that never answers is given up on, a
//! signal interrupts the wait, and finishing asks again while the server says the episode is busy.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Duration;

use common::{KinematicRobot, Never, ScriptedServer};
use nalgebra::{Isometry3, Point3};
use navheads_api as api;
use navheads_controller::client::ClientError;
use navheads_controller::clock::{Clock, ManualClock};
use navheads_controller::kinematics::Twist;
use navheads_controller::robot::{CameraFrame, Robot};
use navheads_controller::runner::{StartError, StartOptions, finish_when_free, wait_for_start};
use navheads_controller::{ClientConfig, PlannerClient, Station};

/// The kinematic robot with a camera that arrives late, counting the zeros it is commanded; its
/// waits move the manual clock to the deadline at once.
struct Counting {
    robot: KinematicRobot,
    clock: ManualClock,
    camera_from: Duration,
    zeros: usize,
}

impl Counting {
    fn new(clock: &ManualClock, camera_from: Duration) -> Self {
        Self {
            robot: KinematicRobot::at(0.0, 0.0, 0.0),
            clock: clock.clone(),
            camera_from,
            zeros: 0,
        }
    }
}

impl Robot for Counting {
    type Error = Never;
    fn odometry(&mut self) -> Result<Isometry3<f64>, Never> {
        self.robot.odometry()
    }
    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Never> {
        self.robot.lidar(points)
    }
    fn camera(&mut self) -> Result<CameraFrame, Never> {
        self.robot.camera()
    }
    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Never> {
        self.robot.apply(cmd, dt)
    }
}

impl Station for Counting {
    fn watched(&self) -> Vec<&'static str> {
        vec!["camera"]
    }
    fn stale(&self) -> Option<&'static str> {
        (self.clock.now() < self.camera_from).then_some("camera")
    }
    fn command_zero(&mut self) {
        self.zeros += 1;
    }
    fn wait_until(&mut self, deadline: Duration, _idle: bool, _stop: &AtomicBool) {
        self.clock
            .advance(deadline.saturating_sub(self.clock.now()));
    }
}

fn client(url: &str) -> PlannerClient {
    PlannerClient::new(&ClientConfig {
        base_url: url.to_string(),
        ..ClientConfig::default()
    })
    .unwrap()
}

fn error(code: api::ErrorCode) -> String {
    serde_json::to_string(&api::ErrorBody {
        error: api::ErrorDetail {
            code,
            message: "scripted".into(),
        },
    })
    .unwrap()
}

fn options(timeout_s: u64, unreachable_after: Option<Duration>) -> StartOptions {
    StartOptions {
        timeout: Duration::from_secs(timeout_s),
        timeout_setting: Some("--start-timeout-s"),
        unreachable_after,
    }
}

const PERIOD: Duration = Duration::from_millis(100);

#[test]
fn the_start_waits_for_the_server_and_the_inputs_with_zero_commanded() {
    // Not ready for the first three asks, then ready.
    let asks = Arc::new(AtomicUsize::new(0));
    let n = asks.clone();
    let server = ScriptedServer::start(Box::new(move |_| {
        if n.fetch_add(1, Ordering::SeqCst) < 3 {
            (503, error(api::ErrorCode::NotReady), Duration::ZERO)
        } else {
            (200, r#"{"status": "ready"}"#.into(), Duration::ZERO)
        }
    }));
    let clock = ManualClock::new();
    let mut station = Counting::new(&clock, Duration::from_millis(750));
    let never = AtomicBool::new(false);
    wait_for_start(
        &client(&server.url),
        &mut station,
        &clock,
        PERIOD,
        &options(10, None),
        &never,
    )
    .unwrap();
    assert_eq!(asks.load(Ordering::SeqCst), 4);
    // Three periods for the server, then the camera until 0.75 s: one zero per period.
    assert_eq!(clock.now(), Duration::from_millis(800));
    assert_eq!(station.zeros, 8);
}

#[test]
fn the_start_gives_up_at_its_limit_and_names_it() {
    let server = ScriptedServer::start(Box::new(|_| {
        (503, error(api::ErrorCode::NotReady), Duration::ZERO)
    }));
    let clock = ManualClock::new();
    let mut station = Counting::new(&clock, Duration::ZERO);
    let never = AtomicBool::new(false);
    let err = wait_for_start(
        &client(&server.url),
        &mut station,
        &clock,
        PERIOD,
        &options(1, None),
        &never,
    )
    .unwrap_err();
    assert!(matches!(err, StartError::Timeout { .. }), "{err}");
    let text = err.to_string();
    assert!(
        text.contains("was not ready within 1 s (--start-timeout-s)"),
        "{text}"
    );
    assert!(station.zeros >= 10, "{} zeros", station.zeros);

    // The camera never arrives.
    let ready = ScriptedServer::start(Box::new(|_| {
        (200, r#"{"status": "ready"}"#.into(), Duration::ZERO)
    }));
    let clock = ManualClock::new();
    let mut station = Counting::new(&clock, Duration::MAX);
    let err = wait_for_start(
        &client(&ready.url),
        &mut station,
        &clock,
        PERIOD,
        &options(1, None),
        &never,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("no camera arrived within 1 s"),
        "{err}"
    );
}

#[test]
fn a_server_that_never_answers_is_given_up_on_and_a_signal_interrupts_the_wait() {
    // A port nobody listens on.
    let closed = {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        format!("http://{}", listener.local_addr().unwrap())
    };
    let clock = ManualClock::new();
    let mut station = Counting::new(&clock, Duration::ZERO);
    let never = AtomicBool::new(false);
    let err = wait_for_start(
        &client(&closed),
        &mut station,
        &clock,
        PERIOD,
        &options(60, Some(Duration::from_secs(5))),
        &never,
    )
    .unwrap_err();
    match err {
        StartError::Unreachable { url, source } => {
            assert_eq!(url, closed);
            assert!(source.is_retryable(), "{source}");
        }
        other => panic!("{other}"),
    }
    assert!(clock.now() > Duration::from_secs(5) && clock.now() < Duration::from_secs(6));

    let stop = AtomicBool::new(true);
    let err = wait_for_start(
        &client(&closed),
        &mut station,
        &clock,
        PERIOD,
        &options(60, None),
        &stop,
    )
    .unwrap_err();
    assert!(matches!(err, StartError::Interrupted), "{err}");
}

#[test]
fn finishing_asks_again_while_the_episode_is_busy() {
    let finishes = Arc::new(AtomicUsize::new(0));
    let n = finishes.clone();
    let server = ScriptedServer::start(Box::new(move |_| {
        if n.fetch_add(1, Ordering::SeqCst) < 2 {
            (409, error(api::ErrorCode::EpisodeBusy), Duration::ZERO)
        } else {
            let done = api::FinishResponse {
                episode_id: "ep".into(),
                steps: 3,
                frames_posted: 3,
                anomalies_fired: 0,
                rollbacks: 0,
                log_path: None,
                log_error: None,
            };
            (200, serde_json::to_string(&done).unwrap(), Duration::ZERO)
        }
    }));
    let req = api::FinishRequest {
        success: true,
        spl: 0.0,
        extra: Default::default(),
    };
    let api = client(&server.url);
    let done = finish_when_free(&api, "ep", &req, Duration::from_secs(10)).unwrap();
    assert_eq!(done.steps, 3);
    assert_eq!(finishes.load(Ordering::SeqCst), 3);
    assert!(
        server
            .seen
            .lock()
            .unwrap()
            .iter()
            .all(|s| s.method == "POST" && s.path == "/v1/episodes/ep/finish")
    );

    // Past its patience the busy answer is the result.
    finishes.store(0, Ordering::SeqCst);
    let busy = finish_when_free(&api, "ep", &req, Duration::ZERO).unwrap_err();
    assert!(
        matches!(
            busy,
            ClientError::Api {
                code: api::ErrorCode::EpisodeBusy,
                ..
            }
        ),
        "{busy}"
    );
    assert_eq!(finishes.load(Ordering::SeqCst), 1);
}
