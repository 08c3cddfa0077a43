//! The service routes: the front door `/`, liveness, readiness, metrics and the OpenAPI document.

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Redirect, Response};
use serde_json::Value;

use super::St;
use super::error::ApiError;
use crate::api::{HealthResponse, ReadyResponse, RouteSummary, ServiceIndex, routes as paths};

/// The front door: a browser goes to the dashboard, a JSON client gets the index of the routes.
#[utoipa::path(get, path = paths::INDEX, tag = "service", responses(
    (status = 200, description = "for any client that does not ask for HTML: this server's routes, from this document", body = ServiceIndex,
        headers(("Vary" = String, description = "`Accept`: the answer depends on it"))),
    (status = 303, description = "for a browser (`Accept` lists `text/html`): to the dashboard",
        headers(("Location" = String, description = "`/ui`"), ("Vary" = String, description = "`Accept`: the answer depends on it"))),
))]
pub async fn index(State(state): St, headers: HeaderMap) -> Response {
    let mut response = if wants_html(&headers) {
        Redirect::to(paths::UI).into_response()
    } else {
        Json(service_index(state.openapi().unwrap_or(&Value::Null))).into_response()
    };
    response
        .headers_mut()
        .insert(header::VARY, HeaderValue::from_static("accept"));
    response
}

/// Whether `Accept` names `text/html` (a browser's navigation does; `*/*` does not count, so
/// curl and HTTP libraries get JSON).
fn wants_html(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .filter_map(|range| {
            let mut parts = range.split(';');
            let media = parts.next()?.trim();
            // `q=0` refuses the type.
            let refused = parts.any(|p| {
                p.trim()
                    .strip_prefix("q=")
                    .and_then(|q| q.trim().parse::<f32>().ok())
                    .is_some_and(|q| q <= 0.0)
            });
            (!refused).then_some(media)
        })
        .any(|media| media.eq_ignore_ascii_case("text/html"))
}

/// The index of a completed document: each operation with its summary and whether it needs the
/// key, then the dashboard (which the document leaves out: it is not the API).
fn service_index(doc: &Value) -> ServiceIndex {
    let text = |v: &Value| v.as_str().unwrap_or_default().to_string();
    let mut routes: Vec<RouteSummary> = doc["paths"]
        .as_object()
        .into_iter()
        .flatten()
        .flat_map(|(path, item)| {
            item.as_object()
                .into_iter()
                .flatten()
                .map(move |(method, op)| RouteSummary {
                    method: method.to_ascii_uppercase(),
                    path: path.clone(),
                    summary: text(&op["summary"]),
                    auth: op.get("security").is_some(),
                })
        })
        .collect();
    routes.push(RouteSummary {
        method: "GET".into(),
        path: paths::UI.into(),
        summary: "The dashboard: every episode, live, in a browser.".into(),
        auth: false,
    });
    ServiceIndex {
        name: text(&doc["info"]["title"]),
        version: text(&doc["info"]["version"]),
        ui: paths::UI.into(),
        openapi: paths::OPENAPI.into(),
        routes,
    }
}

/// Liveness: the process answers.
#[utoipa::path(get, path = paths::HEALTHZ, tag = "service", responses((status = 200, description = "the process answers", body = HealthResponse)))]
pub async fn healthz() -> Json<HealthResponse> {
    Json(HealthResponse {
        status: "ok".into(),
    })
}

/// Readiness: 200 only once the model has completed a real forward pass (and not while draining;
/// with `--state`, not while the shared state does not answer).
#[utoipa::path(get, path = paths::READYZ, tag = "service", responses((status = 200, description = "the model is warm and the server takes episodes", body = ReadyResponse)))]
pub async fn readyz(State(state): St) -> Result<Json<ReadyResponse>, ApiError> {
    state.accepting()?;
    state.ready()?;
    // A replica that cannot reach the shared state could not serve its episodes: out of the
    // load balancer's rotation until it can.
    if let Some(shared) = &state.shared {
        shared.ping().await?;
    }
    Ok(Json(ReadyResponse {
        status: "ready".into(),
    }))
}

/// Prometheus metrics (OpenMetrics text).
#[utoipa::path(get, path = paths::METRICS, tag = "service", responses((status = 200, description = "every metric of the server", content_type = "application/openmetrics-text", body = String)))]
pub async fn metrics(State(state): St) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        state.metrics.render(),
    )
}

/// This document.
#[utoipa::path(get, path = paths::OPENAPI, tag = "service", responses((status = 200, description = "the OpenAPI document of this server", content_type = "application/json", body = Object)))]
pub async fn openapi_json(State(state): St) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        state.openapi_json(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn accept(value: &str) -> HeaderMap {
        let mut headers = HeaderMap::new();
        headers.insert(header::ACCEPT, HeaderValue::from_str(value).unwrap());
        headers
    }

    #[test]
    fn only_a_client_that_asks_for_html_is_a_browser() {
        let firefox = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";
        assert!(wants_html(&accept(firefox)));
        assert!(wants_html(&accept("Text/HTML")));
        for other in ["*/*", "application/json", "text/*", "text/html;q=0, */*"] {
            assert!(!wants_html(&accept(other)), "{other}");
        }
        assert!(!wants_html(&HeaderMap::new()));
    }

    #[test]
    fn the_index_lists_each_operation_then_the_dashboard() {
        let doc = serde_json::json!({
            "info": {"title": "navheads HTTP action API", "version": "1"},
            "paths": {
                "/healthz": {"get": {"summary": "Liveness: the process answers."}},
                "/v1/episodes": {
                    "get": {"summary": "Live and recent episodes, newest first.", "security": [{"bearer": []}]},
                    "post": {"summary": "Starts an episode."},
                },
            },
        });
        let index = service_index(&doc);
        assert_eq!(
            (index.name.as_str(), index.version.as_str()),
            ("navheads HTTP action API", "1")
        );
        let routes: Vec<(&str, &str, bool)> = index
            .routes
            .iter()
            .map(|r| (r.method.as_str(), r.path.as_str(), r.auth))
            .collect();
        assert_eq!(
            routes,
            [
                ("GET", "/healthz", false),
                ("GET", "/v1/episodes", true),
                ("POST", "/v1/episodes", false),
                ("GET", "/ui", false),
            ]
        );
        assert_eq!(index.routes[2].summary, "Starts an episode.");
    }
}
