//! A blocking HTTP client for the navheads server (`docs/http-contract.md`), on the wire
//! types of `navheads_api`. It runs on the planner link's worker thread, never in the
//! control loop.

use std::f64::consts::PI;
use std::io::Cursor;
use std::time::Duration;

use base64::Engine;
use nalgebra::Isometry3;
use navheads_api::{
    self as api, ActionKind, CreateEpisodeRequest, CreateEpisodeResponse, ErrorBody, ErrorCode,
    FinishRequest, FinishResponse, RollbackResponse, StepRequest, StepResponse, routes,
};
use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::config::{Check, ConfigError};
use crate::geometry::pose2;
use crate::geometry::{Pose2, planar, yaw};
use crate::motion::MotionCommand;
use crate::robot::CameraFrame;

/// Where and how to reach the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClientConfig {
    /// Base URL, e.g. `http://127.0.0.1:8080`. Default that.
    pub base_url: String,
    /// Bearer key for `/v1/*`, if the server requires one. Default none.
    pub api_key: Option<String>,
    /// Whole-request limit (s); a NaVILA step takes ~4 s on the robot's Jetson. Default 15.
    pub request_timeout_s: f64,
    /// TCP connect limit (s). Default 2.
    pub connect_timeout_s: f64,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            base_url: "http://127.0.0.1:8080".into(),
            api_key: None,
            request_timeout_s: 15.0,
            connect_timeout_s: 2.0,
        }
    }
}

/// A failed request.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ClientError {
    /// No HTTP answer: refused, reset, timed out, DNS.
    #[error("{url}: no answer: {message}")]
    Transport { url: String, message: String },
    /// The server answered with an error body.
    #[error("{url}: HTTP {status} {}: {message}", code.as_str())]
    Api {
        url: String,
        status: u16,
        code: ErrorCode,
        message: String,
    },
    /// The answer did not parse as the contract says.
    #[error("{url}: unreadable answer: {message}")]
    Decode { url: String, message: String },
    /// The camera frame could not be encoded.
    #[error("encoding the camera frame: {0}")]
    Image(String),
}

impl ClientError {
    /// Worth trying again later: no answer, the server said it is busy or not ready, or a gateway
    /// in front of it (HAProxy) found no replica to answer (502, 504).
    pub fn is_retryable(&self) -> bool {
        match self {
            ClientError::Transport { .. } => true,
            ClientError::Api { status, code, .. } => {
                matches!(status, 429 | 502 | 503 | 504) || *code == ErrorCode::EpisodeBusy
            }
            ClientError::Decode { .. } | ClientError::Image(_) => false,
        }
    }
}

/// The blocking client.
#[derive(Clone)]
pub struct PlannerClient {
    agent: ureq::Agent,
    base: String,
    auth: Option<String>,
    request_timeout_s: f64,
}

impl PlannerClient {
    /// Fails if a timeout is not positive or the URL has no http(s) scheme.
    pub fn new(cfg: &ClientConfig) -> Result<Self, ConfigError> {
        let c = Check("ClientConfig");
        c.positive("request_timeout_s", cfg.request_timeout_s)?;
        c.positive("connect_timeout_s", cfg.connect_timeout_s)?;
        if !(cfg.base_url.starts_with("http://") || cfg.base_url.starts_with("https://")) {
            return Err(ConfigError::new(
                "ClientConfig",
                "base_url",
                &cfg.base_url,
                "must start with http:// or https://",
            ));
        }
        let agent = ureq::AgentBuilder::new()
            .timeout(Duration::from_secs_f64(cfg.request_timeout_s))
            .timeout_connect(Duration::from_secs_f64(cfg.connect_timeout_s))
            .build();
        Ok(Self {
            agent,
            base: cfg.base_url.trim_end_matches('/').to_string(),
            auth: cfg.api_key.as_ref().map(|k| format!("Bearer {k}")),
            request_timeout_s: cfg.request_timeout_s,
        })
    }

    /// The server's base URL, without a trailing slash.
    pub fn base_url(&self) -> &str {
        &self.base
    }

