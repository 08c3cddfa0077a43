//! What holds a real robot at zero: an input that went stale (odometry, the point cloud or scan,
//! the camera), a server that stopped answering its health check, or a shutdown request. The
//! limits are short (0.2–0.3 s) so that, with one control period on top, the robot is commanded
//! zero within 0.5 s of the fault, the same bound as `diff_drive_controller`'s `cmd_vel_timeout`
//! (`docs/conventions.md`, "Sources").

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use navheads_api::routes;

use crate::clock::Clock;

/// An input the robot cannot drive without.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sensor {
    Odometry,
    /// The point cloud or the laser scan, whichever feeds the costmap.
    Points,
    Camera,
}

impl Sensor {
    const ALL: [Sensor; 3] = [Sensor::Odometry, Sensor::Points, Sensor::Camera];

    fn index(self) -> usize {
        self as usize
    }

    /// Its name in the status topic.
    pub fn as_str(self) -> &'static str {
        match self {
            Sensor::Odometry => "odometry",
            Sensor::Points => "points",
            Sensor::Camera => "camera",
        }
    }
}

/// Why the robot is held at zero this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hold {
    /// This input has not arrived within its limit (or never arrived).
    Stale(Sensor),
    /// The server's health check has not answered within its limit.
    Server,
}

impl Hold {
    /// Its name in the status topic and the log.
    pub fn as_str(self) -> &'static str {
        match self {
            Hold::Stale(Sensor::Odometry) => "odometry stale",
            Hold::Stale(Sensor::Points) => "points stale",
            Hold::Stale(Sensor::Camera) => "camera stale",
            Hold::Server => "server unreachable",
        }
    }
}

/// When each input last arrived, against its limit.
#[derive(Debug, Clone)]
pub struct Freshness {
    limits: [Duration; 3],
    last: [Option<Duration>; 3],
}

impl Freshness {
    /// Limits for odometry, points and camera; nothing has arrived yet.
    pub fn new(odometry: Duration, points: Duration, camera: Duration) -> Self {
        Self {
            limits: [odometry, points, camera],
            last: [None; 3],
        }
    }

    /// `sensor` delivered a usable message at `at`.
    pub fn saw(&mut self, sensor: Sensor, at: Duration) {
        self.last[sensor.index()] = Some(at);
    }

    /// The first input that is stale at `now` (one that never arrived is stale).
    pub fn stale(&self, now: Duration) -> Option<Sensor> {
        Sensor::ALL.into_iter().find(|s| {
            self.last[s.index()].is_none_or(|t| now.saturating_sub(t) > self.limits[s.index()])
        })
    }

    /// Seconds since `sensor` last arrived, if it has.
    pub fn age_s(&self, sensor: Sensor, now: Duration) -> Option<f64> {
        self.last[sensor.index()].map(|t| now.saturating_sub(t).as_secs_f64())
    }
}

/// `GET /healthz` every period on its own thread; the control loop only reads when it last
/// succeeded. The planner link cannot tell a dead server from a slow step (a step takes seconds),
/// so this is what notices that the server is gone while the robot is executing an action.
pub struct Heartbeat {
    last_ok_ns: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    timeout: Duration,
    clock: Arc<dyn Clock>,
}

/// `last_ok_ns` before the first answer.
const NEVER: u64 = u64::MAX;

