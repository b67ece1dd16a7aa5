//! What every request passes before and after its handler:
//! - a path with an empty segment (`//x`) is a 404: never served, never redirected (a redirect
//!   to `//x/` would be a protocol-relative URL, another host);
//! - a state-changing request (POST, PUT, PATCH, DELETE) from another Origin is refused, and one
//!   authenticated by the session cookie must come from the server's own Origin with a JSON
//!   body (so no other site's form can drive the arm: SameSite does not cover another port or a
//!   sibling subdomain);
//! - every error answer is JSON `{error, detail}`, whichever layer made it; `/api/` answers are
//!   never cached.

use super::error::{code_for, AppError};
use super::state::AppState;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::Arc;

/// Whether `origin` is the server's own (the request's Host) or one the configuration allows.
pub fn origin_allowed(state: &AppState, headers: &axum::http::HeaderMap, origin: &str) -> bool {
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let own = !host.is_empty()
        && origin
            .strip_prefix("http://")
            .or_else(|| origin.strip_prefix("https://"))
            == Some(host);
    own || state.config.allowed_origins.iter().any(|o| o == origin)
}

fn changes_state(m: &Method) -> bool {
    matches!(
        *m,
        Method::POST | Method::PUT | Method::PATCH | Method::DELETE
    )
}

/// The checks before the handler; `Err` is the answer.
fn check(state: &AppState, req: &Request) -> Result<(), AppError> {
    let path = req.uri().path();
    if path.contains("//") {
        return Err(AppError::not_found(
            "no such endpoint: a path has no empty segments",
        ));
    }
    if !changes_state(req.method()) {
        return Ok(());
    }
    let headers = req.headers();
    let origin = headers
        .get(header::ORIGIN)
        .map(|v| v.to_str().unwrap_or(""));
    if let Some(o) = origin {
        if !origin_allowed(state, headers, o) {
            return Err(AppError::new(
                StatusCode::FORBIDDEN,
                "cross_origin",
                format!("a request from Origin '{o}' may not change anything here"),
            ));
        }
    }
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("Bearer "));
    let cookie = super::auth::cookie_of(headers).is_some();
    if cookie && !bearer {
        if origin.is_none() {
            return Err(AppError::new(
                StatusCode::FORBIDDEN,
                "cross_origin",
                "a request authenticated by the session cookie must carry this server's Origin",
            ));
        }
        let json = headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.split(';').next())
            .is_some_and(|v| v.trim().eq_ignore_ascii_case("application/json"));
        if !json {
            return Err(AppError::new(
                StatusCode::FORBIDDEN,
                "content_type",
                "a request authenticated by the session cookie must send Content-Type: application/json",
            ));
        }
    }
    Ok(())
}

/// The most of a non-JSON error body that is kept as its detail.
const DETAIL_LIMIT: usize = 512;

/// An error answer that is not JSON (made by a layer, not a handler) becomes one.
async fn as_json(r: Response) -> Response {
    let status = r.status();
    let is_json = r
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return r;
    }
    let (parts, body) = r.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b[..b.len().min(DETAIL_LIMIT)]).into_owned())
        .unwrap_or_default();
    let detail = match (status, text.trim()) {
        (StatusCode::METHOD_NOT_ALLOWED, _) => {
            "this path does not take that method (its Allow header says which it takes)".to_string()
        }
        (_, "") => status.canonical_reason().unwrap_or("refused").to_string(),
        (_, t) => t.to_string(),
    };
    let mut out = AppError::new(status, code_for(status), detail).into_response();
    for (k, v) in parts.headers.iter() {
        if k != header::CONTENT_TYPE && k != header::CONTENT_LENGTH {
            out.headers_mut().insert(k.clone(), v.clone());
        }
    }
    out
}

/// The middleware: [`check`], the handler, then JSON errors, `no-store` on the API, and no
/// redirect off this host.
pub async fn guard(State(state): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let api = req.uri().path().starts_with("/api/");
    let mut r = match check(&state, &req) {
        Err(e) => e.into_response(),
        Ok(()) => match read_body(req).await {
            Ok(req) => as_json(next.run(req).await).await,
            Err(too_large) => too_large,
        },
    };
    if let Some(loc) = r
        .headers()
        .get(header::LOCATION)
        .and_then(|v| v.to_str().ok())
    {
        let b = loc.as_bytes();
        let local = b.first() == Some(&b'/') && !matches!(b.get(1), Some(b'/') | Some(b'\\'));
        if !local {
            return AppError::not_found("no such endpoint").into_response();
        }
    }
    if api {
        r.headers_mut()
            .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    r
}

/// The largest request body (bytes): a plan request is a few hundred. Read whole by the guard
/// (guard.rs) before any handler.
pub const BODY_LIMIT_BYTES: usize = 64 * 1024;

/// Reads the whole request body (at most [`BODY_LIMIT_BYTES`]) before the handler runs. Every
/// answer then leaves the connection clean for the next request, whether or not its handler
/// read the body: one refused before its body was read (a 401, a 403) would otherwise have the
/// connection closed under a client about to reuse it, with no word of it.
async fn read_body(req: Request) -> Result<Request, Response> {
    let (parts, body) = req.into_parts();
    match axum::body::to_bytes(body, BODY_LIMIT_BYTES).await {
        Ok(bytes) => Ok(Request::from_parts(parts, axum::body::Body::from(bytes))),
        Err(_) => {
            // Over the limit (or cut off): the rest is left unread, so the connection cannot
            // carry another request, and the client must know before it tries.
            let mut r = AppError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                format!("the request body is over {} KiB", BODY_LIMIT_BYTES / 1024),
            )
            .into_response();
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
            Err(r)
        }
    }
}

/// A handler's panic: a logged 500 with the JSON body, never a dropped connection.
pub fn panic_response(err: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = err
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| err.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "a panic".into());
    AppError::internal(format!("a handler panicked: {what}")).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::routing::get;

    /// A handler that panics gets a 500 with the JSON body (and a log line), not a connection
    /// closed without an answer: the layer [`super::super::app`] puts around every route.
    #[tokio::test]
    async fn a_panicking_handler_is_a_json_500() {
        let app: axum::Router = axum::Router::new()
            .route(
                "/boom",
                get(|| async {
                    let v: Vec<u8> = Vec::new();
                    // An index out of bounds, as a bug in a handler would be.
                    format!("{}", std::hint::black_box(&v)[3])
                }),
            )
            .layer(tower_http::catch_panic::CatchPanicLayer::custom(
                panic_response,
            ));
        let r = tower::ServiceExt::oneshot(
            app,
            axum::http::Request::get("/boom")
                .body(axum::body::Body::empty())
                .expect("request"),
        )
        .await
        .expect("an answer");
        assert_eq!(r.status(), StatusCode::INTERNAL_SERVER_ERROR);
        let body = axum::body::to_bytes(r.into_body(), 4096)
            .await
            .expect("body");
        let v: serde_json::Value = serde_json::from_slice(&body).expect("JSON");
        assert_eq!(v["error"], "internal");
        assert_eq!(v["detail"], "internal error; see the server log");
    }
}
