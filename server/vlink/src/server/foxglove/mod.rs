//! The cell in Foxglove's terms: one Foxglove context whose channels carry the camera, its
//! overlay, the joint states, the frame tree, the plan preview and the workflow's events, on
//! Foxglove's well-known schemas (docs/RECORDINGS.md has the list). Two kinds of sinks read it:
//!
//! - the live endpoint (`--foxglove-addr`): the Foxglove SDK's WebSocket server, on 127.0.0.1
//!   and an ephemeral port only, behind an authenticated relay in axum ([`relay`]). The SDK's
//!   server has no way to authenticate a client, so nobody reaches it but the relay (and the
//!   machine's own processes: it serves data only, no client publishing, services or
//!   parameters);
//! - a recording of each execution (calibration runs and look motions included): an MCAP
//!   writer on the same context from the moment the arm starts a plan to a second after it
//!   ends, kept as `recordings/<plan id>/recording.mcap` ([`recorder`]).
//!
//! Everything here runs on threads of its own (the publisher, and a one-worker runtime for the
//! SDK's server): reading the cell's streams (a camera broadcast that skips ahead, watches of
//! the newest state), never a queue the cell waits on. The console's own streams are not slowed
//! by it, and the e-stop never waits for it.

pub mod recorder;
pub mod relay;
mod scene;

use super::state::AppState;
use foxglove::messages::{
    CameraCalibration, CompressedImage, FrameTransforms, ImageAnnotations, Log, SceneUpdate,
};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::broadcast::error::RecvError;
use vlink_vision::recording as rec;

/// The subprotocol the SDK's server speaks, and the older name Lichtblick and older Foxglove
/// clients ask for (the same messages).
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// The URDF, as Foxglove's 3D panel asks for it (its URDF layer, this URL).
pub const URDF_ASSET: &str = "package://vlink/robot.urdf";

/// The channels, by topic.
pub struct Channels {
    pub image: foxglove::Channel<CompressedImage>,
    pub calibration: foxglove::Channel<CameraCalibration>,
    pub annotations: foxglove::Channel<ImageAnnotations>,
    pub tf: foxglove::Channel<FrameTransforms>,
    pub joints: Arc<foxglove::RawChannel>,
    pub plan: foxglove::Channel<SceneUpdate>,
    pub log: foxglove::Channel<Log>,
}

/// The server's Foxglove context, its channels and, when the live endpoint is on, where the
/// SDK's server listens (set once it does).
pub struct Foxglove {
    pub ctx: Arc<foxglove::Context>,
    pub channels: Channels,
    /// The SDK's server's address (127.0.0.1), once it listens; None while it starts, and for
    /// ever when the endpoint is off.
    pub internal: tokio::sync::watch::Sender<Option<SocketAddr>>,
    /// Recordings being written, and the retention limit.
    pub recorder: recorder::Recorder,
}

impl Foxglove {
    /// The context and its channels (no sink yet: nothing is encoded until one subscribes).
    pub fn new(recordings_dir: std::path::PathBuf, max_bytes: u64) -> Result<Self, String> {
        let ctx = foxglove::Context::new();
        let channels = Channels {
            image: ctx
                .channel_builder("/camera/image")
                .build::<CompressedImage>(),
            calibration: ctx
                .channel_builder("/camera/calibration")
                .build::<CameraCalibration>(),
            annotations: ctx
                .channel_builder("/camera/annotations")
                .build::<ImageAnnotations>(),
            tf: ctx.channel_builder("/tf").build::<FrameTransforms>(),
            joints: rec::joints_channel(&ctx).map_err(|e| e.to_string())?,
            plan: ctx.channel_builder("/plan").build::<SceneUpdate>(),
            log: ctx.channel_builder("/events").build::<Log>(),
        };
        Ok(Self {
            ctx,
            channels,
            internal: tokio::sync::watch::channel(None).0,
            recorder: recorder::Recorder::new(recordings_dir, max_bytes),
        })
    }
}

