//! Users, roles, password hashes (argon2) and sessions (cookie or bearer token).

use super::error::AppError;
use super::AppState;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use std::sync::Arc;

/// What a user may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Watch.
    Viewer,
    /// Confirm, accept, approve, execute.
    Technician,
    /// Stage faults and scenarios (simulation only).
    Trainer,
}

impl Role {
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "viewer" => Some(Role::Viewer),
            "technician" => Some(Role::Technician),
            "trainer" => Some(Role::Trainer),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Role::Viewer => "viewer",
            Role::Technician => "technician",
            Role::Trainer => "trainer",
        }
    }
}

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
    pub token: String,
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

/// The session token of a request: `Authorization: Bearer`, the session cookie, or (for
/// WebSockets, which browsers cannot give headers) a `token` query parameter.
pub fn token_of(parts: &Parts) -> Option<String> {
    if let Some(v) = parts
        .headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    {
        if let Some(t) = v.strip_prefix("Bearer ") {
            return Some(t.trim().to_string());
        }
    }
    for c in parts.headers.get_all(axum::http::header::COOKIE) {
        if let Ok(s) = c.to_str() {
            for kv in s.split(';') {
                if let Some(t) = kv.trim().strip_prefix(&format!("{COOKIE}=")) {
                    return Some(t.to_string());
                }
            }
        }
    }
    parts.uri.query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("token=").map(str::to_string))
    })
}

impl FromRequestParts<Arc<AppState>> for Auth {
    type Rejection = AppError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Self, Self::Rejection> {
        let token = token_of(parts).ok_or_else(AppError::unauthorized)?;
        let (user, role) = state
            .db
            .session(&token)
            .map_err(AppError::internal)?
            .ok_or_else(AppError::unauthorized)?;
        let role = Role::parse(&role)
            .ok_or_else(|| AppError::internal(format!("user {user} has an unknown role {role}")))?;
        Ok(Auth { user, role, token })
    }
}