    /// The whole-request limit (s).
    pub fn request_timeout_s(&self) -> f64 {
        self.request_timeout_s
    }

    /// `GET /readyz`: true once the model has run a forward pass.
    pub fn ready(&self) -> Result<bool, ClientError> {
        match self.call::<api::ReadyResponse>("GET", routes::READYZ, None) {
            Ok(_) => Ok(true),
            Err(ClientError::Api { status: 503, .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// `POST /v1/episodes`.
    pub fn create_episode(
        &self,
        req: &CreateEpisodeRequest,
    ) -> Result<CreateEpisodeResponse, ClientError> {
        self.call("POST", routes::EPISODES, Some(to_json(req)))
    }

    /// `POST /v1/episodes/{id}/steps`.
    pub fn step(&self, episode: &str, req: &StepRequest) -> Result<StepResponse, ClientError> {
        let path = routes::episode_path(routes::STEPS, episode);
        self.call("POST", &path, Some(to_json(req)))
    }

    /// `POST /v1/episodes/{id}/rollback`.
    pub fn rollback(&self, episode: &str) -> Result<RollbackResponse, ClientError> {
        let path = routes::episode_path(routes::ROLLBACK, episode);
        self.call("POST", &path, Some(serde_json::json!({})))
    }

    /// `POST /v1/episodes/{id}/finish`.
    pub fn finish(
        &self,
        episode: &str,
        req: &FinishRequest,
    ) -> Result<FinishResponse, ClientError> {
        let path = routes::episode_path(routes::FINISH, episode);
        self.call("POST", &path, Some(to_json(req)))
    }

    /// `GET /v1/model`: the model and the server's default detector.
    pub fn model(&self) -> Result<api::ModelResponse, ClientError> {
        self.call("GET", routes::MODEL, None)
    }

    /// `GET /v1/episodes/{id}`: state and per-step trace.
    pub fn episode(&self, episode: &str) -> Result<api::EpisodeResponse, ClientError> {
        self.call("GET", &routes::episode_path(routes::EPISODE, episode), None)
    }

    fn call<T: DeserializeOwned>(
        &self,
        method: &str,
        path: &str,
        body: Option<serde_json::Value>,
    ) -> Result<T, ClientError> {
        let url = format!("{}{}", self.base, path);
        let mut request = self.agent.request(method, &url);
        if let Some(auth) = &self.auth {
            request = request.set("Authorization", auth);
        }
        let result = match body {
            Some(b) => request.send_json(b),
            None => request.call(),
        };
        match result {
            Ok(resp) => resp.into_json::<T>().map_err(|e| ClientError::Decode {
                url,
                message: e.to_string(),
            }),
            Err(ureq::Error::Status(status, resp)) => {
                let (code, message) = match resp.into_json::<ErrorBody>() {
                    Ok(body) => (body.error.code, body.error.message),
                    Err(e) => (ErrorCode::Unknown, format!("no error body ({e})")),
                };
                Err(ClientError::Api {
                    url,
                    status,
                    code,
                    message,
                })
            }
            Err(ureq::Error::Transport(t)) => Err(ClientError::Transport {
                url,
                message: t.to_string(),
            }),
        }
    }
}

fn to_json<T: Serialize>(value: &T) -> serde_json::Value {
    // The api types hold only strings, numbers, bools and maps: serialising cannot fail.
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
}

/// The contract's pose of a 3-D odometry pose (x, y, z, yaw about +z).
pub fn wire_pose(pose: &Isometry3<f64>) -> api::Pose {
    let flat = planar(pose);
    api::Pose {
        x: pose.translation.x,
        y: pose.translation.y,
        z: pose.translation.z,
        yaw: yaw(&flat),
    }
}

/// The planar pose of a contract pose.
pub fn planar_pose(pose: &api::Pose) -> Pose2 {
    pose2(pose.x, pose.y, pose.yaw)
}

/// A request for an episode on `instruction`, with the server's detector unless `detector` is
/// given and the server's defaults for everything else.
pub fn episode_request(
    instruction: impl Into<String>,
    detector: Option<api::DetectorConfig>,
) -> CreateEpisodeRequest {
    CreateEpisodeRequest {
        instruction: instruction.into(),
        detector,
        record_heads: None,
        ban_after_rollback: None,
        source_episode_id: None,
    }
}

/// A step request for `frame` taken at `pose` (PNG, base64).
pub fn step_request(
    frame: &CameraFrame,
    pose: &Isometry3<f64>,
) -> Result<StepRequest, ClientError> {
    let image = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
        .ok_or_else(|| {
            ClientError::Image(format!(
                "{} bytes do not make a {}×{} RGB frame",
                frame.rgb.len(),
                frame.width,
                frame.height
            ))
        })?;
    let mut png = Cursor::new(Vec::new());
    image
        .write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| ClientError::Image(e.to_string()))?;
    Ok(StepRequest {
        image: base64::engine::general_purpose::STANDARD.encode(png.into_inner()),
        pose: wire_pose(pose),
        infer: true,
        decoding: api::Decoding::Constrained,
        return_attention: false,
        seq: None,
    })
}

/// The motion for a VLA action (degrees to radians; left is counter-clockwise). A distance or
/// angle the answer does not name is one primitive (0.25 m, 15°).
pub fn motion_command(action: &api::Action) -> MotionCommand {
    let turn = |sign: f64| MotionCommand::Turn {
        angle_rad: sign * action.angle_or_primitive() * PI / 180.0,
    };
    match action.kind {
        ActionKind::Forward => MotionCommand::Forward {
            distance_m: action.distance_or_primitive(),
        },
        ActionKind::TurnLeft => turn(1.0),
        ActionKind::TurnRight => turn(-1.0),
        ActionKind::Stop => MotionCommand::Stop,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn action(kind: ActionKind, distance_m: Option<f64>, angle_deg: Option<f64>) -> api::Action {
        api::Action {
            kind,
            distance_m,
            angle_deg,
            raw_text: String::new(),
            fallback: false,
        }
    }

    #[test]
    fn actions_become_si_motions() {
        assert_eq!(
            motion_command(&action(ActionKind::Forward, Some(0.75), None)),
            MotionCommand::Forward { distance_m: 0.75 }
        );
        match motion_command(&action(ActionKind::TurnRight, None, Some(30.0))) {
            MotionCommand::Turn { angle_rad } => assert!((angle_rad + PI / 6.0).abs() < 1e-12),
            other => panic!("{other:?}"),
        }
        match motion_command(&action(ActionKind::TurnLeft, None, None)) {
            MotionCommand::Turn { angle_rad } => assert!((angle_rad - PI / 12.0).abs() < 1e-12),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            motion_command(&action(ActionKind::Stop, None, None)),
            MotionCommand::Stop
        );
    }

    #[test]
    fn step_request_carries_png_and_pose() {
        let frame = CameraFrame {
            width: 4,
            height: 2,
            rgb: vec![200; 24],
        };
        let pose = Isometry3::new(
            nalgebra::Vector3::new(1.0, 2.0, 0.1),
            nalgebra::Vector3::new(0.0, 0.0, 0.5),
        );
        let req = step_request(&frame, &pose).unwrap();
        let png = base64::engine::general_purpose::STANDARD
            .decode(&req.image)
            .unwrap();
        let back = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(back.dimensions(), (4, 2));
        assert!((req.pose.yaw - 0.5).abs() < 1e-12 && req.pose.z == 0.1);
        let bad = CameraFrame {
            width: 4,
            height: 2,
            rgb: vec![0; 5],
        };
        assert!(matches!(
            step_request(&bad, &pose),
            Err(ClientError::Image(_))
        ));
    }

    #[test]
    fn config_is_validated() {
        let cfg = ClientConfig {
            base_url: "127.0.0.1:8080".into(),
            ..ClientConfig::default()
        };
        assert_eq!(
            PlannerClient::new(&cfg).err().unwrap().parameter,
            "base_url"
        );
    }
}
