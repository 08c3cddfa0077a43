//! Route paths of the contract, shared by the server's router and clients.

/// The front door: a browser is sent to [`UI`], a JSON client gets the index of the routes.
pub const INDEX: &str = "/";
pub const HEALTHZ: &str = "/healthz";
pub const READYZ: &str = "/readyz";
pub const METRICS: &str = "/metrics";
pub const OPENAPI: &str = "/openapi.json";
pub const MODEL: &str = "/v1/model";
pub const EPISODES: &str = "/v1/episodes";
pub const EPISODE: &str = "/v1/episodes/{id}";
pub const STEPS: &str = "/v1/episodes/{id}/steps";
pub const ROLLBACK: &str = "/v1/episodes/{id}/rollback";
pub const FINISH: &str = "/v1/episodes/{id}/finish";
pub const EVENTS: &str = "/v1/episodes/{id}/events";
/// The dashboard page (no key needed: it holds no data and asks `/v1/*` with the key typed into it).
pub const UI: &str = "/ui";

/// A templated route with its `{id}` filled in.
pub fn episode_path(template: &str, id: &str) -> String {
    template.replace("{id}", id)
}