impl Heartbeat {
    /// Starts asking `base_url` (no trailing slash needed) every `period`; a request that takes
    /// longer than `timeout` counts as no answer, and `timeout` without one means the server is
    /// gone.
    pub fn start(
        base_url: &str,
        period: Duration,
        timeout: Duration,
        clock: Arc<dyn Clock>,
    ) -> std::io::Result<Self> {
        let url = format!("{}{}", base_url.trim_end_matches('/'), routes::HEALTHZ);
        let agent = ureq::AgentBuilder::new()
            .timeout(timeout)
            .timeout_connect(timeout)
            .build();
        let last_ok_ns = Arc::new(AtomicU64::new(NEVER));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (last_ok_ns, stop, clock) = (last_ok_ns.clone(), stop.clone(), clock.clone());
            thread::Builder::new()
                .name("heartbeat".into())
                .spawn(move || {
                    while !stop.load(Ordering::Relaxed) {
                        let asked = clock.now();
                        if agent.get(&url).call().is_ok() {
                            // The time it was asked, not answered: an answer proves the server
                            // was alive when the request went out.
                            last_ok_ns.store(nanos(asked), Ordering::Relaxed);
                        }
                        let spent = clock.now().saturating_sub(asked);
                        thread::sleep(period.saturating_sub(spent));
                    }
                })?
        };
        Ok(Self {
            last_ok_ns,
            stop,
            thread: Some(thread),
            timeout,
            clock,
        })
    }

    /// True while the last answer is at most the timeout old.
    pub fn alive(&self) -> bool {
        match self.last_ok_ns.load(Ordering::Relaxed) {
            NEVER => false,
            ns => self.clock.now().saturating_sub(Duration::from_nanos(ns)) <= self.timeout,
        }
    }
}

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(NEVER - 1)
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            // Returns within one request timeout plus one period.
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::{ManualClock, MonotonicClock};
    use std::io::{Read, Write};
    use std::net::TcpListener;
    use std::time::Instant;

    #[test]
    fn an_input_is_stale_past_its_limit_or_before_it_arrives() {
        let ms = Duration::from_millis;
        let mut f = Freshness::new(ms(200), ms(300), ms(300));
        assert_eq!(f.stale(ms(0)), Some(Sensor::Odometry));
        f.saw(Sensor::Odometry, ms(0));
        f.saw(Sensor::Points, ms(0));
        assert_eq!(f.stale(ms(10)), Some(Sensor::Camera));
        f.saw(Sensor::Camera, ms(10));
        assert_eq!(
            f.stale(ms(200)),
            None,
            "exactly at the limit is still fresh"
        );
        assert_eq!(f.stale(ms(201)), Some(Sensor::Odometry));
        f.saw(Sensor::Odometry, ms(201));
        assert_eq!(f.stale(ms(301)), Some(Sensor::Points));
        assert_eq!(f.age_s(Sensor::Camera, ms(310)), Some(0.3));
    }

    /// Answers `/healthz` with 200 until `answers` requests have been served, then stops
    /// accepting: from then on the heartbeat gets no answer.
    fn server(answers: usize) -> String {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        thread::spawn(move || {
            for stream in listener.incoming().take(answers) {
                let mut s = stream.unwrap();
                let mut buf = [0u8; 1024];
                let _ = s.read(&mut buf);
                let _ = s.write_all(
                    b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\nconnection: close\r\n\r\nok",
                );
            }
        });
        url
    }

    #[test]
    fn the_heartbeat_dies_with_the_server() {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
        let period = Duration::from_millis(20);
        let hb = Heartbeat::start(&server(3), period, Duration::from_millis(100), clock).unwrap();
        let started = Instant::now();
        // A bound, not a timing assertion: the state changes are what is checked.
        while !hb.alive() {
            assert!(started.elapsed() < Duration::from_secs(10), "never alive");
            thread::sleep(Duration::from_millis(5));
        }
        while hb.alive() {
            assert!(
                started.elapsed() < Duration::from_secs(10),
                "never noticed the loss"
            );
            thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn a_heartbeat_that_never_answered_is_not_alive_and_its_age_counts_on_the_clock() {
        let clock = ManualClock::new();
        let hb = Heartbeat::start(
            "http://127.0.0.1:9",
            Duration::from_millis(10),
            Duration::from_millis(300),
            Arc::new(clock.clone()),
        )
        .unwrap();
        assert!(!hb.alive());
        // An answer stamped at 0 is alive until the clock passes the timeout.
        hb.last_ok_ns.store(0, Ordering::Relaxed);
        clock.advance(Duration::from_millis(300));
        assert!(hb.alive());
        clock.advance(Duration::from_millis(1));
        assert!(!hb.alive());
    }
}
