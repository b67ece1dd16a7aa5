//! WebSockets: `/ws/state` (joints and workflow, JSON, 25 Hz) and `/ws/camera` (each frame's
//! overlay as JSON text, then its JPEG as binary). Authenticated (cookie, bearer or `?token=`)
//! and Origin-checked. A slow client gets the newest frame: the camera is a broadcast that skips
//! ahead when a reader lags, never a growing queue.

use super::auth::{token_of, Auth, Role};
use super::error::AppError;
use super::AppState;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::response::Response;
use futures_util::{SinkExt, StreamExt};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;

/// A WebSocket's caller: logged in, from an allowed Origin.
pub struct WsAuth(#[allow(dead_code)] pub Auth);

impl FromRequestParts<Arc<AppState>> for WsAuth {
    type Rejection = AppError;

    async fn from_request_parts(
        parts: &mut Parts,
        state: &Arc<AppState>,
    ) -> Result<Self, Self::Rejection> {
        if let Some(origin) = parts
            .headers
            .get(axum::http::header::ORIGIN)
            .and_then(|v| v.to_str().ok())
        {
            let host = parts
                .headers
                .get(axum::http::header::HOST)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("");
            let same = origin
                .strip_prefix("http://")
                .or_else(|| origin.strip_prefix("https://"))
                == Some(host);
            if !same && !state.config.allowed_origins.iter().any(|o| o == origin) {
                return Err(AppError::forbidden(format!(
                    "Origin {origin} may not open this socket"
                )));
            }
        }
        let token = token_of(parts).ok_or_else(AppError::unauthorized)?;
        let (user, role) = state
            .db
            .session(&token)
            .map_err(AppError::internal)?
            .ok_or_else(AppError::unauthorized)?;
        let role = Role::parse(&role).ok_or_else(|| AppError::internal("unknown role"))?;
        Ok(WsAuth(Auth { user, role, token }))
    }
}

pub async fn state_ws(
    State(state): State<Arc<AppState>>,
    _who: WsAuth,
    ws: WebSocketUpgrade,
) -> Response {
    ws.on_upgrade(move |socket| stream_state(socket, state))
}

async fn stream_state(socket: WebSocket, state: Arc<AppState>) {
    let (mut tx, mut rx) = socket.split();
    let mut tick = tokio::time::interval(Duration::from_millis(40));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let text = super::api::state_json(&state).to_string();
                if tx.send(Message::Text(text.into())).await.is_err() {
                    return;
                }
            }
            msg = rx.next() => {
                match msg {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    _ => {}
                }
            }
        }
    }
}

pub async fn camera_ws(
    State(state): State<Arc<AppState>>,
    _who: WsAuth,
    ws: WebSocketUpgrade,
) -> Response {
    ws.on_upgrade(move |socket| stream_camera(socket, state))
}

async fn stream_camera(socket: WebSocket, state: Arc<AppState>) {
    let (mut tx, mut rx) = socket.split();
    let mut frames = state.cell.camera.subscribe();
    loop {
        tokio::select! {
            f = frames.recv() => {
                let f = match f {
                    Ok(f) => f,
                    Err(RecvError::Lagged(_)) => continue, // skip ahead to the newest frame
                    Err(RecvError::Closed) => return,
                };
                if tx.send(Message::Text(f.overlay.to_string().into())).await.is_err() {
                    return;
                }
                if tx.send(Message::Binary(f.jpeg.as_ref().clone().into())).await.is_err() {
                    return;
                }
            }
            msg = rx.next() => {
                match msg {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                    _ => {}
                }
            }
        }
    }
}
