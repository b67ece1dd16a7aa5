//! `vlink serve`: the operator console's server. A thin axum shell: the cell (simulated arm and
//! camera), the workflow state machine, the SQLite store, sessions and roles, REST and
//! WebSockets. The math is the engine's; the eyes are the vision crate's.

mod api;
mod auth;
#[cfg(test)]
mod calibration_run_tests;
mod cell;
mod config;
mod db;
mod error;
mod foxglove;
mod guard;
mod joint;
mod net;
mod openapi;
mod rig;
mod roles;
#[cfg(test)]
mod routes_tests;
mod sessions;
pub mod state;
mod workflow;
mod ws;

pub use api::add_user;
pub use config::{ServeConfig, ServeFlags};
pub use state::AppState;

use axum::http::{header, HeaderValue};
use axum::routing::{get, post};
use axum::Router;
use std::sync::{Arc, Mutex};
use tower_http::services::ServeDir;
use tower_http::set_header::SetResponseHeaderLayer;

/// The router: one group per resource, merged.
pub fn app(state: Arc<AppState>) -> Router {
    let session = Router::new().route(
        "/api/session",
        post(api::login).get(api::whoami).delete(api::logout),
    );
    let faults = Router::new()
        .route(
            "/api/faults",
            post(api::stage_fault).delete(api::clear_fault),
        )
        .route("/api/fault/confirm", post(api::confirm_joint))
        .route("/api/fault/report", post(api::faults::report_fault))
        .route("/api/sim/reset", post(api::reset_sim))
        .route("/api/sim/camera", post(api::sim_camera));
    let calibration = Router::new()
        .route("/api/calibration/hand-eye", post(api::hand_eye))
        .route(
            "/api/calibration/run",
            post(api::calibration_run::plan_calibration_run),
        );
    let recovery = Router::new()
        .route(
            "/api/recovery",
            post(api::run_recovery).get(api::get_recovery),
        )
        .route("/api/recovery/look", post(api::look::plan_look_motion))
        .route("/api/recovery/accept", post(api::accept_recovery));
    let plans = Router::new()
        .route("/api/plans", post(api::create_plan))
        .route("/api/plans/{id}", get(api::get_plan))
        .route("/api/plans/{id}/approve", post(api::approve))
        .route("/api/plans/{id}/withdraw", post(api::withdraw))
        .route("/api/plans/{id}/execute", post(api::execute));
    let misc = Router::new()
        .route("/api/health", get(api::health))
        .route("/api/state", get(api::get_state))
        .route("/api/estop", post(api::estop))
        .route("/api/estop/release", post(api::release_estop))
        .route("/api/audit", get(api::audit_log))
        .route("/api/recordings", get(api::recordings::list_recordings))
        .route("/api/recordings/{id}", get(api::recording))
        .route("/api/openapi.json", get(openapi::openapi_json))
        .route("/api/robot.urdf", get(api::robot_urdf))
        .route("/api/scenarios", get(api::scenarios))
        .route("/api/sweep", post(api::sweep))
        .route("/ws/state", get(ws::state_ws))
        .route("/ws/camera", get(ws::camera_ws));
    Router::new()
        .merge(session)
        .merge(faults)
        .merge(calibration)
        .merge(recovery)
        .merge(plans)
        .merge(misc)
        .fallback_service(web(&state.config.web_dir))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(
            guard::panic_response,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            guard::guard,
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        ))
        .layer(SetResponseHeaderLayer::if_not_present(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        ))
        .layer(SetResponseHeaderLayer::overriding(
            header::X_FRAME_OPTIONS,
            HeaderValue::from_static("DENY"),
        ))
        // Every request gets an id (x-request-id, answered back) and a span with it, its method
        // and path: what a log line of a handler is about (RUST_LOG=tower_http=debug shows each
        // request and its status and time).
        .layer(tower_http::request_id::PropagateRequestIdLayer::x_request_id())
        .layer(
            tower_http::trace::TraceLayer::new_for_http().make_span_with(
                |req: &axum::http::Request<axum::body::Body>| {
                    let id = req
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!("request", id, method = %req.method(), path = %req.uri().path())
                },
            ),
        )
        .layer(tower_http::request_id::SetRequestIdLayer::x_request_id(
            RequestIds::default(),
        ))
        .with_state(state)
}

