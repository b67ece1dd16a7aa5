//! Users, roles, password hashes (argon2) and sessions (cookie or bearer token).

use super::error::AppError;
use super::state::AppState;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use std::sync::Arc;

pub use super::roles::Role;

pub const COOKIE: &str = "vlink_session";

pub fn hash_password(password: &str) -> Result<String, String> {
    let mut bytes = [0u8; 16];
    getrandom::getrandom(&mut bytes).map_err(|e| e.to_string())?;
    let salt = SaltString::encode_b64(&bytes).map_err(|e| e.to_string())?;
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(|e| e.to_string())
}

pub fn verify_password(password: &str, hash: &str) -> bool {
    PasswordHash::new(hash).is_ok_and(|h| {
        Argon2::default()
            .verify_password(password.as_bytes(), &h)
            .is_ok()
    })
}

pub fn new_token() -> Result<String, String> {
    let mut bytes = [0u8; 32];
    getrandom::getrandom(&mut bytes).map_err(|e| e.to_string())?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// The logged-in user of a request.
#[derive(Debug, Clone)]
pub struct Auth {
    pub user: String,
    pub role: Role,
    /// The SHA-256 of its session token (the token itself is kept nowhere).
    pub token_digest: String,
}

impl Auth {
    /// Refuses unless the user has one of `roles`.
    pub fn require(&self, roles: &[Role], what: &str) -> Result<(), AppError> {
        if roles.contains(&self.role) {
            Ok(())
        } else {
            let names: Vec<&str> = roles.iter().map(|r| r.name()).collect();
            Err(AppError::forbidden(format!(
                "{what} needs the role {}; {} is a {}",
                names.join(" or "),
                self.user,
                self.role.name()
            )))
        }
    }
}

/// The bearer token of a request's `Authorization` header.
pub fn bearer_of(parts: &Parts) -> Option<String> {
    let v = parts
        .headers
        .get(axum::http::header::AUTHORIZATION)?
        .to_str()
        .ok()?;
    v.strip_prefix("Bearer ").map(|t| t.trim().to_string())
}

/// The session cookie of a request.
pub fn cookie_of(headers: &axum::http::HeaderMap) -> Option<String> {
    for c in headers.get_all(axum::http::header::COOKIE) {
        if let Ok(s) = c.to_str() {
            for kv in s.split(';') {
                if let Some(t) = kv.trim().strip_prefix(&format!("{COOKIE}=")) {
                    return Some(t.to_string());
                }
            }
        }
    }
    None
}

/// The session token of a REST request: `Authorization: Bearer`, else the session cookie. A
/// `token` query parameter is not read here (it would end up in logs and histories): only the
/// WebSocket upgrade takes one ([`ws_token_of`]).
pub fn token_of(parts: &Parts) -> Option<String> {
    bearer_of(parts).or_else(|| cookie_of(&parts.headers))
}

/// The session token of a WebSocket upgrade: as [`token_of`], or a `token` query parameter
/// (browsers cannot give a WebSocket headers).
pub fn ws_token_of(parts: &Parts) -> Option<String> {
    token_of(parts).or_else(|| {
        parts.uri.query().and_then(|q| {
            q.split('&')
                .find_map(|kv| kv.strip_prefix("token=").map(str::to_string))
        })
    })
}

/// The client's address (the peer of its connection; unspecified when the router runs without
/// a connection, as in-process tests do).
pub fn client_address(parts: &Parts) -> std::net::IpAddr {
    parts
        .extensions
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map(|c| c.0.ip())
        .unwrap_or(std::net::IpAddr::V4(std::net::Ipv4Addr::UNSPECIFIED))
}

/// The client's address, as an extractor (never refuses).
pub struct ClientAddr(pub std::net::IpAddr);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(ClientAddr(client_address(parts)))
    }
}

/// Looks a token up in the live sessions; `touch` when the request counts as activity.
pub fn authenticate(state: &AppState, token: &str, touch: bool) -> Result<Auth, AppError> {
    let digest = super::db::token_digest(token);
    let now = super::db::now_unix();
    match state.sessions.find(&digest, now, touch) {
        Ok(found) => {
            if let Some(t) = found.persist_seen {
                // Written off the request's path: a busy database never slows a request (the
                // e-stop included); losing it costs at most a minute of idleness.
                let db = state.db.clone();
                let d = digest.clone();
                tokio::task::spawn_blocking(move || {
                    if let Err(e) = db.touch_session(&d, t) {
                        tracing::warn!(error = %e, "could not record a session's activity");
                    }
                });
            }
            Ok(Auth {
                user: found.user,
                role: found.role,
                token_digest: digest,
            })
        }
        Err(super::sessions::NoSession::Expired) => Err(AppError::new(
            axum::http::StatusCode::UNAUTHORIZED,
            "unauthorized",
            "your session expired: log in again (POST /api/session)",
        )),
        Err(super::sessions::NoSession::Unknown) => Err(AppError::unauthorized()),
    }
}

impl FromRequestParts<Arc<AppState>> for Auth {
    type Rejection = AppError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Self, Self::Rejection> {
        let token = token_of(parts).ok_or_else(AppError::unauthorized)?;
        authenticate(state, &token, true)
    }
}
