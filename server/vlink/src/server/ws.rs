//! WebSockets: `/ws/state` (joints and workflow, JSON: each joint state as it comes, at most
//! 100 Hz and at least 25 Hz) and `/ws/camera` (each frame's
//! overlay as JSON text, then its JPEG as binary). Authenticated (cookie, bearer or `?token=`)
//! and Origin-checked. A slow client gets the newest frame: the camera is a broadcast that skips
//! ahead when a reader lags, never a growing queue.
//!
//! Each socket is pinged every [`PING_SECS`] and dropped when nothing has come back for
//! [`DEAD_SECS`]; it closes within a second of its session ending (logout or expiry).

use super::auth::{authenticate, ws_token_of, Auth};
use super::error::AppError;
use super::state::AppState;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::response::Response;
use futures_util::stream::SplitStream;
use futures_util::{SinkExt, StreamExt};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::broadcast::error::RecvError;

/// A ping this often.
pub const PING_SECS: u64 = 10;
/// Dropped when the client has sent nothing (not even a pong) for this long.
pub const DEAD_SECS: u64 = 30;

/// A WebSocket's caller: logged in, from an allowed Origin.
pub struct WsAuth(pub Auth);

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
            if !super::guard::origin_allowed(state, &parts.headers, origin) {
                return Err(AppError::forbidden(format!(
                    "Origin {origin} may not open this socket"
                )));
            }
        }
        let token = ws_token_of(parts).ok_or_else(AppError::unauthorized)?;
        Ok(WsAuth(authenticate(state, &token, false)?))
    }
}

#[utoipa::path(
    get,
    path = "/ws/state",
    tag = "streams",
    summary = "WebSocket: each joint state as the arm reports it (at most 100 Hz, at least 25 Hz) and the workflow (JSON text)",
    params(("token" = Option<String>, Query, description = "the session token, for browsers (which cannot give a WebSocket headers)")),
    responses((status = 101, description = "switching to the WebSocket protocol"), (status = "4XX", description = "refused: {error, detail}", body = super::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = []), ("token" = [])),
)]
pub async fn state_ws(
    State(state): State<Arc<AppState>>,
    WsAuth(who): WsAuth,
    ws: WebSocketUpgrade,
) -> Response {
    ws.on_upgrade(move |socket| stream_state(socket, state, who.token_digest))
}

/// What a socket's housekeeping asks for.
pub(crate) enum Due {
    /// Send a ping.
    Ping,
    /// End the socket.
    End(End),
}

/// Why a socket's loop ends.
pub(crate) enum End {
    /// The client went or broke.
    Gone,
    /// Its session ended: tell it.
    SessionEnded,
}

/// The housekeeping every socket does besides its stream: pings, the client's silence, its
/// session. Returns `Some(end)` when the socket must end.
pub(crate) struct Keeper {
    ping: tokio::time::Interval,
    check: tokio::time::Interval,
    last_heard: Instant,
    digest: String,
}

impl Keeper {
    pub(crate) fn new(digest: String) -> Self {
        let mut ping = tokio::time::interval(Duration::from_secs(PING_SECS));
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut check = tokio::time::interval(Duration::from_secs(1));
        check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Self {
            ping,
            check,
            last_heard: Instant::now(),
            digest,
        }
    }

    /// A message (or its absence) from the client.
    pub(crate) fn heard(&mut self, msg: Option<Result<Message, axum::Error>>) -> Option<End> {
        match msg {
            Some(Ok(Message::Close(_))) | None | Some(Err(_)) => Some(End::Gone),
            Some(Ok(_)) => {
                self.last_heard = Instant::now();
                None
            }
        }
    }

    /// Waits until the socket is due a ping, or must end (silent too long, or its session
    /// over). Cancel-safe: a `select!` arm beside the socket's stream.
    pub(crate) async fn due(&mut self, state: &AppState) -> Due {
        loop {
            tokio::select! {
                _ = self.ping.tick() => {
                    return if self.dead() { Due::End(End::Gone) } else { Due::Ping };
                }
                _ = self.check.tick() => {
                    if self.session_ended(state) {
                        return Due::End(End::SessionEnded);
                    }
                }
            }
        }
    }

    fn session_ended(&self, state: &AppState) -> bool {
        !state.sessions.is_live(&self.digest, super::db::now_unix())
    }

    fn dead(&self) -> bool {
        self.last_heard.elapsed() > Duration::from_secs(DEAD_SECS)
    }
}

/// Ends a socket: a Close frame when its session ended.
pub(crate) async fn close(mut tx: futures_util::stream::SplitSink<WebSocket, Message>, end: End) {
    if let End::SessionEnded = end {
        let _ = tx
            .send(Message::Close(Some(CloseFrame {
                code: 4001,
                reason: "the session ended: log in again".into(),
            })))
            .await;
    }
    let _ = tx.close().await;
}

/// Waits for the next client message.
async fn next(rx: &mut SplitStream<WebSocket>) -> Option<Result<Message, axum::Error>> {
    rx.next().await
}

