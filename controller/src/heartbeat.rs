//! The server's pulse: `GET /healthz` on a thread of its own, so the episode loop can hold the robot
//! at zero when the server is gone. The limits of a real robot (0.3 s without an answer, asked every 0.1 s)
//! keep the robot within `diff_drive_controller`'s 0.5 s `cmd_vel_timeout` of the fault
//! (`docs/conventions.md`, "Sources").

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::{self, JoinHandle};
use std::time::Duration;

use navheads_api::routes;

use crate::clock::Clock;

/// How often the server is asked, and how long without an answer means it is gone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeartbeatConfig {
    pub period: Duration,
    pub timeout: Duration,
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