/// Request ids: this server's start and a counter (`1f3a9c-17`), unique within a run and
/// telling runs apart.
#[derive(Clone, Default)]
struct RequestIds(Arc<std::sync::atomic::AtomicU64>);

impl tower_http::request_id::MakeRequestId for RequestIds {
    fn make_request_id<B>(
        &mut self,
        _: &axum::http::Request<B>,
    ) -> Option<tower_http::request_id::RequestId> {
        static RUN: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
        let run = RUN.get_or_init(|| (db::now_unix() * 1e3) as u64 as u32 & 0x00ff_ffff);
        let n = self.0.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        HeaderValue::from_str(&format!("{run:06x}-{n}"))
            .ok()
            .map(tower_http::request_id::RequestId::new)
    }
}

/// The page may load only its own files and talk only to its own server (WebSockets included).
const CSP: &str = "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; \
                   connect-src 'self'; frame-ancestors 'none'; base-uri 'none'";

/// The web console's files; anything else is the API's JSON 404.
fn web(dir: &std::path::Path) -> ServeDir<axum::routing::MethodRouter> {
    ServeDir::new(dir)
        .append_index_html_on_directories(true)
        .fallback(axum::routing::any(|uri: axum::http::Uri| async move {
            if uri.path() == "/" {
                error::AppError::not_found(
                    "the web console is not built: run ./scripts/run.sh (it builds web/dist)",
                )
            } else {
                error::AppError::not_found("no such endpoint (see /api/openapi.json)")
            }
        }))
}

/// Keeps the camera's overlay prediction in step with the workflow (its calibration and the
/// recovered angle of the confirmed joint), ten times a second.
async fn sync_prediction(state: Arc<AppState>) {
    let mut tick = tokio::time::interval(std::time::Duration::from_millis(100));
    loop {
        tick.tick().await;
        let p = match state.workflow.lock() {
            Ok(w) => w.calibration().map(|c| cell::Prediction {
                hand_eye: c.hand_eye,
                intrinsics: c.intrinsics,
                lock: w.belief_lock(),
            }),
            Err(_) => return,
        };
        state.cell.prediction.send_replace(p);
    }
}

/// Runs the server until interrupted.
pub async fn run(config: ServeConfig) -> Result<(), String> {
    let listener = tokio::net::TcpListener::bind(config.addr)
        .await
        .map_err(|e| format!("cannot listen on {}: {e}", config.addr))?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    let foxglove_listener = match config.foxglove_addr {
        Some(a) => Some(
            tokio::net::TcpListener::bind(a)
                .await
                .map_err(|e| format!("--foxglove-addr: cannot listen on {a}: {e}"))?,
        ),
        None => None,
    };
    let foxglove_addr = foxglove_listener
        .as_ref()
        .map(|l| l.local_addr().map_err(|e| e.to_string()))
        .transpose()?;
    let state = start(config)?;
    let limits = net::Limits {
        header_timeout: std::time::Duration::from_secs_f64(state.config.header_timeout_secs),
        idle_timeout: std::time::Duration::from_secs_f64(state.config.idle_timeout_secs),
        max_per_client: state.config.max_connections_per_client,
    };
    // The address on stdout, for whoever started us (tests bind port 0).
    // (A closed stdout is no reason not to serve.)
    {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "vlink serving on http://{addr}");
        if let Some(f) = foxglove_addr {
            let _ = writeln!(out, "vlink foxglove on ws://{f}/");
        }
        let _ = out.flush();
    }
    tracing::info!(%addr, "serving");
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let foxglove = foxglove_listener.map(|l| {
        tokio::spawn(net::serve(
            l,
            foxglove::relay::router(state.clone()),
            limits,
            stopped(stop_rx.clone()),
        ))
    });
    let main = net::serve(listener, app(state.clone()), limits, stopped(stop_rx));
    tokio::pin!(main);
    tokio::select! {
        _ = &mut main => {}
        _ = tokio::signal::ctrl_c() => {
            let _ = stop_tx.send(true);
            main.await;
        }
    }
    if let Some(f) = foxglove {
        let _ = stop_tx.send(true);
        let _ = f.await;
    }
    // Interrupted: the arm is told to stop, then its thread and the camera's end.
    state.cell.arm.stop();
    state.cell.shutdown();
    Ok(())
}

