//! REST handlers: a thin shell over the engine, the vision pipeline and the workflow.

use super::auth::{hash_password, new_token, verify_password, Auth, Role, COOKIE};
use super::cell::{CellEvent, Command, Fault};
use super::db::{AuditEntry, DbError};
use super::error::{finite, ApiJson, ApiPath, AppError};
use super::workflow::{Calibration, Phase, PlanRecord, PlanStatus, Recovery};
use super::AppState;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};
use sha2::Digest;
use std::sync::Arc;
use vlink_engine::plan::{compare_with_offer, PlanOptions, Task};
use vlink_engine::recover::{self, Cell, Frame, Unknown};
use vlink_engine::robot::{nearest_turn, Joints, N_JOINTS};
use vlink_engine::Locks;

type S = State<Arc<AppState>>;

/// Writes the audit row of an action before it takes effect: a write that fails refuses the
/// action (the caller holds the workflow's lock, so nothing changes in between).
fn audit(
    state: &AppState,
    who: &Auth,
    action: &str,
    detail: &str,
    hash: Option<&str>,
) -> Result<(), AppError> {
    state
        .db
        .audit(&who.user, who.role.name(), action, detail, hash)
        .map_err(AppError::from)
}

/// The audit row of `who` doing `action`.
fn entry(who: &Auth, action: &str, detail: &str, hash: Option<&str>) -> AuditEntry {
    AuditEntry {
        user: who.user.clone(),
        role: who.role.name().into(),
        action: action.into(),
        detail: detail.into(),
        plan_hash: hash.map(str::to_string),
    }
}

/// Logs a write the cell's events make (the event happened whatever the database says).
fn log_failed(what: &str, r: Result<(), DbError>) {
    if let Err(e) = r {
        tracing::error!(error = %e, "could not record {what}");
    }
}

#[utoipa::path(
    get,
    path = "/api/health",
    tag = "system",
    summary = "Liveness: the server, its camera and arm",
    responses((status = 200, description = "the server is up", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
)]
pub async fn health(State(state): S) -> Json<Value> {
    Json(
        json!({"status": "ok", "version": env!("CARGO_PKG_VERSION"), "camera": state.config.camera, "arm": state.robot.name}),
    )
}

pub fn state_json(state: &AppState) -> Value {
    let js = state.cell.state.borrow().clone();
    let wf = state.workflow.lock().map(|w| {
        json!({
            "phase": w.phase,
            "epoch": w.epoch,
            "suspected_joint": w.suspected_joint,
            "confirmed_joint": w.confirmed_joint,
            "calibration": w.calibration.as_ref().map(|c| json!({"method": c.method, "rms_px": c.rms_px})),
            "recovery": w.recovery,
            "current_plan": w.current_plan,
            "verification": w.verification,
            "abort_reason": w.abort_reason,
        })
    });
    // The camera's latest frames: how many in a row have not shown the tag (a run that loses it
    // is warned of before its verification fails).
    let frames_without_tag = state
        .cell
        .observations
        .lock()
        .map(|o| o.iter().rev().take_while(|f| f.detection.is_none()).count())
        .unwrap_or(0);
    json!({
        "workflow": wf.unwrap_or(Value::Null),
        "joints": js,
        "camera": {
            "frames_without_tag": frames_without_tag,
            "lens_covered": state.cell.lens_covered.load(std::sync::atomic::Ordering::Acquire),
        },
        "server": {"started_unix": state.started_unix, "records": state.db.writes()},
    })
}

#[utoipa::path(
    get,
    path = "/api/state",
    tag = "system",
    summary = "The workflow's state, the joints, the fault, the calibration, the recovery and the current plan",
    responses((status = 200, description = "the state", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_state(State(state): S, _who: Auth) -> Json<Value> {
    Json(state_json(&state))
}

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
    responses((status = 200, description = "logged in", body = Object), (status = 429, description = "too many failed logins: see Retry-After", body = super::openapi::ErrorBody, headers(("Retry-After" = u64, description = "seconds to wait"))), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
)]
pub async fn login(
    State(state): S,
    super::auth::ClientAddr(address): super::auth::ClientAddr,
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
    let now = super::db::now_unix();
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
    .await
    .map_err(AppError::internal)?;
    drop(permit);
    if !ok || user.is_none() {
        state
            .throttle
            .failed(&body.user, address, super::db::now_unix());
        return Err(refused());
    }
    state.throttle.succeeded(&body.user, address);
    let role_parsed = Role::parse(&role).ok_or_else(|| {
        AppError::internal(format!("user {} has an unknown role {role}", body.user))
    })?;
    let token = new_token().map_err(AppError::internal)?;
    let digest = super::db::token_digest(&token);
    let now = super::db::now_unix();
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
        Json(json!({"token": token, "user": body.user, "role": role})),
    )
        .into_response())
}

#[utoipa::path(
    get,
    path = "/api/session",
    tag = "session",
    summary = "Who this session is: {user, role}, nulls without a session",
    responses((status = 200, description = "the session's user, or nulls", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
)]
/// Who this session is: `{"user", "role"}`, or `{"user": null, "role": null}` without a valid
/// session (the console asks on load; an answer, not a 401, for a page that is not logged in yet).
pub async fn whoami(State(state): S, req: axum::extract::Request) -> Result<Json<Value>, AppError> {
    let (parts, _) = req.into_parts();
    let who = super::auth::token_of(&parts)
        .and_then(|t| super::auth::authenticate(&state, &t, false).ok());
    Ok(Json(match who {
        Some(a) => json!({"user": a.user, "role": a.role}),
        None => json!({"user": null, "role": null}),
    }))
}