/// Starts the publisher thread (and with `live`, the SDK's WebSocket server on 127.0.0.1 in a
/// runtime of its own).
pub fn start(state: Arc<AppState>, live: bool) -> Result<(), String> {
    std::thread::Builder::new()
        .name("foxglove".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_multi_thread()
                .worker_threads(1)
                .thread_name("foxglove-ws")
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::error!(error = %e, "the Foxglove runtime did not start: no Foxglove streams or execution recordings");
                    return;
                }
            };
            rt.block_on(async move {
                let _server = if live {
                    match start_server(&state).await {
                        Ok(h) => Some(h),
                        Err(e) => {
                            tracing::error!(error = %e, "the Foxglove endpoint did not start");
                            None
                        }
                    }
                } else {
                    None
                };
                publish(state).await;
            });
        })
        .map(|_| ())
        .map_err(|e| format!("cannot start the Foxglove thread: {e}"))
}

/// The SDK's server on 127.0.0.1, an ephemeral port; the relay connects to it.
async fn start_server(state: &Arc<AppState>) -> Result<foxglove::WebSocketServerHandle, String> {
    let urdf = vlink_engine::urdf::to_urdf(&state.robot);
    let handle = foxglove::WebSocketServer::new()
        .name(format!("vlink ({})", state.cell.arm.name()))
        .bind("127.0.0.1", 0)
        .context(&state.foxglove.ctx)
        // A slow client loses its oldest messages, never holds the publisher.
        .message_backlog_size(64)
        .fetch_asset_handler_blocking_fn(move |_client, uri: String| {
            if uri == URDF_ASSET {
                Ok(urdf.clone().into_bytes())
            } else {
                Err(format!(
                    "no asset {uri}: this server has {URDF_ASSET} (the arm's URDF)"
                ))
            }
        })
        .start()
        .await
        .map_err(|e| e.to_string())?;
    let addr = SocketAddr::from(([127, 0, 0, 1], handle.port()));
    tracing::info!(%addr, "the Foxglove SDK's server listens (reached through the relay only)");
    state.foxglove.internal.send_replace(Some(addr));
    Ok(handle)
}

fn now_unix() -> f64 {
    super::db::now_unix()
}

/// How often the things that change rarely (the camera's intrinsics, the calibration's
/// transforms, the plan preview) are sent again for a client that subscribed since.
const REPEAT: Duration = Duration::from_secs(1);
/// The frame tree at most this often (the joint states come at up to 100 Hz).
const TF_GAP: Duration = Duration::from_millis(20);

