//! The front door, liveness, readiness and the model description.

use serde::{Deserialize, Serialize};

use crate::DetectorConfig;

/// `GET /` for a JSON client: what this server is and where everything is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ServiceIndex {
    /// The API's title, as the OpenAPI document gives it.
    pub name: String,
    /// The contract's version, as the OpenAPI document gives it.
    pub version: String,
    /// The dashboard page, for a browser: `/ui`.
    pub ui: String,
    /// The OpenAPI document, every route's bodies and errors: `/openapi.json`.
    pub openapi: String,
    /// Every route of the document, then the dashboard.
    pub routes: Vec<RouteSummary>,
}

/// One route of [`ServiceIndex`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RouteSummary {
    /// `GET`, `POST`, `DELETE`.
    pub method: String,
    /// The path, `{id}` where an episode id goes.
    pub path: String,
    /// What it does, in one line.
    pub summary: String,
    /// Whether it needs `Authorization: Bearer <key>` (only on a server run with `--api-key`).
    pub auth: bool,
}

/// `GET /healthz`: the process is up (liveness only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HealthResponse {
    /// Always `"ok"`.
    pub status: String,
}

/// `GET /readyz` when ready: the model has completed a real forward pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReadyResponse {
    /// Always `"ready"` (not ready is a 503 error body with code `not_ready`).
    pub status: String,
}

/// 200 answer to `GET /v1/model`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ModelResponse {
    /// Model name, e.g. `navila-llama3-8b-8f`, or `embedded-tiny`.
    pub name: String,
    /// Where it was loaded from (directory, hub id, or `embedded`).
    pub source: String,
    /// true for the built-in tiny model, whose actions are meaningless.
    pub embedded_tiny: bool,
    pub dtype: String,
    pub device: String,
    /// The model's config summary (layers, heads, hidden size, …) as the model crate reports it.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub config: serde_json::Value,
    /// The server's default detector.
    pub detector: DetectorConfig,
    /// Memory one cached frame holds, bytes (0 until the first frame is encoded).
    pub frame_bytes: usize,
    /// Frames an episode may hold.
    pub max_frames: usize,
    /// How the inference worker batches the steps of different episodes.
    pub batching: Batching,
}

/// The inference worker's batching (`navheads serve --max-batch`, `--batch-wait-ms`): each batch
/// encodes its frames in one pass and runs its steps as one packed computation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Batching {
    /// Most jobs run as one batch; 1 means one at a time.
    #[cfg_attr(feature = "openapi", schema(minimum = 1))]
    pub max_batch: usize,
    /// Longest the worker waits for more jobs to join one it holds, milliseconds; 0 means a batch
    /// is only the jobs already waiting.
    pub batch_wait_ms: u64,
}
