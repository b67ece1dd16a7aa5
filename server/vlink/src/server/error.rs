//! One error type for the API: a status and a JSON body `{"error": code, "detail": text}`.
//! 5xx details are logged once and never sent.

use axum::extract::rejection::JsonRejection;
use axum::extract::{FromRequest, Request};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;

/// An API error.
#[derive(Debug)]
pub struct AppError {
    /// HTTP status.
    pub status: StatusCode,
    /// A stable machine code such as `not_found`.
    pub code: &'static str,
    /// What went wrong, for people.
    pub detail: String,
    /// For a 429: when to try again (the `Retry-After` header, seconds).
    pub retry_after_secs: Option<u64>,
}

impl AppError {
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> Self {
        Self {
            status,
            code,
            detail: detail.into(),
            retry_after_secs: None,
        }
    }
    /// 429: too many failed attempts; try again in `secs`.
    pub fn too_many(detail: impl Into<String>, secs: u64) -> Self {
        Self {
            retry_after_secs: Some(secs),
            ..Self::new(StatusCode::TOO_MANY_REQUESTS, "too_many_attempts", detail)
        }
    }
    pub fn bad_request(code: &'static str, detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, code, detail)
    }
    pub fn conflict(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, "refused", detail)
    }
    pub fn not_found(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", detail)
    }
    pub fn forbidden(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::FORBIDDEN, "forbidden", detail)
    }
    pub fn unauthorized() -> Self {
        Self::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "log in first (POST /api/session)",
        )
    }
    pub fn internal(detail: impl std::fmt::Display) -> Self {
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            detail.to_string(),
        )
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let detail = if self.status.is_server_error() {
            tracing::error!(code = self.code, detail = %self.detail, "internal error");
            "internal error; see the server log".to_string()
        } else {
            self.detail
        };
        let mut r = (
            self.status,
            axum::Json(serde_json::json!({ "error": self.code, "detail": detail })),
        )
            .into_response();
        if let Some(secs) = self.retry_after_secs {
            r.headers_mut()
                .insert(axum::http::header::RETRY_AFTER, secs.into());
        }
        r
    }
}

impl From<super::db::DbError> for AppError {
    fn from(e: super::db::DbError) -> Self {
        AppError::internal(e)
    }
}

/// A path parameter whose rejection (not UTF-8, not the expected type) is an [`AppError`]:
/// 400 `bad_path`.
pub struct ApiPath<T>(pub T);

impl<S, T> axum::extract::FromRequestParts<S> for ApiPath<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = AppError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Self::Rejection> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(ApiPath(v)),
            Err(e) => Err(AppError::bad_request("bad_path", e.body_text())),
        }
    }
}

/// The code of an error response some layer other than a handler made (a body over the limit,
/// a method a path does not have, a malformed upgrade): by its status.
pub fn code_for(status: StatusCode) -> &'static str {
    match status.as_u16() {
        400 => "bad_request",
        401 => "unauthorized",
        403 => "forbidden",
        404 => "not_found",
        405 => "method_not_allowed",
        408 => "timeout",
        413 => "too_large",
        415 => "content_type",
        422 => "invalid_body",
        426 => "upgrade_required",
        429 => "too_many_attempts",
        s if s >= 500 => "internal",
        _ => "error",
    }
}

/// A JSON body whose rejection (malformed, wrong type, too large) is an [`AppError`].
pub struct ApiJson<T>(pub T);

impl<S, T> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = AppError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match axum::Json::<T>::from_request(req, state).await {
            Ok(axum::Json(v)) => Ok(ApiJson(v)),
            Err(rejection) => Err(match rejection {
                JsonRejection::JsonSyntaxError(e) => {
                    AppError::bad_request("malformed_json", e.body_text())
                }
                JsonRejection::JsonDataError(e) => {
                    AppError::bad_request("invalid_body", e.body_text())
                }
                JsonRejection::MissingJsonContentType(e) => AppError::new(
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "content_type",
                    e.body_text(),
                ),
                JsonRejection::BytesRejection(e) => {
                    AppError::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", e.body_text())
                }
                other => AppError::bad_request("invalid_body", other.body_text()),
            }),
        }
    }
}

/// Checks that numbers are finite, naming the field.
pub fn finite(name: &str, values: &[f64]) -> Result<(), AppError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(AppError::bad_request(
            "not_finite",
            format!("{name} must be finite numbers"),
        ))
    }
}

/// Every error's body.
#[derive(serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// A stable machine code such as `not_found`, `out_of_range`, `too_many_attempts`.
    pub error: String,
    /// What went wrong, for people (for a 5xx: only that it was internal; the log has the rest).
    pub detail: String,
}

/// A value that did not serialise: the server's fault (500, logged).
impl From<serde_json::Error> for AppError {
    fn from(e: serde_json::Error) -> Self {
        AppError::internal(e)
    }
}

/// A blocking task that panicked or was cancelled: the server's fault (500, logged).
impl From<tokio::task::JoinError> for AppError {
    fn from(e: tokio::task::JoinError) -> Self {
        AppError::internal(e)
    }
}

/// A file the server writes that could not be (a recording, say): the server's fault (500).
impl From<std::io::Error> for AppError {
    fn from(e: std::io::Error) -> Self {
        AppError::internal(e)
    }
}