/// The publisher: the cell's streams onto the channels, and the recordings' starts and ends.
async fn publish(state: Arc<AppState>) {
    let fg = &state.foxglove;
    let ch = &fg.channels;
    let mut frames = state.cell.camera.frames();
    let mut arm = state.cell.arm.state();
    let prediction = state.cell.prediction.subscribe();
    let mut slow = tokio::time::interval(Duration::from_millis(250));
    slow.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut last_tf = Instant::now() - TF_GAP;
    let mut last_repeat = Instant::now() - REPEAT;
    let mut scene = scene::ScenePublisher::default();
    let mut events = Events::default();
    let mut recorder = recorder::Running::default();
    loop {
        tokio::select! {
            f = frames.recv() => match f {
                Ok(frame) => {
                    if ch.image.has_sinks() {
                        ch.image.log(&CompressedImage {
                            timestamp: Some(rec::stamp(frame.overlay["t_unix"].as_f64().unwrap_or_else(now_unix))),
                            frame_id: rec::CAMERA_FRAME.into(),
                            data: frame.jpeg.as_slice().to_vec().into(),
                            format: "jpeg".into(),
                        });
                    }
                    if ch.annotations.has_sinks() {
                        ch.annotations.log(&scene::annotations(&frame.overlay));
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    // Behind the camera: its newest frames are next (a recording says how many
                    // it lost this way).
                    recorder.skipped(n);
                    continue;
                }
                Err(RecvError::Closed) => return,
            },
            changed = arm.changed() => {
                if changed.is_err() {
                    return;
                }
                let js = arm.borrow_and_update().clone();
                let msg = rec::JointsMessage {
                    t_secs: js.t_secs,
                    q_measured_deg: js.q_measured_deg,
                    q_cmd_deg: Some(js.q_cmd_deg),
                    moving: Some(js.moving),
                    estopped: Some(js.estopped),
                    executing: js.executing.as_ref().map(|p| p.plan_id.clone()),
                };
                if ch.joints.has_sinks() {
                    if let Ok(bytes) = serde_json::to_vec(&msg) {
                        ch.joints.log(&bytes);
                    }
                }
                let p = prediction.borrow().clone();
                if last_tf.elapsed() >= TF_GAP && ch.tf.has_sinks() {
                    last_tf = Instant::now();
                    ch.tf.log(&frame_tree(&state.robot, &js, p.as_ref()));
                }
                recorder.on_state(&state, &js, p.as_ref());
            }
            _ = slow.tick() => {
                let repeat = last_repeat.elapsed() >= REPEAT;
                if repeat {
                    last_repeat = Instant::now();
                    let p = prediction.borrow().clone();
                    let k = p.as_ref().map(|p| p.intrinsics).or_else(|| state.cell.camera.intrinsics());
                    if let Some(k) = k {
                        ch.calibration.log(&rec::camera_calibration(&k, now_unix()));
                    }
                }
                scene.tick(&state, repeat);
                events.tick(&state);
                recorder.tick(&state);
            }
        }
    }
}

/// The frame tree at a joint state: the links at the joints the pipeline believes (the
/// readings, the locked joint at its recovered angle) and, calibrated, the camera and the tag.
pub fn frame_tree(
    robot: &vlink_engine::Robot,
    js: &super::rig::JointState,
    prediction: Option<&super::cell::Prediction>,
) -> FrameTransforms {
    let t = now_unix();
    let q = super::joint::believed(&js.measured_rad(), prediction.and_then(|p| p.lock));
    let mut transforms = rec::link_transforms(robot, &q, t);
    if let Some(p) = prediction {
        transforms.extend(rec::calibration_transforms(&p.hand_eye, t));
    }
    FrameTransforms { transforms }
}

/// The audit log's new rows as `foxglove.Log` on `/events`.
#[derive(Default)]
struct Events {
    writes: Option<u64>,
    last_id: Option<i64>,
}

impl Events {
    fn tick(&mut self, state: &AppState) {
        let writes = state.db.writes();
        if self.writes == Some(writes) {
            return;
        }
        self.writes = Some(writes);
        let rows = match self.last_id {
            // At the start, only what comes from now on.
            None => match state.db.audit_log(1) {
                Ok(r) => {
                    self.last_id = Some(r.first().map(|r| r.id).unwrap_or(0));
                    return;
                }
                Err(_) => return,
            },
            Some(id) => state.db.audit_since(id, 200).unwrap_or_default(),
        };
        for r in rows {
            self.last_id = Some(r.id);
            let level = if r.action.contains("abort")
                || r.action.contains("estop")
                || r.action.contains("failed")
                || r.action.contains("refused")
            {
                foxglove::messages::log::Level::Warning
            } else {
                foxglove::messages::log::Level::Info
            };
            let mut message = format!("{} ({} {}): {}", r.action, r.role, r.user, r.detail);
            if let Some(h) = &r.plan_hash {
                message.push_str(&format!(" [plan {h}]"));
            }
            state.foxglove.channels.log.log(&Log {
                timestamp: Some(rec::stamp(r.t_unix)),
                level: level as i32,
                message,
                name: "vlink".into(),
                file: String::new(),
                line: 0,
            });
        }
    }
}
