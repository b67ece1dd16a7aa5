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
}

impl AppError {
    pub fn new(status: StatusCode, code: &'static str, detail: impl Into<String>) -> Self {
        Self {
            status,
            code,
            detail: detail.into(),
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
        (
            self.status,
            axum::Json(serde_json::json!({ "error": self.code, "detail": detail })),
        )
            .into_response()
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
