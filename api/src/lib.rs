//! navheads-api: the HTTP contract v1 between a robot and `navheads serve`, and the vocabulary every
//! navheads crate shares (see `docs/http-contract.md`).
//!
//! Plain serde types with no model, detector or server code, so a robot links the contract without
//! the model server. The server re-exports this crate as `navheads_server::api`; the `openapi`
//! feature derives `utoipa::ToSchema` for its generated document.
//!
//! | module | what |
//! |---|---|
//! | [`routes`] | route paths |
//! | [`error`] | [`ErrorBody`], [`ErrorCode`] and the one code → HTTP status map |
//! | [`limits`] | the bounds a request body must keep, which the server enforces and the document states |
//! | [`action`] | [`ActionKind`], the wire [`Action`], the primitive sizes 0.25 m / 15° |
//! | [`pose`] | [`Pose`]: metres and radians in the episode's world frame |
//! | [`detector`] | [`DetectorConfig`] (K heads, W, P, τ), [`Direction`], [`HeadId`] |
//! | [`episode`] | episode creation, finish, state and trace bodies |
//! | [`events`] | the episode list and the Server-Sent Events of an episode's live view |
//! | [`step`] | step and rollback bodies: the action, the [`Anomaly`] block, the [`Checkpoint`] |
//! | [`service`] | the front door's index of routes, health, readiness and model description |
//! | `schema` | (feature `openapi`) the OpenAPI schemas of the constrained fields, built from [`limits`] |
//!
//! Units: metres, radians (`yaw`), degrees only in `angle_deg` (NaVILA's own text unit),
//! milliseconds in `timing_ms`. Robot frame: x forward, y left, yaw counter-clockwise.

pub mod action;
pub mod detector;
pub mod episode;
pub mod error;
pub mod events;
pub mod limits;
pub mod pose;
pub mod routes;
#[cfg(feature = "openapi")]
pub mod schema;
pub mod service;
pub mod step;

pub use action::{Action, ActionKind, FORWARD_STEP_CM, FORWARD_STEP_M, TURN_STEP_DEG};
pub use detector::{DetectorConfig, Direction, FieldError, HeadId};
pub use episode::{
    CreateEpisodeRequest, CreateEpisodeResponse, EpisodeResponse, EpisodeStatus, FinishRequest,
    FinishResponse, RecordHeads, TraceEvent,
};
pub use error::{ErrorBody, ErrorCode, ErrorDetail};
pub use events::{
    CameraFrame, EpisodeEvent, EpisodeList, EpisodeSummary, FinishEvent, Resync, StepEvent,
};
pub use pose::Pose;
pub use service::{
    Batching, HealthResponse, ModelResponse, ReadyResponse, RouteSummary, ServiceIndex,
};
pub use step::{
    Anomaly, AnomalyState, Attention, Checkpoint, Decoding, RollbackResponse, StepRequest,
    StepResponse, TimingMs,
};