/// The server's state with its cell running and its background tasks started (the cell's
/// watcher, the overlay's prediction, the sessions' pruning): what [`app`] serves. Needs a tokio
/// runtime.
pub fn start(config: ServeConfig) -> Result<Arc<AppState>, String> {
    let robot = match &config.urdf {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| format!("--urdf {}: {e}", p.display()))?;
            vlink_engine::urdf::from_urdf(&text)
                .map_err(|e| format!("--urdf {}: {e}", p.display()))?
        }
        None => vlink_engine::arms::jaco2(),
    };
    let db = Arc::new(db::Db::open(&config.data_dir)?);
    let interrupted = db.abort_interrupted().map_err(|e| e.to_string())?;
    if !interrupted.is_empty() {
        tracing::warn!(
            plans = ?interrupted,
            "plans left approved or executing by the last run were recorded aborted; the cell starts stopped"
        );
    }
    let sessions = sessions::Sessions::new(config.session_idle_secs, config.session_max_secs);
    for s in db.sessions().map_err(|e| e.to_string())? {
        if let Some(role) = auth::Role::parse(&s.role) {
            sessions.insert(
                &s.token_sha256,
                &s.user,
                role,
                s.created_unix,
                s.last_seen_unix,
            );
        }
    }
    let cell = cell::start(
        robot.clone(),
        &cell::CellConfig {
            arm: config.arm,
            ros1: config.ros1.clone(),
            camera: config.camera.clone(),
            time_scale: config.time_scale,
            sim_layout: config.sim_layout,
            real: cell::RealCamera {
                intrinsics: config.camera_info,
                tag_id: config.tag_id,
                tag_size_m: config.tag_size_m,
            },
        },
    )?;
    // Plan ids go on from the last stored one (an id is never given to two plans); the latest
    // calibration is reused.
    let calibration = db
        .latest_calibration()
        .map_err(|e| e.to_string())?
        .and_then(|text| serde_json::from_str::<vlink_vision::bundle::HandEyeFile>(&text).ok())
        .and_then(|f| {
            Some(workflow::Calibration {
                hand_eye: f.hand_eye().ok()?,
                // Refined from the camera's own (a camera that knows none cannot reuse it).
                intrinsics: f.intrinsics(&cell.camera.intrinsics()?),
                method: f.method.clone().unwrap_or_default(),
                rms_px: f.rms_px.unwrap_or(f64::NAN),
                uncertainty: f.uncertainty(),
            })
        });
    let workflow = workflow::Workflow::restore(
        db.last_plan_number().map_err(|e| e.to_string())?,
        calibration,
    );
    let foxglove = foxglove::Foxglove::new(
        config.data_dir.join("recordings"),
        (config.recordings_max_mb * 1e6) as u64,
    )?;
    foxglove.recorder.clean_partials();
    let live = config.foxglove_addr.is_some();
    let state = Arc::new(AppState {
        config,
        robot,
        db,
        cell,
        workflow: Mutex::new(workflow),
        sessions,
        throttle: sessions::LoginThrottle::default(),
        hashing: tokio::sync::Semaphore::new(1),
        started_unix: db::now_unix(),
        state_feed: tokio::sync::watch::channel(Arc::from("")).0,
        foxglove,
    });
    tokio::spawn(api::watch_cell(state.clone()));
    tokio::spawn(ws::feed_state(state.clone()));
    tokio::spawn(sync_prediction(state.clone()));
    tokio::spawn(prune_sessions(state.clone()));
    foxglove::start(state.clone(), live)?;
    Ok(state)
}

/// Forgets expired sessions, in memory and in the database, once a minute.
async fn prune_sessions(state: Arc<AppState>) {
    let mut tick = tokio::time::interval(std::time::Duration::from_secs(60));
    loop {
        tick.tick().await;
        let gone = state.sessions.prune(db::now_unix());
        if gone.is_empty() {
            continue;
        }
        let db = state.db.clone();
        let _ = tokio::task::spawn_blocking(move || {
            for d in gone {
                if let Err(e) = db.drop_session(&d, None) {
                    tracing::warn!(error = %e, "could not drop an expired session");
                }
            }
        })
        .await;
    }
}