#[utoipa::path(
    delete,
    path = "/api/session",
    tag = "session",
    summary = "Log out: ends the session and closes its WebSockets",
    responses((status = 204, description = "logged out"), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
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

fn check_joint(j: i64) -> Result<usize, AppError> {
    if (1..=N_JOINTS as i64).contains(&j) {
        Ok(j as usize)
    } else {
        Err(AppError::bad_request(
            "unknown_joint",
            format!("unknown joint {j}: joints are numbered 1 to {N_JOINTS}"),
        ))
    }
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FaultBody {
    /// The joint, 1 to 6.
    #[schema(minimum = 1, maximum = 6)]
    joint: i64,
    /// `locked` (at `angle_deg`, its encoder dead) or `encoder_offset` (by `offset_deg`).
    #[schema(pattern = "^(locked|encoder_offset)$")]
    kind: String,
    /// Where a locked joint is stuck, actuator degrees within its limits.
    angle_deg: Option<f64>,
    /// How far an encoder reads off, degrees within +-90.
    #[schema(minimum = -90.0, maximum = 90.0)]
    offset_deg: Option<f64>,
}

#[utoipa::path(
    post,
    path = "/api/faults",
    tag = "faults",
    summary = "Trainer, simulation: stage a fault {joint, kind: locked|encoder_offset, angle_deg?, offset_deg?}",
    request_body = FaultBody,
    responses((status = 200, description = "staged", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn stage_fault(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<FaultBody>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Trainer], "staging a fault")?;
    let j = check_joint(b.joint)?;
    let robot = &state.robot;
    let fault = match b.kind.as_str() {
        "locked" => {
            let a = b.angle_deg.ok_or_else(|| {
                AppError::bad_request("missing_field", "a locked fault needs angle_deg")
            })?;
            finite("angle_deg", &[a])?;
            Locks::one(robot, j, a.to_radians())
                .map_err(|e| AppError::bad_request("outside_limits", e.to_string()))?;
            Fault {
                joint: j - 1,
                locked_at: Some(a.to_radians()),
                offset: None,
            }
        }
        "encoder_offset" => {
            let o = b.offset_deg.ok_or_else(|| {
                AppError::bad_request("missing_field", "an encoder_offset fault needs offset_deg")
            })?;
            finite("offset_deg", &[o])?;
            if o.abs() > 90.0 {
                return Err(AppError::bad_request(
                    "out_of_range",
                    "offset_deg must be within +-90",
                ));
            }
            Fault {
                joint: j - 1,
                locked_at: None,
                offset: Some(o.to_radians()),
            }
        }
        other => {
            return Err(AppError::bad_request(
                "unknown_kind",
                format!("kind '{other}' is not locked or encoder_offset"),
            ))
        }
    };
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        w.expect(
            &[Phase::Normal, Phase::Verified, Phase::Aborted],
            "staging a fault",
        )?;
        audit(
            &state,
            &who,
            "fault_staged",
            &format!("joint {j} {}", b.kind),
            None,
        )?;
        w.reset();
        w.staged_fault = Some(fault);
    }
    let _ = state.cell.commands.send(Command::SetFault(Some(fault)));
    Ok(Json(json!({"staged": {"joint": j, "kind": b.kind}})))
}

#[utoipa::path(
    post,
    path = "/api/sim/reset",
    tag = "faults",
    summary = "Trainer, simulation: clear the fault and put the arm at home",
    responses((status = 200, description = "reset", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Trainer, simulation only: clears any fault and puts the simulated arm back at home, so that
/// a scenario starts where the paper's do. Refused while a plan is approved or executing.
pub async fn reset_sim(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Trainer], "resetting the simulation")?;
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        if matches!(w.phase, Phase::Approved | Phase::Executing) {
            return Err(AppError::conflict(
                "a plan is approved or executing: e-stop or let it finish first",
            ));
        }
        audit(&state, &who, "sim_reset", "arm at home, no fault", None)?;
        w.reset();
        w.staged_fault = None;
    }
    let _ = state.cell.commands.send(Command::SetFault(None));
    let _ = state.cell.commands.send(Command::ResetHome);
    let _ = state.cell.commands.send(Command::ClearStop);
    state
        .cell
        .lens_covered
        .store(false, std::sync::atomic::Ordering::Release);
    Ok(Json(json!({"phase": "normal"})))
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LensBody {
    /// true covers the simulated camera's lens (its frames go dark: no tag), false uncovers it.
    covered: bool,
}

#[utoipa::path(
    post,
    path = "/api/sim/camera",
    tag = "faults",
    summary = "Trainer, simulation: cover or uncover the simulated camera's lens (the tag is lost while covered)",
    request_body = LensBody,
    responses((status = 200, description = "done", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Trainer, simulation only: covers or uncovers the simulated camera, in any state (a camera that
/// loses the tag mid-run is what the exercise is for). A real camera is not touched.
pub async fn sim_camera(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<LensBody>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Trainer], "covering the simulated camera")?;
    if state.config.camera != "sim" {
        return Err(AppError::conflict(
            "the camera is a real one: only the simulated camera can be covered from here",
        ));
    }
    {
        let _w = state.workflow.lock().map_err(AppError::internal)?;
        let (action, detail) = if b.covered {
            ("camera_covered", "the simulated camera's lens covered")
        } else {
            ("camera_uncovered", "the simulated camera's lens uncovered")
        };
        audit(&state, &who, action, detail, None)?;
        state
            .cell
            .lens_covered
            .store(b.covered, std::sync::atomic::Ordering::Release);
    }
    Ok(Json(json!({"covered": b.covered})))
}

#[utoipa::path(
    delete,
    path = "/api/faults",
    tag = "faults",
    summary = "Trainer: clear the fault",
    responses((status = 200, description = "cleared", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn clear_fault(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Trainer], "clearing a fault")?;
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        w.expect(
            &[
                Phase::Normal,
                Phase::FaultSuspected,
                Phase::JointConfirmed,
                Phase::Calibrated,
                Phase::AngleRecovered,
                Phase::AngleAccepted,
                Phase::PlanPreviewed,
                Phase::Approved,
                Phase::Verified,
                Phase::Aborted,
            ],
            "clearing the fault",
        )?;
        audit(&state, &who, "fault_cleared", "", None)?;
        w.reset();
        w.staged_fault = None;
    }
    let _ = state.cell.commands.send(Command::SetFault(None));
    let _ = state.cell.commands.send(Command::ClearStop);
    Ok(Json(json!({"phase": "normal"})))
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JointBody {
    /// The joint, 1 to 6.
    #[schema(minimum = 1, maximum = 6)]
    joint: i64,
}

#[utoipa::path(
    post,
    path = "/api/fault/confirm",
    tag = "faults",
    summary = "Technician: confirm the broken joint",
    request_body = JointBody,
    responses((status = 200, description = "confirmed", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn confirm_joint(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<JointBody>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "confirming the broken joint")?;
    let j = check_joint(b.joint)?;
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        w.expect(&[Phase::FaultSuspected], "confirming a joint")?;
        audit(&state, &who, "joint_confirmed", &format!("joint {j}"), None)?;
        w.confirmed_joint = Some(j);
        w.phase = Phase::JointConfirmed;
        w.bump();
    }
    Ok(Json(json!({"phase": "joint_confirmed", "joint": j})))
}

#[utoipa::path(
    post,
    path = "/api/calibration/hand-eye",
    tag = "calibration",
    summary = "Technician: calibrate the healthy arm, or reuse its calibration once a joint is confirmed",
    responses((status = 200, description = "calibrated or reused", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn hand_eye(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "hand-eye calibration")?;
    let phase = state.workflow.lock().map_err(AppError::internal)?.phase;
    match phase {
        Phase::Normal | Phase::Verified | Phase::Aborted => {
            // Run: the healthy arm's calibration poses, simulated off-line.
            let sim = state.cell.sim.clone();
            let result = tokio::task::spawn_blocking(move || {
                let det = vlink_vision::detect::TagDetector::spawn(
                    &vlink_vision::detect::DetectorConfig::default(),
                )
                .map_err(|e| e.to_string())?;
                vlink_vision::evaluate::calibrate_cell(&sim, &det, 25, 7, true)
                    .map_err(|e| e.to_string())
            })
            .await
            .map_err(AppError::internal)?
            .map_err(|e| AppError::conflict(format!("calibration failed: {e}")))?;
            let (cal, _) = result;
            let rec = Calibration {
                hand_eye: cal.hand_eye,
                intrinsics: cal.intrinsics,
                method: cal.chosen.clone(),
                rms_px: cal.residuals.rms_px,
                uncertainty: cal.uncertainty.clone(),
            };
            let file = vlink_vision::bundle::HandEyeFile::new(
                &cal.hand_eye,
                Some(cal.chosen.clone()),
                Some(&cal.intrinsics),
                cal.uncertainty.as_ref(),
            );
            {
                let mut w = state.workflow.lock().map_err(AppError::internal)?;
                // The phase may have moved on while the calibration ran (a fault staged):
                // this calibration is of the healthy arm only.
                w.expect(
                    &[Phase::Normal, Phase::Verified, Phase::Aborted],
                    "storing a calibration",
                )?;
                state.db.save_calibration(
                    &serde_json::to_string(&file).map_err(AppError::internal)?,
                    &entry(
                        &who,
                        "calibrated",
                        &format!("{} rms {:.3} px", cal.chosen, cal.residuals.rms_px),
                        None,
                    ),
                )?;
                w.calibration = Some(rec);
            }
            Ok(Json(
                json!({"ran": true, "method": cal.chosen, "rms_px": cal.residuals.rms_px, "phase": phase}),
            ))
        }
        Phase::JointConfirmed => {
            // Reuse the healthy arm's calibration: a broken joint cannot visit calibration poses.
            let mut w = state.workflow.lock().map_err(AppError::internal)?;
            let Some(c) = w.calibration.clone() else {
                return Err(AppError::conflict("no calibration of the healthy arm to reuse: clear the fault, calibrate, then stage it again"));
            };
            audit(&state, &who, "calibration_reused", &c.method, None)?;
            w.phase = Phase::Calibrated;
            drop(w);
            Ok(Json(
                json!({"ran": false, "reused": c.method, "rms_px": c.rms_px, "phase": "calibrated"}),
            ))
        }
        other => Err(AppError::conflict(format!(
            "hand-eye calibration is not possible in state {other:?}"
        ))),
    }
}

fn pipeline_cell(c: &Calibration, sim: &vlink_vision::sim::SimCell) -> Cell {
    Cell {
        hand_eye: c.hand_eye,
        intrinsics: c.intrinsics,
        tag_size_m: sim.config.tag_size_m,
        uncertainty: c.uncertainty.clone(),
        layout: Vec::new(),
    }
}

#[utoipa::path(
    post,
    path = "/api/recovery",
    tag = "recovery",
    summary = "Technician: recover the locked joint's angle from 30 camera frames",
    responses((status = 200, description = "the recovered angle, its interval and the joint ranking", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn run_recovery(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "recovering the angle")?;
    let (joint, cal) = {
        let w = state.workflow.lock().map_err(AppError::internal)?;
        w.expect(RECOVERY_PHASES, "recovering the angle")?;
        (
            w.confirmed_joint
                .ok_or_else(|| AppError::conflict("no confirmed joint"))?,
            w.calibration
                .clone()
                .ok_or_else(|| AppError::conflict("no calibration"))?,
        )
    };
    // 30 fresh frames from the camera.
    if let Ok(mut o) = state.cell.observations.lock() {
        o.clear();
    }
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        let n = state.cell.observations.lock().map(|o| o.len()).unwrap_or(0);
        if n >= 30 || std::time::Instant::now() > deadline {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let observed = state
        .cell
        .observations
        .lock()
        .map(|o| o.clone())
        .map_err(AppError::internal)?;
    let cell = pipeline_cell(&cal, &state.cell.sim);
    let robot = state.robot.clone();
    let fit = tokio::task::spawn_blocking(move || {
        let frames: Vec<Frame> = observed
            .iter()
            .map(|o| {
                Frame::single(
                    o.q_reading,
                    o.detection.as_ref().map(|d| d.corners_opencv()),
                )
            })
            .collect();
        let ranking = recover::rank_joints(&robot, &cell, &frames);
        let unknown = Unknown::Locked(joint - 1);
        // How the estimate converges as frames come in (the paper's Fig. 4): the same fit on the
        // first 3, 6, 9, ... frames.
        let history: Vec<(usize, f64, f64)> = (3..frames.len())
            .step_by(3)
            .filter_map(|n| recover::fit(&robot, &cell, &frames[..n], unknown).ok())
            .map(|f| (f.frames_used, f.params[0], f.ci95[0]))
            .collect();
        recover::fit(&robot, &cell, &frames, unknown).map(|f| (f, ranking, history))
    })
    .await
    .map_err(AppError::internal)?
    .map_err(|e| AppError::conflict(format!("no estimate: {e}")))?;
    let (f, ranking, history) = fit;
    // A continuous joint's angle on the turn the controller last commanded.
    let commanded = state.cell.state.borrow().q_cmd_deg[joint - 1].to_radians();
    let on_turn = |a: f64| {
        if state.robot.joints[joint - 1].is_continuous() {
            nearest_turn(a, commanded)
        } else {
            a
        }
    };
    let angle = on_turn(f.params[0]);
    let history = history
        .iter()
        .map(|&(n, a, ci)| json!({"frames": n, "angle_deg": on_turn(a).to_degrees(), "ci95_deg": ci.to_degrees()}))
        .chain(std::iter::once(json!({"frames": f.frames_used, "angle_deg": angle.to_degrees(), "ci95_deg": f.ci95[0].to_degrees()})))
        .collect();
    let rec = Recovery {
        joint,
        angle_deg: angle.to_degrees(),
        ci95_deg: f.ci95[0].to_degrees(),
        frames_used: f.frames_used,
        ranking: ranking.iter().map(|h| json!({"joint": h.joint + 1, "score": h.rms_px, "angle_deg": h.angle.to_degrees()})).collect(),
        history,
        accepted: false,
    };
    // The recording first, under a name of its own; it gets the recovery's id once that is
    // stored, so a failure leaves neither a recovery without its recording nor one half-written.
    let frames: Vec<_> = state
        .cell
        .recent
        .lock()
        .map(|r| r.iter().rev().take(30).rev().cloned().collect())
        .map_err(AppError::internal)?;
    let recordings = state.config.data_dir.join("recordings");
    let partial = recordings.join(format!(
        ".partial-{}",
        new_token().map_err(AppError::internal)?
    ));
    let sim = state.cell.sim.clone();
    let file = vlink_vision::bundle::HandEyeFile::new(
        &cal.hand_eye,
        Some(cal.method.clone()),
        Some(&cal.intrinsics),
        cal.uncertainty.as_ref(),
    );
    let dir = partial.clone();
    tokio::task::spawn_blocking(move || write_recording(&dir, &sim, &frames, &file))
        .await
        .map_err(AppError::internal)?
        .map_err(AppError::internal)?;
    let stored = (|| -> Result<String, AppError> {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        // The state may have moved on while the fit ran (the fault cleared, another joint).
        w.expect(RECOVERY_PHASES, "recovering the angle")?;
        if w.confirmed_joint != Some(joint) {
            return Err(AppError::conflict(
                "the confirmed joint changed while recovering: recover again",
            ));
        }
        let rec_id = state.db.next_recovery_id()?;
        let recording = format!("rec-{rec_id}");
        state.db.save_recovery(
            rec_id,
            &serde_json::to_string(&rec).map_err(AppError::internal)?,
            &entry(
                &who,
                "angle_recovered",
                &format!(
                    "joint {joint}: {:.4} +- {:.4} deg ({recording})",
                    rec.angle_deg, rec.ci95_deg
                ),
                None,
            ),
        )?;
        std::fs::rename(&partial, recordings.join(&recording)).map_err(AppError::internal)?;
        w.recovery = Some(rec.clone());
        w.phase = Phase::AngleRecovered;
        w.bump();
        Ok(recording)
    })();
    let recording = match stored {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    let mut v = serde_json::to_value(&rec).map_err(AppError::internal)?;
    v["recording"] = json!(recording);
    Ok(Json(v))
}

/// Measuring again only reads the camera: allowed whenever a joint is confirmed and calibrated,
/// including after an execution (verified or aborted).
const RECOVERY_PHASES: &[Phase] = &[
    Phase::Calibrated,
    Phase::AngleRecovered,
    Phase::AngleAccepted,
    Phase::PlanPreviewed,
    Phase::Verified,
    Phase::Aborted,
];

/// A recording: a recovery bundle (the vision issue's format) of the frames the recovery saw,
/// with the calibration it used, so that `vlink recover` reproduces it off-line.
fn write_recording(
    dir: &std::path::Path,
    sim: &vlink_vision::sim::SimCell,
    frames: &[super::cell::RecentFrame],
    handeye: &vlink_vision::bundle::HandEyeFile,
) -> Result<(), String> {
    let tag = vlink_vision::bundle::TagSpec {
        family: sim.config.family.clone(),
        id: sim.config.tag_id,
        size_m: sim.config.tag_size_m,
        cube: Vec::new(),
    };
    let mut w = vlink_vision::bundle::BundleWriter::create(dir, &sim.nominal.intrinsics, &tag)
        .map_err(|e| e.to_string())?;
    for (image, q_deg, t) in frames {
        w.push(image, *t, *q_deg).map_err(|e| e.to_string())?;
    }
    handeye
        .write(&dir.join("handeye.json"))
        .map_err(|e| e.to_string())
}

#[utoipa::path(
    get,
    path = "/api/recordings/{id}",
    tag = "recovery",
    summary = "A recovery's frames and readings as a bundle (tar)",
    params(("id" = String, Path, description = "a recording id such as rec-1")),
    responses((status = 200, description = "the bundle", content_type = "application/x-tar", body = Vec<u8>), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn recording(
    State(state): S,
    _who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, AppError> {
    let valid = id
        .strip_prefix("rec-")
        .is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_digit()));
    if !valid {
        return Err(AppError::bad_request(
            "bad_id",
            format!("'{id}' is not a recording id such as rec-1"),
        ));
    }
    let dir = state.config.data_dir.join("recordings").join(&id);
    if !dir.is_dir() {
        return Err(AppError::not_found(format!("no recording {id}")));
    }
    let tar = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, String> {
        let mut b = tar::Builder::new(Vec::new());
        b.append_dir_all(&id, &dir).map_err(|e| e.to_string())?;
        b.into_inner().map_err(|e| e.to_string())
    })
    .await
    .map_err(AppError::internal)?
    .map_err(AppError::internal)?;
    Ok(([(header::CONTENT_TYPE, "application/x-tar")], tar).into_response())
}

#[utoipa::path(
    get,
    path = "/api/recovery",
    tag = "recovery",
    summary = "The latest recovery",
    responses((status = 200, description = "the recovery", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_recovery(State(state): S, _who: Auth) -> Result<Json<Value>, AppError> {
    let w = state.workflow.lock().map_err(AppError::internal)?;
    match &w.recovery {
        Some(r) => Ok(Json(serde_json::to_value(r).map_err(AppError::internal)?)),
        None => Err(AppError::not_found("no recovery yet")),
    }
}

#[utoipa::path(
    post,
    path = "/api/recovery/accept",
    tag = "recovery",
    summary = "Technician: accept the recovered angle",
    responses((status = 200, description = "accepted", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn accept_recovery(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "accepting the recovered angle")?;
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        w.expect(&[Phase::AngleRecovered], "accepting the angle")?;
        let r = w
            .recovery
            .as_mut()
            .ok_or_else(|| AppError::conflict("no recovery"))?;
        let detail = format!("joint {} at {:.4} deg", r.joint, r.angle_deg);
        audit(&state, &who, "angle_accepted", &detail, None)?;
        r.accepted = true;
        w.phase = Phase::AngleAccepted;
        w.bump();
    }
    Ok(Json(json!({"phase": "angle_accepted"})))
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanBody {
    /// `pick_and_place` (with `pick_m` and `place_m`) or `point_to_point` (with `target_m`).
    #[schema(pattern = "^(pick_and_place|point_to_point)$")]
    task: String,
    /// The pick point in the arm's base frame, m (within its reach plus 0.2 m).
    #[schema(min_items = 3, max_items = 3)]
    pick_m: Option<[f64; 3]>,
    /// The place point, m.
    #[schema(min_items = 3, max_items = 3)]
    place_m: Option<[f64; 3]>,
    /// The point-to-point target, m.
    #[schema(min_items = 3, max_items = 3)]
    target_m: Option<[f64; 3]>,
    /// The fraction of the arm's joint speed and acceleration limits (default 0.1).
    #[schema(minimum = 0.01, maximum = 1.0)]
    speed_scale: Option<f64>,
}

/// Where the arm is, as the pipeline knows it: the encoder readings, the broken joint at its
/// recovered angle.
fn believed_joints(state: &AppState, joint: usize, angle: f64) -> Joints {
    let m = state.cell.state.borrow().q_measured_deg;
    let mut q: Joints = m.map(f64::to_radians);
    q[joint - 1] = angle;
    q
}

/// How far beyond the arm's reach (from its shoulder, at full stretch) a task point may be
/// asked for, m: farther is refused before planning; nearer is the planner's to judge (and to
/// offer the nearest point that validates).
const REACH_MARGIN_M: f64 = 0.2;

/// How far below the table a task point may be asked for, m: lower is refused before planning
/// (nearer, the planner's table check refuses it with its reason).
const BELOW_TABLE_M: f64 = 0.5;

/// The slowest and fastest speed scales a plan may ask for (the engine's own bounds).
const SPEED_SCALE_RANGE: (f64, f64) = (vlink_engine::plan::MIN_SPEED_SCALE, 1.0);

/// A plan request checked field by field: the fields of its task and no other, every point
/// finite and within the arm's reach plus [`REACH_MARGIN_M`], the speed scale within
/// [`SPEED_SCALE_RANGE`].
fn checked_task(robot: &vlink_engine::Robot, b: &PlanBody) -> Result<(Task, f64), AppError> {
    let shoulder = robot.shoulder_in_base().coords;
    let limit_m = robot.reach_bound_m() + REACH_MARGIN_M;
    let point = |name: &str, p: Option<[f64; 3]>| -> Result<nalgebra::Vector3<f64>, AppError> {
        let p = p.ok_or_else(|| {
            AppError::bad_request("missing_field", format!("{} needs {name}", b.task))
        })?;
        finite(name, &p)?;
        let v = nalgebra::Vector3::from(p);
        let floor_m = PlanOptions::default().table_z_m - BELOW_TABLE_M;
        if v.z < floor_m {
            return Err(AppError::bad_request(
                "out_of_range",
                format!(
                    "{name} ({:.3}, {:.3}, {:.3}) m is more than {BELOW_TABLE_M} m below the table the arm stands on",
                    p[0], p[1], p[2]
                ),
            ));
        }
        let d = (v - shoulder).norm();
        if !(d.is_finite() && d <= limit_m) {
            return Err(AppError::bad_request(
                "out_of_range",
                format!(
                    "{name} ({:.3}, {:.3}, {:.3}) m is {d:.3} m from the arm's shoulder: it reaches {:.3} m at most",
                    p[0], p[1], p[2], robot.reach_bound_m()
                ),
            ));
        }
        Ok(v)
    };
    let foreign = |fields: &[(&str, bool)]| -> Result<(), AppError> {
        match fields.iter().find(|(_, present)| *present) {
            Some((name, _)) => Err(AppError::bad_request(
                "unexpected_field",
                format!("{name} does not belong to a {} task", b.task),
            )),
            None => Ok(()),
        }
    };
    let task = match b.task.as_str() {
        "pick_and_place" => {
            foreign(&[("target_m", b.target_m.is_some())])?;
            Task::PickAndPlace {
                pick_m: point("pick_m", b.pick_m)?,
                place_m: point("place_m", b.place_m)?,
            }
        }
        "point_to_point" => {
            foreign(&[
                ("pick_m", b.pick_m.is_some()),
                ("place_m", b.place_m.is_some()),
            ])?;
            Task::PointToPoint {
                target_m: point("target_m", b.target_m)?,
            }
        }
        other => {
            return Err(AppError::bad_request(
                "unknown_task",
                format!("task '{other}' is not pick_and_place or point_to_point"),
            ))
        }
    };
    let speed_scale = b.speed_scale.unwrap_or(0.1);
    finite("speed_scale", &[speed_scale])?;
    let (lo, hi) = SPEED_SCALE_RANGE;
    if !(lo..=hi).contains(&speed_scale) {
        return Err(AppError::bad_request(
            "out_of_range",
            format!("speed_scale {speed_scale} must be in [{lo}, {hi}]"),
        ));
    }
    Ok((task, speed_scale))
}

#[utoipa::path(
    post,
    path = "/api/plans",
    tag = "plans",
    summary = "Technician: plan a task from where the arm is (the healthy, unadapted and adapted plans with a validation report, and an offer when the adapted one fails)",
    request_body = PlanBody,
    responses((status = 201, description = "the previewed plan: its id and content hash", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn create_plan(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<PlanBody>,
) -> Result<(StatusCode, Json<Value>), AppError> {
    who.require(&[Role::Technician], "planning")?;
    // Every number bounded before any work (and before the workflow is asked).
    let (task, speed_scale) = checked_task(&state.robot, &b)?;
    let (joint, angle, epoch) = {
        let w = state.workflow.lock().map_err(AppError::internal)?;
        // After a verified execution the line's next cycle is planned the same way; after an
        // e-stop too, once released. A failed verification withdrew the angle's acceptance.
        w.expect(
            &[
                Phase::AngleAccepted,
                Phase::PlanPreviewed,
                Phase::Verified,
                Phase::Aborted,
            ],
            "planning",
        )?;
        let r = w.recovery.as_ref().filter(|r| r.accepted).ok_or_else(|| {
            AppError::conflict("no accepted angle: recover the angle and accept it first")
        })?;
        refuse_if_estopped(&state, "planning")?;
        (r.joint, r.angle_deg.to_radians(), w.epoch)
    };
    let robot = state.robot.clone();
    let start = believed_joints(&state, joint, angle);
    let locks = Locks::one(&robot, joint, angle).map_err(|e| AppError::conflict(e.to_string()))?;
    let opts = PlanOptions {
        speed_scale,
        ..PlanOptions::default()
    };
    // When the adapted plan fails, the nearest task found that validates is offered with it: a
    // new request for the technician to preview and approve, never applied here.
    let (c, offer) = tokio::task::spawn_blocking(move || {
        compare_with_offer(&robot, &start, &task, &locks, &opts)
    })
    .await
    .map_err(AppError::internal)?
    .map_err(|e| AppError::bad_request("invalid_task", e.to_string()))?;
    let wire = crate::wire::Comparison::new(&state.robot, &task, &c, offer.as_ref(), speed_scale);
    let json = serde_json::to_value(&wire).map_err(AppError::internal)?;
    let hash = format!(
        "{:x}",
        sha2::Sha256::digest(serde_json::to_vec(&json["adapted"]).map_err(AppError::internal)?)
    );
    let times: Vec<f64> = c.adapted.waypoints.iter().map(|w| w.t_secs).collect();
    let qs: Vec<Joints> = c.adapted.waypoints.iter().map(|w| w.q).collect();
    let target = c
        .adapted
        .waypoints
        .last()
        .map(|w| w.target_position_m.into())
        .unwrap_or([0.0; 3]);
    let ok = c.adapted.report.ok;
    let id = {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        if w.epoch != epoch {
            return Err(AppError::conflict(
                "the state changed while planning: plan again",
            ));
        }
        let id = format!("plan-{}", w.next_plan);
        // Stored (with its audit row) before it exists for anyone: a plan that is not in the
        // database cannot be approved.
        state.db.save_plan(
            &id,
            &hash,
            &serde_json::to_string(&json).map_err(AppError::internal)?,
            &entry(
                &who,
                "plan_previewed",
                &format!("{id} ok={ok}"),
                Some(&hash),
            ),
        )?;
        w.next_plan += 1;
        w.plans.insert(
            id.clone(),
            PlanRecord {
                id: id.clone(),
                hash: hash.clone(),
                json: json.clone(),
                ok,
                times,
                qs,
                target_m: target,
                epoch,
                status: PlanStatus::Previewed,
            },
        );
        w.current_plan = Some(id.clone());
        w.phase = Phase::PlanPreviewed;
        id
    };
    Ok((
        StatusCode::CREATED,
        Json(json!({"id": id, "hash": hash, "ok": ok, "plans": json, "offer": json.get("offer")})),
    ))
}

#[utoipa::path(
    get,
    path = "/api/plans/{id}",
    tag = "plans",
    summary = "A plan: its three plans, validation report and latest status",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "the plan", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_plan(
    State(state): S,
    _who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<Value>, AppError> {
    if let Some(p) = state
        .workflow
        .lock()
        .map_err(AppError::internal)?
        .plans
        .get(&id)
    {
        return Ok(Json(
            json!({"id": p.id, "hash": p.hash, "ok": p.ok, "status": p.status, "plans": p.json}),
        ));
    }
    // A plan of an earlier run: as it was stored, with its last status.
    match state.db.plan(&id)? {
        Some(row) => {
            let plans = serde_json::from_str::<Value>(&row.json).unwrap_or(Value::Null);
            Ok(Json(
                json!({"id": id, "hash": row.hash, "ok": plans.pointer("/adapted/ok"), "status": row.status,
                       "status_reason": row.reason, "plans": plans}),
            ))
        }
        None => Err(AppError::not_found(format!("no plan {id}"))),
    }
}

#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ApproveBody {
    /// The previewed plan's content hash: what the technician saw is what runs.
    hash: String,
}

/// The message for a plan that is not the current one in the state it must be in.
fn not_current(id: &str, what: &str, phase: Phase) -> AppError {
    AppError::conflict(format!("{id} is not {what} (state {phase:?})"))
}

/// The plan `id` when it is the current one and approved (a copy), else why not.
fn approved_plan(w: &super::workflow::Workflow, id: &str) -> Result<PlanRecord, AppError> {
    let p = w
        .plans
        .get(id)
        .ok_or_else(|| AppError::not_found(format!("no plan {id}")))?;
    if w.phase != Phase::Approved
        || w.current_plan.as_deref() != Some(id)
        || p.status != PlanStatus::Approved
    {
        return Err(not_current(id, "approved", w.phase));
    }
    Ok(p.clone())
}

/// Refuses a plan previewed in an older epoch than the workflow's.
fn refuse_stale(p: &PlanRecord, epoch: u64) -> Result<(), AppError> {
    if p.epoch != epoch {
        return Err(AppError::conflict(format!(
            "{} is stale: the fault, the angle or the arm changed since it was previewed",
            p.id
        )));
    }
    Ok(())
}

#[utoipa::path(
    post,
    path = "/api/plans/{id}/approve",
    tag = "plans",
    summary = "Technician: approve the plan being previewed by its content hash",
    request_body = ApproveBody,
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "approved", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn approve(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
    ApiJson(b): ApiJson<ApproveBody>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "approving a plan")?;
    let mut w = state.workflow.lock().map_err(AppError::internal)?;
    let p = w
        .plans
        .get(&id)
        .ok_or_else(|| AppError::not_found(format!("no plan {id}")))?
        .clone();
    if w.current_plan.as_deref() != Some(id.as_str()) || w.phase != Phase::PlanPreviewed {
        return Err(not_current(&id, "the plan being previewed", w.phase));
    }
    refuse_stale(&p, w.epoch)?;
    if p.hash != b.hash {
        return Err(AppError::conflict(format!(
            "{id}'s content hash is {}, not the {} you approved: preview it again",
            p.hash, b.hash
        )));
    }
    if !p.ok {
        return Err(AppError::conflict(format!(
            "{id} failed validation; it cannot be approved"
        )));
    }
    refuse_if_estopped(&state, "approving a plan")?;
    state.db.set_plan_status(
        &id,
        PlanStatus::Approved.name(),
        None,
        &[entry(&who, "plan_approved", &id, Some(&p.hash))],
    )?;
    w.phase = Phase::Approved;
    if let Some(x) = w.plans.get_mut(&id) {
        x.status = PlanStatus::Approved;
    }
    Ok(Json(json!({"phase": "approved", "id": id})))
}

#[utoipa::path(
    post,
    path = "/api/plans/{id}/withdraw",
    tag = "plans",
    summary = "Technician: withdraw the approval of the approved plan (it is previewed again; nothing moves)",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "the approval is withdrawn", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Approving and executing are two acts: between them the technician may change their mind.
pub async fn withdraw(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "withdrawing an approval")?;
    let mut w = state.workflow.lock().map_err(AppError::internal)?;
    let p = approved_plan(&w, &id)?;
    let reason = format!("approval withdrawn by {}", who.user);
    state.db.set_plan_status(
        &id,
        PlanStatus::Previewed.name(),
        Some(&reason),
        &[entry(&who, "plan_approval_withdrawn", &id, Some(&p.hash))],
    )?;
    w.phase = Phase::PlanPreviewed;
    if let Some(x) = w.plans.get_mut(&id) {
        x.status = PlanStatus::Previewed;
    }
    Ok(Json(json!({"phase": "plan_previewed", "id": id})))
}

#[utoipa::path(
    post,
    path = "/api/plans/{id}/execute",
    tag = "plans",
    summary = "Technician: execute the approved plan",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "executing", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn execute(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "executing a plan")?;
    // One hold of the workflow's lock from the checks to the command: two requests cannot both
    // start it.
    let mut w = state.workflow.lock().map_err(AppError::internal)?;
    let p = approved_plan(&w, &id)?;
    refuse_stale(&p, w.epoch)?;
    let r = w
        .recovery
        .as_ref()
        .ok_or_else(|| AppError::conflict("no accepted angle"))?;
    let (joint, angle) = (r.joint, r.angle_deg.to_radians());
    refuse_if_estopped(&state, "executing")?;
    // The arm must be where the plan starts: within 0.01 rad, continuous joints normalised.
    let now = believed_joints(&state, joint, angle);
    let start = p.qs.first().copied().unwrap_or(now);
    for i in 0..N_JOINTS {
        let d = if state.robot.joints[i].is_continuous() {
            (nearest_turn(now[i], start[i]) - start[i]).abs()
        } else {
            (now[i] - start[i]).abs()
        };
        if d > 0.01 {
            return Err(AppError::conflict(format!(
                "the arm is {:.3} rad from the plan's start on joint {}: plan again",
                d,
                i + 1
            )));
        }
    }
    // Continuous joints: command the plan on the turn the arm is on.
    let offsets: Joints = std::array::from_fn(|i| {
        if state.robot.joints[i].is_continuous() {
            nearest_turn(start[i], now[i]) - start[i]
        } else {
            0.0
        }
    });
    let qs: Vec<Joints> =
        p.qs.iter()
            .map(|q| std::array::from_fn(|i| q[i] + offsets[i]))
            .collect();
    state.db.set_plan_status(
        &id,
        PlanStatus::Executing.name(),
        None,
        &[entry(&who, "plan_executing", &id, Some(&p.hash))],
    )?;
    w.phase = Phase::Executing;
    if let Some(x) = w.plans.get_mut(&id) {
        x.status = PlanStatus::Executing;
    }
    if let Ok(mut o) = state.cell.observations.lock() {
        o.clear();
    }
    let _ = state.cell.commands.send(Command::Execute {
        plan_id: id.clone(),
        times: p.times.clone(),
        qs,
    });
    drop(w);
    Ok(Json(
        json!({"phase": "executing", "id": id, "duration_secs": p.times.last().copied().unwrap_or(0.0)}),
    ))
}

/// Refuses (409) while the cell holds after an e-stop.
fn refuse_if_estopped(state: &AppState, what: &str) -> Result<(), AppError> {
    if state.cell.state.borrow().estopped {
        return Err(AppError::conflict(format!(
            "{what} is not possible while the arm is e-stopped: release the e-stop first"
        )));
    }
    Ok(())
}

#[utoipa::path(
    post,
    path = "/api/estop/release",
    tag = "estop",
    summary = "Technician: release the e-stop (nothing moves)",
    responses((status = 200, description = "released", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// A technician releases the e-stop: the cell accepts commands again. Nothing moves: a plan
/// still has to be previewed, approved and executed. Refused while nothing is stopped.
pub async fn release_estop(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "releasing the e-stop")?;
    if !state.cell.state.borrow().estopped {
        return Err(AppError::conflict("the arm is not e-stopped"));
    }
    {
        let mut w = state.workflow.lock().map_err(AppError::internal)?;
        audit(&state, &who, "estop_released", "", None)?;
        w.bump();
    }
    let _ = state.cell.commands.send(Command::ClearStop);
    let mut watch = state.cell.state.clone();
    let _ = tokio::time::timeout(
        std::time::Duration::from_millis(500),
        watch.wait_for(|s| !s.estopped),
    )
    .await;
    Ok(Json(
        json!({"estopped": state.cell.state.borrow().estopped}),
    ))
}

#[utoipa::path(
    post,
    path = "/api/estop",
    tag = "estop",
    summary = "Every role: stop the arm now; never refused",
    responses((status = 200, description = "stopped", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Every logged-in role, never refused: the arm is told first and the answer comes once it has
/// stopped. Its path reads only the sessions in memory and the cell's state: the workflow's
/// lock and the database (which a login or a plan may be holding) are for the record, written
/// after the answer.
pub async fn estop(State(state): S, who: Auth) -> Json<Value> {
    let _ = state.cell.commands.send(Command::EStop);
    let mut watch = state.cell.state.clone();
    let _ = tokio::time::timeout(
        std::time::Duration::from_millis(500),
        watch.wait_for(|s| s.estopped),
    )
    .await;
    let stopped = state.cell.state.borrow().estopped;
    let reason = format!("e-stop by {}", who.user);
    // The workflow sees the stop before the answer when its lock is free, which it nearly always
    // is (it is held for short sections); when another request holds it, the e-stop does not
    // wait: the transition is made with the record, after the answer.
    let applied = match state.workflow.try_lock() {
        Ok(mut w) => Some(apply_estop(&mut w, &reason)),
        Err(_) => None,
    };
    let st = state.clone();
    tokio::task::spawn_blocking(move || record_estop(&st, &who, &reason, applied));
    Json(json!({"estopped": stopped}))
}

/// The e-stop in the workflow: an approved or executing plan is aborted (its id returned), and
/// every plan previewed before it is stale.
fn apply_estop(w: &mut super::workflow::Workflow, reason: &str) -> Option<String> {
    let mut aborted = None;
    if w.phase == Phase::Executing || w.phase == Phase::Approved {
        w.phase = Phase::Aborted;
        w.abort_reason = Some(reason.to_string());
        if let Some(id) = w.current_plan.clone() {
            if let Some(p) = w.plans.get_mut(&id) {
                p.status = PlanStatus::Aborted;
                aborted = Some(id);
            }
        }
    }
    w.bump();
    aborted
}

/// The e-stop's record (and its transition, when the answer could not make it).
fn record_estop(state: &AppState, who: &Auth, reason: &str, applied: Option<Option<String>>) {
    let aborted = match applied {
        Some(a) => a,
        None => match state.workflow.lock() {
            Ok(mut w) => apply_estop(&mut w, reason),
            Err(_) => None,
        },
    };
    let reason = reason.to_string();
    let e = entry(who, "estop", aborted.as_deref().unwrap_or(""), None);
    log_failed(
        "the e-stop",
        match &aborted {
            Some(id) => state.db.set_plan_status(
                id,
                PlanStatus::Aborted.name(),
                Some(&reason),
                &[
                    e.clone(),
                    entry(who, "plan_aborted", &format!("{id}: {reason}"), None),
                ],
            ),
            None => state.db.audit(&e.user, &e.role, &e.action, &e.detail, None),
        },
    );
}

#[utoipa::path(
    get,
    path = "/api/audit",
    tag = "system",
    summary = "The audit log, newest first (500 rows)",
    responses((status = 200, description = "the entries", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn audit_log(State(state): S, _who: Auth) -> Result<Json<Value>, AppError> {
    let rows = state.db.audit_log(500)?;
    Ok(Json(json!({"entries": rows})))
}

/// Reacts to the cell: suspicions, the end of an execution and its verification.
pub async fn watch_cell(state: Arc<AppState>) {
    let mut rx = state.cell.events.subscribe();
    loop {
        let ev = match rx.recv().await {
            Ok(e) => e,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
            Err(_) => return,
        };
        match ev {
            CellEvent::FaultSuspected(j) => {
                if let Ok(mut w) = state.workflow.lock() {
                    if matches!(
                        w.phase,
                        Phase::Normal | Phase::Verified | Phase::Executing | Phase::Approved
                    ) {
                        w.phase = Phase::FaultSuspected;
                        w.suspected_joint = Some(j);
                        w.bump();
                    }
                }
                log_failed(
                    "a suspected fault",
                    state.db.audit(
                        "cell",
                        "system",
                        "fault_suspected",
                        &format!("joint {j}"),
                        None,
                    ),
                );
            }
            CellEvent::ExecutionStopped(id) => {
                let reason = "the cell stopped the plan";
                let mine = match state.workflow.lock() {
                    Ok(mut w) => {
                        if w.phase == Phase::Executing {
                            w.phase = Phase::Aborted;
                            w.abort_reason.get_or_insert_with(|| reason.into());
                        }
                        // Unless the e-stop's record already aborted it.
                        match w.plans.get_mut(&id) {
                            Some(p) if p.status == PlanStatus::Executing => {
                                p.status = PlanStatus::Aborted;
                                true
                            }
                            _ => false,
                        }
                    }
                    Err(_) => false,
                };
                if mine {
                    log_failed(
                        "an aborted plan",
                        state.db.set_plan_status(
                            &id,
                            PlanStatus::Aborted.name(),
                            Some(reason),
                            &[AuditEntry::system("cell", "plan_aborted", &id)],
                        ),
                    );
                }
            }
            CellEvent::ExecutionDone(id) => {
                // The hold at rest can take seconds: the other events go on meanwhile.
                tokio::spawn(finish_execution(state.clone(), id));
            }
        }
    }
}

/// Frames at rest the verification waits for after the last waypoint.
const SETTLED_FRAMES: usize = 10;
/// How long it waits for them before it aborts, s.
const SETTLE_TIMEOUT_SECS: f64 = 15.0;

/// After the last waypoint: the arm holds until the camera has [`SETTLED_FRAMES`] frames at
/// rest on it (and, while it sees the tag there, until it has the tag in enough frames to
/// judge), or [`SETTLE_TIMEOUT_SECS`] pass; then the camera's verdict.
async fn finish_execution(state: Arc<AppState>, id: String) {
    let started = std::time::Instant::now();
    let target = state.workflow.lock().ok().and_then(|w| {
        let p = w.plans.get(&id)?;
        let r = w.recovery.as_ref()?;
        Some((*p.qs.last()?, r.joint))
    });
    let mut starved = None;
    if let Some((last_q, joint)) = target {
        loop {
            let c = state
                .cell
                .observations
                .lock()
                .map(|o| settled_counts(&o, &last_q, joint))
                .unwrap_or_default();
            let enough_tag = c.with_tag >= MIN_TAG_FRAMES || c.settled_with_tag == 0;
            if c.settled >= SETTLED_FRAMES && enough_tag {
                tracing::info!(plan = %id, ?c, held_secs = started.elapsed().as_secs_f64(), "at rest: judging");
                break;
            }
            if started.elapsed().as_secs_f64() > SETTLE_TIMEOUT_SECS {
                if c.settled < SETTLED_FRAMES {
                    starved = Some(format!(
                        "the camera delivered {} frames at rest on the last waypoint in {SETTLE_TIMEOUT_SECS} s ({SETTLED_FRAMES} are needed): it is starved or stopped",
                        c.settled
                    ));
                }
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
    }
    let verdict = match starved {
        Some(reason) => json!({"verified": false, "reason": reason}),
        None => {
            let st = state.clone();
            let id2 = id.clone();
            tokio::task::spawn_blocking(move || verify(&st, &id2))
                .await
                .unwrap_or_else(|e| json!({"verified": false, "reason": format!("the verification failed: {e}")}))
        }
    };
    let ok = verdict
        .get("verified")
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let status = if ok {
        PlanStatus::Verified
    } else {
        PlanStatus::Aborted
    };
    let mine = match state.workflow.lock() {
        Ok(mut w) => {
            if w.phase == Phase::Executing {
                w.phase = if ok { Phase::Verified } else { Phase::Aborted };
                if !ok {
                    w.abort_reason = verdict
                        .get("reason")
                        .and_then(Value::as_str)
                        .map(str::to_string);
                    // The camera disagrees with the model: no more plans on this angle until
                    // it is recovered and accepted again.
                    if let Some(r) = w.recovery.as_mut() {
                        r.accepted = false;
                    }
                }
                w.verification = Some(verdict.clone());
            }
            match w.plans.get_mut(&id) {
                Some(p) if p.status == PlanStatus::Executing => {
                    p.status = status;
                    true
                }
                _ => false,
            }
        }
        Err(_) => false,
    };
    if mine {
        log_failed(
            "a verification",
            state.db.set_plan_status(
                &id,
                status.name(),
                verdict.get("reason").and_then(Value::as_str),
                &[AuditEntry::system(
                    "cell",
                    if ok {
                        "verified"
                    } else {
                        "verification_failed"
                    },
                    &verdict.to_string(),
                )],
            ),
        );
    }
}

/// The fewest frames with the tag that the verification judges on.
const MIN_TAG_FRAMES: usize = 5;

/// What the camera saw since the execution began, counted for the hold at rest.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct SettledCounts {
    /// Frames whose encoder readings are on the last waypoint (every healthy joint within
    /// 0.002 rad).
    settled: usize,
    /// Of those, the ones with the tag.
    settled_with_tag: usize,
    /// Frames with the tag, moving or at rest.
    with_tag: usize,
}

fn settled_counts(
    obs: &[vlink_vision::pipeline::Observed],
    last_q: &Joints,
    joint: usize,
) -> SettledCounts {
    let mut c = SettledCounts::default();
    for o in obs {
        let seen = o.detection.is_some();
        c.with_tag += usize::from(seen);
        if healthy_deviation(&o.q_reading, last_q, joint) < 2e-3 {
            c.settled += 1;
            c.settled_with_tag += usize::from(seen);
        }
    }
    c
}

/// The largest distance of a healthy joint (not the 1-based `joint`) of `reading` from
/// `last_q`, rad, continuous joints on the nearest turn. A reading that is not a number gives
/// not a number.
fn healthy_deviation(reading: &Joints, last_q: &Joints, joint: usize) -> f64 {
    (0..N_JOINTS)
        .filter(|&i| i + 1 != joint)
        .map(|i| (nearest_turn(reading[i], last_q[i]) - last_q[i]).abs())
        .fold(0.0, |a: f64, b: f64| {
            if a.is_nan() || b.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        })
}

/// The camera's word on the execution. For every frame in which it saw the tag while the plan
/// ran: the tag against where the calibration and the recovered angle put it for the joints the
/// encoders read then (px), and the tool where the virtual link puts it (base_from_camera, the
/// tag's PnP pose, tag_from_tool) against where the model does (mm). At the end: the healthy
/// joints on the plan's last waypoint, the tool there by the model against the plan's target,
/// and, when the camera sees the tag at rest there, the tool by the camera against the target.
fn verify(state: &AppState, id: &str) -> Value {
    let (cal, rec, plan) = match state.workflow.lock() {
        Ok(w) => (
            w.calibration.clone(),
            w.recovery.clone(),
            w.plans.get(id).cloned(),
        ),
        Err(_) => return json!({"verified": false, "reason": "internal"}),
    };
    let (Some(cal), Some(rec), Some(plan)) = (cal, rec, plan) else {
        return json!({"verified": false, "reason": "missing calibration, recovery or plan"});
    };
    let Some(last_q) = plan.qs.last().copied() else {
        return json!({"verified": false, "reason": "the plan has no waypoints"});
    };
    let obs = state
        .cell
        .observations
        .lock()
        .map(|o| o.clone())
        .unwrap_or_default();
    let cell = pipeline_cell(&cal, &state.cell.sim);
    let target = nalgebra::Vector3::from(plan.target_m);
    // The encoders now, the arm at rest: where it ended (the camera's frames may lag behind).
    let end_reading = state
        .cell
        .state
        .borrow()
        .q_measured_deg
        .map(f64::to_radians);
    judge(
        &state.robot,
        &cell,
        rec.joint,
        rec.angle_deg.to_radians(),
        (&last_q, &target),
        &end_reading,
        &obs,
    )
}

/// The verdict of [`verify`] on what the camera and the encoders saw (`obs`, oldest first) for a
/// plan ending on `last_q` at `target` (m), the arm's `joint` believed stuck at `angle` (rad),
/// the encoders reading `end_reading` (rad) at the end.
fn judge(
    robot: &vlink_engine::Robot,
    cell: &Cell,
    joint: usize,
    angle: f64,
    (last_q, target): (&Joints, &nalgebra::Vector3<f64>),
    end_reading: &Joints,
    obs: &[vlink_vision::pipeline::Observed],
) -> Value {
    // The joints as the pipeline believes them: the readings, the broken joint at its angle.
    let believed = |reading: &Joints| {
        let mut q = *reading;
        q[joint - 1] = angle;
        q
    };
    // The tool where the virtual link puts it, for a frame in which the camera saw the tag.
    let camera_tool = |o: &vlink_vision::pipeline::Observed| {
        let d = o.detection.as_ref()?;
        let pose =
            vlink_vision::pose::solve(&cell.intrinsics, &d.corners_opencv(), cell.tag_size_m)
                .ok()?;
        let base_from_tool = cell.hand_eye.base_from_camera
            * pose.camera_from_tag
            * cell.hand_eye.tool_from_tag.inverse();
        Some(base_from_tool.translation.vector)
    };
    let mut px = Vec::new();
    let mut tool_mm = Vec::new();
    // The frames with the tool by the camera, for the end's check below (one PnP a frame).
    let mut seen: Vec<(&Joints, nalgebra::Vector3<f64>)> = Vec::new();
    for o in obs {
        let Some(d) = o.detection.as_ref() else {
            continue;
        };
        let q = believed(&o.q_reading);
        if let Some(predicted) = vlink_engine::camera::project_tag(
            &cell.intrinsics,
            &cell.camera_from_tag(robot, &q, 0),
            cell.tag_size_m,
        ) {
            px.push(
                (d.corners_opencv()
                    .iter()
                    .zip(&predicted)
                    .map(|(a, b)| (a - b).norm_squared())
                    .sum::<f64>()
                    / 4.0)
                    .sqrt(),
            );
        }
        if let Some(p) = camera_tool(o) {
            tool_mm.push((p - robot.fk(&q).translation.vector).norm() * 1e3);
            seen.push((&o.q_reading, p));
        }
    }
    if px.len() < MIN_TAG_FRAMES || tool_mm.len() < MIN_TAG_FRAMES {
        return json!({"verified": false, "frames": px.len(), "pose_frames": tool_mm.len(), "frames_total": obs.len(),
                      "reason": format!("the camera saw the tag in {} frames of the execution and had its pose in {}: at least 5 of each are needed", px.len(), tool_mm.len())});
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (median_px, max_px) = (median(&mut px), px[px.len() - 1]);
    let (median_tool_mm, max_tool_mm) = (median(&mut tool_mm), tool_mm[tool_mm.len() - 1]);
    // The end: the frames at rest on the last waypoint (every healthy joint within 0.002 rad).
    // A reading that is not a number makes the deviation not a number, which fails.
    let healthy_dev = |reading: &Joints| healthy_deviation(reading, last_q, joint);
    let end_dev_rad = healthy_dev(end_reading);
    let end_model_mm = (robot.fk(&believed(end_reading)).translation.vector - target).norm() * 1e3;
    let mut end_camera_mm: Vec<f64> = seen
        .iter()
        .filter(|(reading, _)| healthy_dev(reading) < 2e-3)
        .map(|(_, p)| (p - target).norm() * 1e3)
        .collect();
    let end_camera = (!end_camera_mm.is_empty()).then(|| median(&mut end_camera_mm));
    let figures = Figures {
        median_px,
        median_tool_mm,
        end_dev_rad,
        end_model_mm,
        end_camera_mm: end_camera,
    };
    let reason = refusal(&figures);
    json!({"verified": reason.is_none(), "frames": px.len(), "pose_frames": tool_mm.len(), "frames_total": obs.len(),
           "median_px": median_px, "max_px": max_px, "reprojection_px": median_px,
           "tool_vs_model_mm": median_tool_mm, "tool_vs_model_max_mm": max_tool_mm,
           "end_joint_error_deg": end_dev_rad.to_degrees(), "end_error_mm": end_model_mm,
           "end_camera_error_mm": end_camera, "end_camera_frames": end_camera_mm.len(),
           "tolerance_mm": TOOL_TOLERANCE_MM, "target_m": [target.x, target.y, target.z], "reason": reason})
}

/// What [`judge`] measured.
struct Figures {
    /// The tag against the model, px (median over the frames).
    median_px: f64,
    /// The tool by the camera against the tool by the model, mm (median).
    median_tool_mm: f64,
    /// The largest healthy joint's distance from the plan's last waypoint at the end, rad.
    end_dev_rad: f64,
    /// The tool by the model at the end against the plan's last target, mm.
    end_model_mm: f64,
    /// The tool by the camera at rest at the end against that target, mm (None: not seen).
    end_camera_mm: Option<f64>,
}

/// `x < limit`, false when `x` is not a number.
fn under(x: f64, limit: f64) -> bool {
    x < limit
}

/// `x <= limit`, false when `x` is not a number.
fn at_most(x: f64, limit: f64) -> bool {
    x <= limit
}

/// Why the figures do not verify the execution, or None. Every test is written so that a
/// figure that is not a number fails it.
fn refusal(f: &Figures) -> Option<String> {
    // 3 px at 0.6 m is about 3 mm of the tag's position.
    if !under(f.median_px, 3.0) {
        return Some(format!(
            "the tag was {:.1} px (median) from where the model puts it",
            f.median_px
        ));
    }
    if !at_most(f.median_tool_mm, TOOL_TOLERANCE_MM) {
        return Some(format!("the camera put the tool {:.1} mm (median) from where the model does (tolerance {TOOL_TOLERANCE_MM} mm)", f.median_tool_mm));
    }
    if !under(f.end_dev_rad, 2e-3) {
        return Some(format!(
            "the arm ended {:.2} deg from the plan's last waypoint",
            f.end_dev_rad.to_degrees()
        ));
    }
    if !at_most(f.end_model_mm, 1.0) {
        return Some(format!(
            "the tool ended {:.1} mm from the plan's last waypoint",
            f.end_model_mm
        ));
    }
    match f.end_camera_mm {
        Some(e) if !at_most(e, TOOL_TOLERANCE_MM) => Some(format!("at the end the camera puts the tool {e:.1} mm from the plan's last waypoint (tolerance {TOOL_TOLERANCE_MM} mm)")),
        _ => None,
    }
}

/// How far the camera may put the tool from where the model does (and, when it sees the end,
/// from the target), mm: the virtual link's own error (a 3 cm tag's PnP pose at about 0.6 m,
/// 10 cm from the tool, and the hand-eye calibration) is a few millimetres (docs/API.md).
const TOOL_TOLERANCE_MM: f64 = 10.0;

#[utoipa::path(
    get,
    path = "/api/robot.urdf",
    tag = "system",
    summary = "The arm as URDF (joint positions: actuator angles, rad)",
    responses((status = 200, description = "the URDF", content_type = "application/xml", body = String), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// The arm the server runs, as URDF (joint positions are actuator angles, rad): what the web
/// console draws.
pub async fn robot_urdf(State(state): S, _who: Auth) -> Response {
    (
        [(header::CONTENT_TYPE, "application/xml")],
        vlink_engine::urdf::to_urdf(&state.robot),
    )
        .into_response()
}

#[utoipa::path(
    get,
    path = "/api/scenarios",
    tag = "faults",
    summary = "The paper's scenarios: fault and task for each, points A, B, C",
    responses((status = 200, description = "the scenarios", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// The paper's scenarios, for the trainer: which joint to lock where, and the task.
pub async fn scenarios(_who: Auth) -> Json<Value> {
    use vlink_engine::scenario::{P2P_END, POINT_A, POINT_C};
    let v = |p: nalgebra::Vector3<f64>| [p.x, p.y, p.z];
    Json(json!({
        "points_m": {"A": v(POINT_A), "B": v(vlink_engine::scenario::POINT_B), "C": v(POINT_C)},
        "scenarios": [
            {"id": "fig6", "title": "Fig. 6: joint 3 locked at 50 deg, pick at A, place at C",
             "fault": {"joint": 3, "kind": "locked", "angle_deg": 50.0},
             "task": {"task": "pick_and_place", "pick_m": v(POINT_A), "place_m": v(POINT_C)}},
            {"id": "fig7", "title": "Figs. 7-9: joint 3 locked at 70 deg, home to (0.20, -0.45, 0.02)",
             "fault": {"joint": 3, "kind": "locked", "angle_deg": 70.0},
             "task": {"task": "point_to_point", "target_m": v(P2P_END)}},
            {"id": "j4", "title": "Joint 4 locked at 200 deg, pick at A, place at C",
             "fault": {"joint": 4, "kind": "locked", "angle_deg": 200.0},
             "task": {"task": "pick_and_place", "pick_m": v(POINT_A), "place_m": v(POINT_C)}},
            {"id": "offset", "title": "Encoder of joint 2 reads 3 deg off",
             "fault": {"joint": 2, "kind": "encoder_offset", "offset_deg": 3.0},
             "task": {"task": "point_to_point", "target_m": v(P2P_END)}}
        ]
    }))
}

#[utoipa::path(
    post,
    path = "/api/sweep",
    tag = "plans",
    summary = "Technician or trainer: the paper's Table II sweep (planning only; nothing moves)",
    responses((status = 200, description = "the sweep", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// The Table II sweep (technician or trainer): planning only, nothing moves.
pub async fn sweep(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician, Role::Trainer], "running the sweep")?;
    let robot = state.robot.clone();
    let joints: Vec<usize> = (1..=N_JOINTS).collect();
    let angles: Vec<f64> = vlink_engine::scenario::TABLE2_ANGLES_DEG
        .iter()
        .map(|a| a.to_radians())
        .collect();
    let started = std::time::Instant::now();
    let cells = tokio::task::spawn_blocking(move || {
        vlink_engine::scenario::sweep(&robot, &joints, &angles, &PlanOptions::default())
    })
    .await
    .map_err(AppError::internal)?;
    let out = crate::wire::Sweep {
        cells: cells.iter().map(Into::into).collect(),
    };
    let mut v = serde_json::to_value(&out).map_err(AppError::internal)?;
    v["angles_deg"] = json!(vlink_engine::scenario::TABLE2_ANGLES_DEG);
    v["secs"] = json!(started.elapsed().as_secs_f64());
    Ok(Json(v))
}

#[utoipa::path(
    get,
    path = "/api/openapi.json",
    tag = "system",
    summary = "This document",
    responses((status = 200, description = "the OpenAPI document", body = Object), (status = "4XX", description = "refused: {error, detail}", body = super::openapi::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = super::openapi::ErrorBody)),
)]
pub async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(super::openapi::document())
}

/// `vlink user add`: hashes a password read from standard input.
pub fn add_user(
    data_dir: &std::path::Path,
    name: &str,
    role: &str,
    password: &str,
) -> Result<(), String> {
    if Role::parse(role).is_none() {
        return Err(format!(
            "--role: '{role}' is not viewer, technician or trainer"
        ));
    }
    if name.is_empty()
        || name.len() > 64
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
    {
        return Err(format!(
            "user name '{name}': 1-64 letters, digits, '_', '-' or '.'"
        ));
    }
    if password.chars().count() < 8 {
        return Err("the password must have at least 8 characters".into());
    }
    let db = super::db::Db::open(data_dir)?;
    db.add_user(name, role, &hash_password(password)?)
        .map_err(|e| e.to_string())?;
    db.audit(
        "cli",
        "system",
        "user_added",
        &format!("{name} as {role}"),
        None,
    )
    .map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use vlink_vision::detect::Detection;
    use vlink_vision::pipeline::Observed;
    use vlink_vision::sim::{SimCell, SimConfig};

    /// A cell and an execution seen by it: the arm moves joint 1 and 2 by a few degrees from home
    /// with joint 4 truly stuck at `true_deg` (its encoder dead, reading 0), the camera sees the
    /// tag where `cell` puts it. The last `rest` frames are at the end.
    fn seen(true_deg: f64, rest: usize) -> (vlink_engine::Robot, Cell, Joints, Vec<Observed>) {
        let robot = vlink_engine::arms::jaco2();
        let sim = SimCell::new(robot.clone(), SimConfig::default()).expect("sim");
        let cell = Cell {
            hand_eye: sim.nominal.hand_eye,
            intrinsics: sim.nominal.intrinsics,
            tag_size_m: sim.config.tag_size_m,
            uncertainty: None,
            layout: Vec::new(),
        };
        let mut start = robot.home;
        start[3] = true_deg.to_radians();
        let mut end = start;
        end[0] += 4f64.to_radians();
        end[1] -= 3f64.to_radians();
        let n = 40;
        let obs = (0..n + rest)
            .map(|k| {
                let s = (k.min(n) as f64) / n as f64;
                let q: Joints = std::array::from_fn(|i| start[i] + s * (end[i] - start[i]));
                let corners = vlink_engine::camera::project_tag(
                    &cell.intrinsics,
                    &cell.camera_from_tag(&robot, &q, 0),
                    cell.tag_size_m,
                )
                .expect("the tag in front of the camera");
                let mut reading = q;
                reading[3] = 0.0;
                Observed {
                    q_reading: reading,
                    t_secs: k as f64 / 30.0,
                    detection: Some(Detection {
                        id: 0,
                        family: "tag36h11".into(),
                        corners_px: std::array::from_fn(|i| {
                            [corners[i].x + 0.5, corners[i].y + 0.5]
                        }),
                        hamming: 0,
                        decision_margin: 50.0,
                    }),
                    others: Vec::new(),
                    pose: None,
                    windowed: false,
                }
            })
            .collect();
        (robot, cell, end, obs)
    }

    /// [`judge`] with the pipeline believing joint 4 at `believed_deg`: the plan ends on `end`
    /// with joint 4 at that angle, at the tool point there; the encoders read `end_reading`.
    fn judged(
        (robot, cell): (&vlink_engine::Robot, &Cell),
        end: &Joints,
        believed_deg: f64,
        end_reading: &Joints,
        obs: &[Observed],
    ) -> Value {
        let mut plan_end = *end;
        plan_end[3] = believed_deg.to_radians();
        let target = robot.fk(&plan_end).translation.vector;
        judge(
            robot,
            cell,
            4,
            believed_deg.to_radians(),
            (&plan_end, &target),
            end_reading,
            obs,
        )
    }

    fn last_reading(obs: &[Observed]) -> Joints {
        obs.last().expect("frames").q_reading
    }

    #[test]
    fn the_camera_verifies_an_execution_the_model_explains() {
        let (robot, cell, end, obs) = seen(200.0, 10);
        let v = judged((&robot, &cell), &end, 200.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], true, "{v}");
        assert!(v["median_px"].as_f64().expect("px") < 1e-6, "{v}");
        assert!(v["tool_vs_model_mm"].as_f64().expect("mm") < 0.01, "{v}");
        assert!(v["end_error_mm"].as_f64().expect("mm") < 1e-6, "{v}");
        assert!(v["end_camera_frames"].as_u64().expect("n") >= 10, "{v}");
        assert!(v["end_camera_error_mm"].as_f64().expect("mm") < 0.01, "{v}");
    }

    #[test]
    fn each_figure_can_refuse_and_not_a_number_always_does() {
        let good = Figures {
            median_px: 0.3,
            median_tool_mm: 2.5,
            end_dev_rad: 1e-4,
            end_model_mm: 0.2,
            end_camera_mm: Some(3.0),
        };
        assert_eq!(refusal(&good), None);
        assert_eq!(
            refusal(&Figures {
                end_camera_mm: None,
                ..good
            }),
            None,
            "the camera need not see the end"
        );
        let cases: [(Figures, &str); 5] = [
            (
                Figures {
                    median_px: 3.0,
                    ..good
                },
                "px",
            ),
            (
                Figures {
                    median_tool_mm: 10.5,
                    ..good
                },
                "from where the model does",
            ),
            (
                Figures {
                    end_dev_rad: 2e-3,
                    ..good
                },
                "deg from the plan's last waypoint",
            ),
            (
                Figures {
                    end_model_mm: 1.2,
                    ..good
                },
                "mm from the plan's last waypoint",
            ),
            (
                Figures {
                    end_camera_mm: Some(10.5),
                    ..good
                },
                "the camera puts the tool",
            ),
        ];
        for (f, needle) in cases {
            let why = refusal(&f).expect("refused");
            assert!(why.contains(needle), "{why}");
        }
        for nan in [
            Figures {
                median_px: f64::NAN,
                ..good
            },
            Figures {
                median_tool_mm: f64::NAN,
                ..good
            },
            Figures {
                end_dev_rad: f64::NAN,
                ..good
            },
            Figures {
                end_model_mm: f64::NAN,
                ..good
            },
            Figures {
                end_camera_mm: Some(f64::NAN),
                ..good
            },
        ] {
            assert!(refusal(&nan).is_some());
        }
    }

    #[test]
    fn the_camera_refuses_an_execution_on_a_wrong_angle_or_short_of_its_end() {
        // The pipeline believes joint 4 at 203 deg; the arm is at 200: the tag is elsewhere.
        let (robot, cell, end, obs) = seen(200.0, 10);
        let v = judged((&robot, &cell), &end, 203.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], false, "{v}");
        assert!(v["median_px"].as_f64().expect("px") >= 3.0, "{v}");
        assert!(v["reason"].as_str().unwrap_or("").contains("px"), "{v}");
        // The arm stopped short: the last frames are not on the plan's last waypoint.
        let (robot, cell, end, mut obs) = seen(200.0, 0);
        obs.truncate(obs.len() - 3);
        let v = judged((&robot, &cell), &end, 200.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], false, "{v}");
        assert!(
            v["reason"]
                .as_str()
                .unwrap_or("")
                .contains("from the plan's last waypoint"),
            "{v}"
        );
        // Too few frames with the tag.
        let (robot, cell, end, obs) = seen(200.0, 0);
        let v = judged((&robot, &cell), &end, 200.0, &end, &obs[..4]);
        assert_eq!(v["verified"], false, "{v}");
        assert!(
            v["reason"].as_str().unwrap_or("").contains("at least 5"),
            "{v}"
        );
    }
}
