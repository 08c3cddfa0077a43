//! Test doubles shared by the integration tests: a kinematic robot in an empty world and tiny
//! loopback HTTP servers (one that never answers, one that answers from a script).

#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Point3, Vector3};
use navheads_controller::kinematics::Twist;
use navheads_controller::policy::ACTION_DIM;
use navheads_controller::robot::{CameraFrame, Robot};
use navheads_controller::{NetworkWeights, Pilot, PilotConfig, Policy, PolicyConfig};

/// A unicycle that executes commands exactly, in a world without obstacles.
pub struct KinematicRobot {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub commands: Vec<Twist>,
}

impl KinematicRobot {
    pub fn at(x: f64, y: f64, yaw: f64) -> Self {
        Self {
            x,
            y,
            yaw,
            commands: Vec::new(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("kinematic robot cannot fail")]
pub struct Never;

impl Robot for KinematicRobot {
    type Error = Never;

    fn odometry(&mut self) -> Result<Isometry3<f64>, Never> {
        Ok(Isometry3::new(
            Vector3::new(self.x, self.y, 0.0),
            Vector3::new(0.0, 0.0, self.yaw),
        ))
    }

    fn lidar(&mut self, points: &mut Vec<Point3<f32>>) -> Result<(), Never> {
        points.clear();
        Ok(())
    }

    fn camera(&mut self) -> Result<CameraFrame, Never> {
        Ok(CameraFrame {
            width: 8,
            height: 8,
            rgb: vec![128; 8 * 8 * 3],
        })
    }

    fn apply(&mut self, cmd: Twist, dt: f64) -> Result<(), Never> {
        self.x += cmd.v * self.yaw.cos() * dt;
        self.y += cmd.v * self.yaw.sin() * dt;
        self.yaw += cmd.omega * dt;
        self.commands.push(cmd);
        Ok(())
    }
}

/// A pilot with the seeded (untrained) actor and default configs.
pub fn pilot() -> Pilot {
    pilot_with(PilotConfig::default())
}

/// A pilot with the seeded actor and `cfg`.
pub fn pilot_with(cfg: PilotConfig) -> Pilot {
    let actor = NetworkWeights::seeded(ACTION_DIM, 0);
    let policy = Policy::new(&actor, PolicyConfig::default()).unwrap();
    Pilot::new(cfg, policy).unwrap()
}

/// Accepts connections, reads nothing back, never answers; counts and timestamps accepts.
pub struct SilentServer {
    pub url: String,
    pub accepts: Arc<Mutex<Vec<Instant>>>,
}

impl SilentServer {
    pub fn start() -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let accepts = Arc::new(Mutex::new(Vec::new()));
        let log = accepts.clone();
        thread::spawn(move || {
            let mut held = Vec::new();
            for stream in listener.incoming().flatten() {
                log.lock().unwrap().push(Instant::now());
                // Keep the socket open so the client waits for an answer that never comes.
                held.push(stream);
            }
        });
        Self { url, accepts }
    }
}

/// One request as the scripted server saw it.
#[derive(Debug, Clone)]
pub struct Seen {
    pub method: String,
    pub path: String,
    pub body: String,
}

/// The handler decides (status, JSON body, delay before answering) per request.
pub type Handler = dyn Fn(&Seen) -> (u16, String, Duration) + Send + Sync;

/// Answers each request with the handler's reply, one connection at a time.
pub struct ScriptedServer {
    pub url: String,
    pub seen: Arc<Mutex<Vec<Seen>>>,
    pub count: Arc<AtomicUsize>,
}

impl ScriptedServer {
    pub fn start(handler: Box<Handler>) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let seen = Arc::new(Mutex::new(Vec::new()));
        let count = Arc::new(AtomicUsize::new(0));
        let (log, n) = (seen.clone(), count.clone());
        thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                if let Some(req) = read_request(&stream) {
                    n.fetch_add(1, Ordering::SeqCst);
                    log.lock().unwrap().push(req.clone());
                    let (status, body, delay) = handler(&req);
                    thread::sleep(delay);
                    let mut s = stream;
                    let _ = write!(
                        s,
                        "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                        body.len()
                    );
                }
            }
        });
        Self { url, seen, count }
    }
}

fn read_request(stream: &TcpStream) -> Option<Seen> {
    let mut reader = BufReader::new(stream);
    let mut line = String::new();
    reader.read_line(&mut line).ok()?;
    let mut parts = line.split_whitespace();
    let method = parts.next()?.to_string();
    let path = parts.next()?.to_string();
    let mut length = 0usize;
    loop {
        let mut header = String::new();
        reader.read_line(&mut header).ok()?;
        let h = header.trim();
        if h.is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':')
            && k.eq_ignore_ascii_case("content-length")
        {
            length = v.trim().parse().ok()?;
        }
    }
    let mut body = vec![0u8; length];
    reader.read_exact(&mut body).ok()?;
    Some(Seen {
        method,
        path,
        body: String::from_utf8_lossy(&body).into_owned(),
    })
}

use navheads_api as api;

/// A step answer with `action`, the alarm `fired` or not, and a checkpoint at `checkpoint`.
pub fn step_answer(
    step: u64,
    action: Option<(api::ActionKind, Option<f64>, Option<f64>)>,
    fired: bool,
    checkpoint: api::Pose,
) -> String {
    let resp = api::StepResponse {
        step,
        frames: step as usize + 1,
        action: action.map(|(kind, distance_m, angle_deg)| api::Action {
            kind,
            distance_m,
            angle_deg,
            raw_text: "scripted".into(),
            fallback: false,
        }),
        anomaly: Some(api::Anomaly {
            state: if fired {
                api::AnomalyState::Anomaly
            } else {
                api::AnomalyState::Normal
            },
            fired,
            r_t: Some(1.0),
            e_t: 0.5,
            consecutive: usize::from(fired),
        }),
        checkpoint: Some(api::Checkpoint {
            step: 0,
            pose: checkpoint,
            frames: 1,
        }),
        banned_answer: None,
        timing_ms: api::TimingMs::default(),
        attention: None,
        replayed: false,
    };
    serde_json::to_string(&resp).unwrap()
}

/// The rollback answer for a checkpoint at `pose`.
pub fn rollback_answer(pose: api::Pose) -> String {
    serde_json::to_string(&api::RollbackResponse {
        checkpoint: api::Checkpoint {
            step: 0,
            pose,
            frames: 1,
        },
        next_step: 1,
        frames: 1,
        banned_answer: None,
    })
    .unwrap()
}

pub const ORIGIN: api::Pose = api::Pose {
    x: 0.0,
    y: 0.0,
    z: 0.0,
    yaw: 0.0,
};
