//! The live Foxglove endpoint (`--foxglove-addr`): an axum listener of its own that
//! authenticates each client with a session token and relays its WebSocket, message for
//! message, to the Foxglove SDK's server on 127.0.0.1.
//!
//! - The token comes as `?token=` (what Foxglove's and Lichtblick's connection dialogs can give)
//!   or `Authorization: Bearer`; no cookie, so a web page cannot ride a logged-in browser's
//!   session, and any Origin may connect (the Foxglove web app's is its own).
//! - The client must ask for the Foxglove subprotocol (`foxglove.sdk.v1`, or
//!   `foxglove.websocket.v1` as older clients do).
//! - The socket is pinged, dropped when silent, and closed (4001) within a second of its session
//!   ending, as the console's are.

use super::SUBPROTOCOLS;
use crate::server::auth::{authenticate, bearer_of};
use crate::server::error::AppError;
use crate::server::state::AppState;
use crate::server::ws::{close, Due, End, Keeper};
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::request::Parts;
use axum::response::Response;
use futures_util::{SinkExt, StreamExt};
use std::sync::Arc;
use tokio_tungstenite::tungstenite;

/// The endpoint's router: every path is the relay.
pub fn router(state: Arc<AppState>) -> axum::Router {
    axum::Router::new()
        .fallback(relay)
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            crate::server::guard::panic_response,
        ))
        .with_state(state)
}

fn query_token(parts: &Parts) -> Option<String> {
    parts.uri.query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("token=").map(str::to_string))
    })
}

async fn relay(
    State(state): State<Arc<AppState>>,
    parts: Parts,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, AppError> {
    let token = query_token(&parts)
        .or_else(|| bearer_of(&parts))
        .ok_or_else(|| {
            AppError::new(
                axum::http::StatusCode::UNAUTHORIZED,
                "unauthorized",
                "the Foxglove endpoint needs a session token: ws://HOST:PORT/?token=TOKEN (POST /api/session gives one)",
            )
        })?;
    let who = authenticate(&state, &token, false)?;
    let ws = ws.map_err(|e| {
        AppError::bad_request(
            "not_websocket",
            format!(
                "this is the Foxglove WebSocket endpoint: connect with Foxglove or Lichtblick ({})",
                e.body_text()
            ),
        )
    })?;
    let offered: Vec<String> = parts
        .headers
        .get_all(axum::http::header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(',').map(|p| p.trim().to_string()))
        .collect();
    if !offered.iter().any(|p| SUBPROTOCOLS.contains(&p.as_str())) {
        return Err(AppError::bad_request(
            "no_subprotocol",
            format!(
                "a Foxglove client asks for the {} or {} subprotocol",
                SUBPROTOCOLS[0], SUBPROTOCOLS[1]
            ),
        ));
    }
    let Some(internal) = *state.foxglove.internal.borrow() else {
        return Err(AppError::new(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            "the Foxglove endpoint is starting or did not start (see the server's log): try again",
        ));
    };
    Ok(ws
        // A Foxglove client sends only small control messages (subscribe, fetch an asset).
        .max_message_size(1 << 20)
        .max_frame_size(1 << 20)
        .protocols(SUBPROTOCOLS)
        .on_upgrade(move |socket| pump(socket, state, who.token_digest, internal)))
}

/// Relays between the client and the SDK's server until either ends or the session does.
async fn pump(
    socket: WebSocket,
    state: Arc<AppState>,
    digest: String,
    internal: std::net::SocketAddr,
) {
    use tungstenite::client::IntoClientRequest;
    let (mut tx, mut rx) = socket.split();
    let inner = async {
        let mut req = format!("ws://{internal}/").into_client_request().ok()?;
        req.headers_mut().insert(
            axum::http::header::SEC_WEBSOCKET_PROTOCOL,
            axum::http::HeaderValue::from_static(SUBPROTOCOLS[0]),
        );
        tokio_tungstenite::connect_async(req).await.ok()
    }
    .await;
    let Some((inner, _)) = inner else {
        tracing::warn!("the Foxglove relay could not reach the SDK's server");
        let _ = tx.close().await;
        return;
    };
    let (mut up, mut down) = inner.split();
    let mut keeper = Keeper::new(digest);
    let end = loop {
        tokio::select! {
            m = down.next() => {
                let out = match m {
                    Some(Ok(tungstenite::Message::Text(t))) => Message::Text(t.as_str().into()),
                    Some(Ok(tungstenite::Message::Binary(b))) => Message::Binary(b),
                    Some(Ok(tungstenite::Message::Close(_))) | None | Some(Err(_)) => break End::Gone,
                    Some(Ok(_)) => continue,
                };
                if tx.send(out).await.is_err() {
                    break End::Gone;
                }
            }
            m = rx.next() => {
                let forward = match &m {
                    Some(Ok(Message::Text(t))) => Some(tungstenite::Message::Text(t.as_str().into())),
                    Some(Ok(Message::Binary(b))) => Some(tungstenite::Message::Binary(b.clone())),
                    _ => None,
                };
                if let Some(end) = keeper.heard(m) {
                    break end;
                }
                if let Some(f) = forward {
                    if up.send(f).await.is_err() {
                        break End::Gone;
                    }
                }
            }
            due = keeper.due(&state) => match due {
                Due::Ping => {
                    if tx.send(Message::Ping(Vec::new().into())).await.is_err() {
                        break End::Gone;
                    }
                }
                Due::End(end) => break end,
            },
        }
    };
    let _ = up.close().await;
    close(tx, end).await;
}
