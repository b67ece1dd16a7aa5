//! Sessions: log in (throttled), who am I, log out.

use super::answers::{LoginAnswer, SessionAnswer};
use super::common::{entry, S};
use crate::server::auth::{hash_password, new_token, verify_password, Auth, Role, COOKIE};
use crate::server::db::AuditEntry;
use crate::server::error::{ApiJson, AppError};
use crate::server::state::AppState;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use std::sync::Arc;

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Login {
    /// The user's name.
    user: String,
    /// The password.
    password: String,
}

/// A hash to verify against when the user does not exist, so that an unknown name costs as much
/// as a wrong password (no telling names apart by the time they take).
fn dummy_hash() -> &'static str {
    static HASH: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HASH.get_or_init(|| hash_password("not a password of anyone's").unwrap_or_default())
}

/// User names are at most this long (`vlink user add`).
const MAX_USER_NAME: usize = 64;

#[utoipa::path(
    post,
    path = "/api/session",
    tag = "session",
    summary = "Log in: sets the session cookie and returns a bearer token; failed logins are throttled (429 with Retry-After)",
    request_body = Login,
    responses((status = 200, description = "logged in", body = super::answers::LoginAnswer), (status = 429, description = "too many failed logins: see Retry-After", body = crate::server::error::ErrorBody, headers(("Retry-After" = u64, description = "seconds to wait"))), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
)]
pub async fn login(
    State(state): S,
    crate::server::auth::ClientAddr(address): crate::server::auth::ClientAddr,
    ApiJson(body): ApiJson<Login>,
) -> Result<Response, AppError> {
    login_from(state, address, body).await
}

async fn login_from(
    state: Arc<AppState>,
    address: std::net::IpAddr,
    body: Login,
) -> Result<Response, AppError> {
    let refused = || {
        AppError::new(
            StatusCode::UNAUTHORIZED,
            "bad_credentials",
            "unknown user or wrong password",
        )
    };
    let now = crate::server::db::now_unix();
    // Throttled before any work: a locked-out client costs no hashing.
    if let Err(secs) = state.throttle.check(&body.user, address, now) {
        return Err(AppError::too_many(
            format!("too many failed logins from this address: try again in {secs} s"),
            secs,
        ));
    }
    if body.user.len() > MAX_USER_NAME || body.password.len() > 1024 {
        state.throttle.failed(&body.user, address, now);
        return Err(refused());
    }
    let user = state.db.user(&body.user)?;
    let (role, hash) = match &user {
        Some((r, h)) => (r.clone(), Some(h.clone())),
        None => (String::new(), None),
    };
    // Off the async runtime, one at a time (the dummy hash too: the first one is made there).
    let permit = state.hashing.acquire().await.map_err(AppError::internal)?;
    let password = body.password.clone();
    let ok = tokio::task::spawn_blocking(move || match &hash {
        Some(h) => verify_password(&password, h),
        None => verify_password(&password, dummy_hash()),
    })
    .await?;
    drop(permit);
    if !ok || user.is_none() {
        state
            .throttle
            .failed(&body.user, address, crate::server::db::now_unix());
        return Err(refused());
    }
    state.throttle.succeeded(&body.user, address);
    let role_parsed = Role::parse(&role).ok_or_else(|| {
        AppError::internal(format!("user {} has an unknown role {role}", body.user))
    })?;
    let token = new_token().map_err(AppError::internal)?;
    let digest = crate::server::db::token_digest(&token);
    let now = crate::server::db::now_unix();
    state.db.add_session(
        &digest,
        &body.user,
        now,
        &AuditEntry {
            user: body.user.clone(),
            role: role.clone(),
            action: "login".into(),
            detail: String::new(),
            plan_hash: None,
        },
    )?;
    state
        .sessions
        .insert(&digest, &body.user, role_parsed, now, now);
    let cookie = format!("{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/");
    Ok((
        [(header::SET_COOKIE, cookie)],
        Json(LoginAnswer {
            token,
            user: body.user,
            role,
        }),
    )
        .into_response())
}

#[utoipa::path(
    get,
    path = "/api/session",
    tag = "session",
    summary = "Who this session is: {user, role}, nulls without a session",
    responses((status = 200, description = "the session's user, or nulls", body = super::answers::SessionAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
)]
/// Who this session is: `{"user", "role"}`, or `{"user": null, "role": null}` without a valid
/// session (the console asks on load; an answer, not a 401, for a page that is not logged in yet).
pub async fn whoami(
    State(state): S,
    req: axum::extract::Request,
) -> Result<Json<SessionAnswer>, AppError> {
    let (parts, _) = req.into_parts();
    let who = crate::server::auth::token_of(&parts)
        .and_then(|t| crate::server::auth::authenticate(&state, &t, false).ok());
    Ok(Json(SessionAnswer {
        user: who.as_ref().map(|a| a.user.clone()),
        role: who.map(|a| a.role.name().to_string()),
    }))
}

#[utoipa::path(
    delete,
    path = "/api/session",
    tag = "session",
    summary = "Log out: ends the session and closes its WebSockets",
    responses((status = 204, description = "logged out"), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn logout(State(state): S, who: Auth) -> Result<Response, AppError> {
    state
        .db
        .drop_session(&who.token_digest, Some(&entry(&who, "logout", "", None)))?;
    // Its open WebSockets see it gone within a second and close (ws.rs).
    state.sessions.remove(&who.token_digest);
    let cookie = format!("{COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0");
    Ok(([(header::SET_COOKIE, cookie)], StatusCode::NO_CONTENT).into_response())
}
