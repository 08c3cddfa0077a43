//! The OpenAPI document at `GET /openapi.json`. utoipa generates it from the handlers' annotations
//! and the contract types' schemas (whose bounds come from `navheads_api::limits`, the constants
//! the validators enforce); this module completes it with what the annotations cannot say:
//!
//! - every error a route can answer, from [`route_errors`], grouped by status, each code with its
//!   meaning ([`ErrorCode::meaning`]);
//! - security exactly when the server runs with `--api-key` (bearer on `/v1/*`, and their 401);
//! - links from `POST /v1/episodes` to the routes that take its `episode_id`, so a client or a
//!   stateful fuzzer can follow an episode from creation to deletion;
//! - once the model is loaded, the bounds of `detector.heads` (which layers and heads exist).

use std::collections::BTreeMap;

use serde_json::{Value, json};

use crate::api::{ErrorCode, routes as paths};

/// The operations that take the `episode_id` of `POST /v1/episodes` as their `{id}`: (link name,
/// operation id, what it does). The event stream is not among them: it stays open while the
/// episode lives, and a client that follows links to read whole answers would wait on it forever.
const EPISODE_LINKS: [(&str, &str, &str); 5] = [
    ("GetEpisode", "get_episode", "the episode's state and trace"),
    ("PostStep", "post_step", "post a step of the episode"),
    (
        "Rollback",
        "rollback",
        "roll the episode back to its checkpoint",
    ),
    ("Finish", "finish", "finish the episode"),
    ("DeleteEpisode", "delete_episode", "delete the episode"),
];

/// Errors any request can get before it reaches a route: a body over `--body-limit-mib` (413) or
/// one that cannot be read to its end (400).
const EVERY_ROUTE: [ErrorCode; 2] = [ErrorCode::PayloadTooLarge, ErrorCode::MalformedJson];

/// The error codes each operation answers, beyond [`EVERY_ROUTE`] and the 401 of `--api-key`:
/// what the handler and the checks it calls can return.
pub fn route_errors(method: &str, path: &str) -> &'static [ErrorCode] {
    use ErrorCode::*;
    match (method, path) {
        ("get", paths::READYZ) => &[NotReady, ShuttingDown],
        ("get", paths::MODEL) => &[NotReady],
        ("post", paths::EPISODES) => &[
            InvalidBody,
            InvalidField,
            InvalidDetector,
            EpisodeLimitExceeded,
            NotReady,
            ShuttingDown,
        ],
        ("get", paths::EPISODE) => &[EpisodeNotFound, DeadlineExceeded],
        ("get", paths::EVENTS) => &[EpisodeNotFound],
        ("delete", paths::EPISODE) => &[EpisodeNotFound, EpisodeBusy],
        ("post", paths::STEPS) => &[
            BadBase64,
            EpisodeNotFound,
            EpisodeBusy,
            EpisodeFinished,
            ImageTooLarge,
            InvalidBody,
            InvalidField,
            InvalidImage,
            FrameLimitExceeded,
            QueueFull,
            CacheFull,
            NotReady,
            DeadlineExceeded,
            ShuttingDown,
            Internal,
        ],
        ("post", paths::ROLLBACK) => &[
            EpisodeNotFound,
            EpisodeBusy,
            EpisodeFinished,
            NoCheckpoint,
            RollbackNotSupported,
            Internal,
        ],
        ("post", paths::FINISH) => &[
            InvalidBody,
            InvalidField,
            EpisodeNotFound,
            EpisodeBusy,
            EpisodeFinished,
        ],
        _ => &[],
    }
}

/// Completes the generated document for a server with or without an API key.
pub fn complete(mut doc: Value, with_api_key: bool) -> Value {
    let operations: Vec<(String, String)> = doc["paths"]
        .as_object()
        .map(|paths| {
            paths
                .iter()
                .flat_map(|(path, item)| {
                    item.as_object()
                        .into_iter()
                        .flat_map(|ops| ops.keys())
                        .map(move |method| (method.clone(), path.clone()))
                })
                .collect()
        })
        .unwrap_or_default();
    for (method, path) in &operations {
        let guarded = with_api_key && path.starts_with("/v1/");
        let op = &mut doc["paths"][path.as_str()][method.as_str()];
        let mut codes: Vec<ErrorCode> = EVERY_ROUTE.to_vec();
        codes.extend_from_slice(route_errors(method, path));
        if guarded {
            codes.push(ErrorCode::Unauthorized);
            op["security"] = json!([{"bearer": []}]);
        } else if let Some(op) = op.as_object_mut() {
            op.remove("security");
        }
        let responses = &mut op["responses"];
        for (status, codes) in by_status(&codes) {
            responses[status.to_string()] = error_response(&codes);
        }
        if let Some(responses) = responses.as_object_mut() {
            for response in responses.values_mut() {
                if let Some(stream) = response.pointer_mut("/content/text~1event-stream") {
                    stream["schema"] = sse_event_schema();
                }
            }
        }
    }
    if let Some(components) = doc["components"].as_object_mut() {
        if with_api_key {
            components.insert(
                "securitySchemes".into(),
                json!({"bearer": {"type": "http", "scheme": "bearer",
                    "description": "the server's `--api-key`, on every `/v1/*` route"}}),
            );
        } else {
            components.remove("securitySchemes");
        }
    }
    let links: serde_json::Map<String, Value> = EPISODE_LINKS
        .iter()
        .map(|(name, operation, what)| {
            (
                name.to_string(),
                json!({"operationId": operation, "description": what,
                    "parameters": {"id": "$response.body#/episode_id"}}),
            )
        })
        .collect();
    doc["paths"][paths::EPISODES]["post"]["responses"]["201"]["links"] = Value::Object(links);
    doc
}