/// Sends what `source` yields, message batch by batch, with the socket's housekeeping (pings,
/// the client's silence, its session) beside it, until either side ends.
async fn serve_socket<S>(socket: WebSocket, state: Arc<AppState>, digest: String, mut source: S)
where
    S: futures_util::Stream<Item = Vec<Message>> + Unpin,
{
    let (mut tx, mut rx) = socket.split();
    let mut keeper = Keeper::new(digest);
    let end = 'serve: loop {
        tokio::select! {
            batch = source.next() => {
                let Some(batch) = batch else { break End::Gone };
                for m in batch {
                    if tx.send(m).await.is_err() {
                        break 'serve End::Gone;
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
            msg = next(&mut rx) => {
                if let Some(end) = keeper.heard(msg) {
                    break end;
                }
            }
        }
    };
    close(tx, end).await;
}

/// Two state documents are at least this far apart, unless the second brings a new reading
/// from the arm's driver (those are sent as they come).
pub const STATE_MIN_GAP: Duration = Duration::from_millis(10);
/// And at most this far: the workflow's changes (and a quiet arm) are sent at 25 Hz.
pub const STATE_MAX_GAP: Duration = Duration::from_millis(40);

/// Waits until the next state document is due after one sent at `last` with the driver's stamp
/// `last_stamp`: at once for a new driver reading; for any other change of the arm's state
/// (its progress, the simulated arm's 100 Hz), not before [`STATE_MIN_GAP`]; at the latest at
/// [`STATE_MAX_GAP`].
async fn next_due(
    arm: &mut tokio::sync::watch::Receiver<super::rig::JointState>,
    last: Instant,
    last_stamp: Option<f64>,
) {
    let mut changed = arm.has_changed().unwrap_or(false);
    loop {
        if changed {
            let stamp = arm.borrow().driver_stamp_unix;
            if (stamp.is_some() && stamp != last_stamp) || last.elapsed() >= STATE_MIN_GAP {
                return;
            }
            tokio::select! {
                _ = tokio::time::sleep_until((last + STATE_MIN_GAP).into()) => return,
                r = arm.changed() => if r.is_err() { return },
            }
            continue;
        }
        match tokio::time::timeout_at((last + STATE_MAX_GAP).into(), arm.changed()).await {
            Err(_) => return,
            Ok(Err(_)) => {
                // The arm's thread ended: a document every maximum gap still tells the workflow.
                tokio::time::sleep(STATE_MAX_GAP).await;
                return;
            }
            Ok(Ok(())) => changed = true,
        }
    }
}

/// The state document's text.
fn state_text(state: &AppState) -> Arc<str> {
    Arc::from(serde_json::to_string(&super::api::state_doc(state)).unwrap_or_default())
}

/// Makes the state document once for every `/ws/state` socket, as each joint state comes from
/// the arm (see [`next_due`]), into [`AppState::state_feed`]; nothing while no socket reads it.
pub async fn feed_state(state: Arc<AppState>) {
    let mut arm = state.cell.arm.state();
    let mut last = (Instant::now(), None);
    loop {
        next_due(&mut arm, last.0, last.1).await;
        let stamp = arm.borrow_and_update().driver_stamp_unix;
        last = (Instant::now(), stamp);
        if state.state_feed.receiver_count() > 0 {
            state.state_feed.send_replace(state_text(&state));
        }
    }
}

/// The state document at once, then the newest the feed made each time it makes one (a slow
/// client skips to the newest: the feed is a watch, never a queue).
async fn stream_state(socket: WebSocket, state: Arc<AppState>, digest: String) {
    let mut feed = state.state_feed.subscribe();
    feed.mark_unchanged();
    let first = state_text(&state);
    let source =
        futures_util::stream::unfold((feed, Some(first)), |(mut feed, first)| async move {
            let text = match first {
                Some(t) => t,
                None => {
                    feed.changed().await.ok()?;
                    feed.borrow_and_update().clone()
                }
            };
            Some((vec![Message::Text(text.as_ref().into())], (feed, None)))
        });
    serve_socket(socket, state, digest, Box::pin(source)).await;
}

#[utoipa::path(
    get,
    path = "/ws/camera",
    tag = "streams",
    summary = "WebSocket: each frame's overlay (JSON text) then its JPEG (binary)",
    params(("token" = Option<String>, Query, description = "the session token, for browsers (which cannot give a WebSocket headers)")),
    responses((status = 101, description = "switching to the WebSocket protocol"), (status = "4XX", description = "refused: {error, detail}", body = super::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = []), ("token" = [])),
)]
pub async fn camera_ws(
    State(state): State<Arc<AppState>>,
    WsAuth(who): WsAuth,
    ws: WebSocketUpgrade,
) -> Response {
    ws.on_upgrade(move |socket| stream_camera(socket, state, who.token_digest))
}

/// Each frame's overlay, then its JPEG; a lagging reader skips ahead to the newest frame.
async fn stream_camera(socket: WebSocket, state: Arc<AppState>, digest: String) {
    let frames = state.cell.camera.frames();
    let source = futures_util::stream::unfold(frames, |mut frames| async move {
        loop {
            match frames.recv().await {
                Ok(f) => {
                    let batch = vec![
                        Message::Text(f.overlay.to_string().into()),
                        Message::Binary(f.jpeg.as_ref().clone().into()),
                    ];
                    return Some((batch, frames));
                }
                Err(RecvError::Lagged(_)) => continue,
                Err(RecvError::Closed) => return None,
            }
        }
    });
    serve_socket(socket, state, digest, Box::pin(source)).await;
}
