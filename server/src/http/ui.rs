//! The dashboard at `/ui`: one page, its script and its style sheet, written by hand and embedded
//! in the binary (no build step, nothing fetched at run time).
//!
//! The page holds no data, so it is served without the key, like `/openapi.json`; everything it
//! shows it asks `/v1/*` for, with the key typed into it (kept in the tab's `sessionStorage` and
//! sent as `Authorization: Bearer`), so it gets exactly what the API gives that key.

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::{Router, get};

use crate::api::routes as paths;

const PAGE: &str = include_str!("../../ui/index.html");
const SCRIPT: &str = include_str!("../../ui/app.js");
const STYLE: &str = include_str!("../../ui/app.css");

/// The script and style sheet beside the page.
pub const SCRIPT_PATH: &str = "/ui/app.js";
pub const STYLE_PATH: &str = "/ui/app.css";

/// `router` with the page's routes added (outside the OpenAPI document: they are not the API).
pub fn routes<S: Clone + Send + Sync + 'static>(router: Router<S>) -> Router<S> {
    router
        .route(paths::UI, get(page))
        .route(SCRIPT_PATH, get(script))
        .route(STYLE_PATH, get(style))
}

/// Pinned to this page's own files: the page may run only its script and style, and connect only
/// to the server it came from.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
                   connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

async fn page() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CONTENT_SECURITY_POLICY, CSP),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        PAGE,
    )
}

async fn script() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/javascript; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        SCRIPT,
    )
}

async fn style() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/css; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        STYLE,
    )
}