/// The document once the model is loaded: `detector.heads` admits only heads the model has.
pub fn with_model_bounds(mut doc: Value, layers: usize, heads: usize) -> Value {
    let list = &mut doc["components"]["schemas"]["DetectorConfig"]["properties"]["heads"];
    if list.is_object() {
        list["maxItems"] = json!(layers * heads);
        let pair = &mut list["items"]["prefixItems"];
        pair[0]["maximum"] = json!(layers.saturating_sub(1));
        pair[1]["maximum"] = json!(heads.saturating_sub(1));
        let note = format!(
            " This model has {layers} layers of {heads} heads: layers 0 to {}, heads 0 to {}.",
            layers.saturating_sub(1),
            heads.saturating_sub(1)
        );
        if let Some(Value::String(d)) = list.get_mut("description") {
            d.push_str(&note);
        }
    }
    doc
}

/// One Server-Sent Event as the stream carries it: its `event:` name and its `data:`, a JSON
/// document (OpenAPI 3.1 has no item schema for streams; validators such as Schemathesis apply a
/// `text/event-stream` schema to each event).
fn sse_event_schema() -> Value {
    use crate::api::events::event_names::*;
    json!({
        "type": "object",
        "required": ["event", "data"],
        "properties": {
            "event": {"type": "string", "enum": [EPISODE, STEP, FRAME, CAMERA, ROLLBACK, FINISH, RESYNC, REMOVED]},
            "data": {"type": "string", "contentMediaType": "application/json",
                "description": "the event's payload as JSON: `EpisodeEvent` names its type per event"},
            "id": {"type": "string"},
            "retry": {"type": "integer"},
        },
    })
}

fn by_status(codes: &[ErrorCode]) -> BTreeMap<u16, Vec<ErrorCode>> {
    let mut out: BTreeMap<u16, Vec<ErrorCode>> = BTreeMap::new();
    for &code in codes {
        let list = out.entry(code.status()).or_default();
        if !list.contains(&code) {
            list.push(code);
        }
    }
    out
}

fn error_response(codes: &[ErrorCode]) -> Value {
    let lines: Vec<String> = codes
        .iter()
        .map(|c| format!("- `{}`: {}", c.as_str(), c.meaning()))
        .collect();
    let mut response = json!({
        "description": lines.join("\n"),
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}},
    });
    let mut headers = serde_json::Map::new();
    if codes.contains(&ErrorCode::Unauthorized) {
        headers.insert(
            "WWW-Authenticate".into(),
            json!({"description": "`Bearer`", "schema": {"type": "string"}}),
        );
    }
    if codes.iter().any(|c| super::error::retry_after(*c)) {
        headers.insert(
            "Retry-After".into(),
            json!({"description": "seconds to wait before retrying (for `queue_full`, `cache_full`, \
                `episode_limit_exceeded`, `not_ready`)", "schema": {"type": "integer"}}),
        );
    }
    if !headers.is_empty() {
        response["headers"] = Value::Object(headers);
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_are_grouped_by_the_status_their_code_maps_to() {
        let grouped = by_status(&[
            ErrorCode::QueueFull,
            ErrorCode::CacheFull,
            ErrorCode::NotReady,
            ErrorCode::QueueFull,
        ]);
        assert_eq!(
            grouped[&429],
            vec![ErrorCode::QueueFull, ErrorCode::CacheFull]
        );
        assert_eq!(grouped[&503], vec![ErrorCode::NotReady]);
        let response = error_response(&grouped[&429]);
        let text = response["description"].as_str().unwrap();
        assert!(text.starts_with("- `queue_full`: "), "{text}");
        assert!(response["headers"]["Retry-After"].is_object());
    }

    #[test]
    fn security_follows_the_key_and_links_follow_the_episode() {
        let doc = json!({
            "paths": {
                "/healthz": {"get": {"responses": {"200": {}}}},
                "/v1/episodes": {"post": {"security": [{"bearer": []}], "responses": {"201": {}}}},
            },
            "components": {"schemas": {}},
        });
        let open = complete(doc.clone(), false);
        let create = &open["paths"]["/v1/episodes"]["post"];
        assert!(create.get("security").is_none());
        assert!(create["responses"].get("401").is_none());
        assert!(open["components"].get("securitySchemes").is_none());
        assert_eq!(
            create["responses"]["201"]["links"]["PostStep"]["parameters"]["id"],
            "$response.body#/episode_id"
        );
        assert!(
            create["responses"]["422"]["description"]
                .as_str()
                .unwrap()
                .contains("`invalid_detector`")
        );

        let guarded = complete(doc, true);
        let create = &guarded["paths"]["/v1/episodes"]["post"];
        assert_eq!(create["security"], json!([{"bearer": []}]));
        assert!(create["responses"]["401"]["headers"]["WWW-Authenticate"].is_object());
        assert!(
            guarded["paths"]["/healthz"]["get"]["responses"]
                .get("401")
                .is_none()
        );
        assert_eq!(
            guarded["components"]["securitySchemes"]["bearer"]["scheme"],
            "bearer"
        );
    }
}
