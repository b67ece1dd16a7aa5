//! The system's reads: health, the state document (also streamed on /ws/state), the audit,
//! the arm's URDF, the scenarios, the Table II sweep and the OpenAPI document.

use super::answers::{
    AuditAnswer, CalibrationView, CameraView, HealthAnswer, ServerView, StateDoc, WorkflowView,
};
use super::common::S;
use crate::server::auth::{Auth, Role};
use crate::server::error::AppError;
use crate::server::state::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};
use vlink_engine::plan::PlanOptions;
use vlink_engine::robot::N_JOINTS;

#[utoipa::path(
    get,
    path = "/api/health",
    tag = "system",
    summary = "Liveness: the server, its camera and arm",
    responses((status = 200, description = "the server is up", body = super::answers::HealthAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
)]
pub async fn health(State(state): S) -> Json<HealthAnswer> {
    Json(HealthAnswer {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
        camera: state.cell.camera.name().to_string(),
        arm: state.robot.name.clone(),
        driver: state.cell.arm.name().to_string(),
        capabilities: state.cell.arm.capabilities(),
        link: state.cell.arm.link().borrow().clone(),
    })
}

pub fn state_doc(state: &AppState) -> StateDoc {
    let joints = state.cell.arm.state().borrow().clone();
    let mut lock = None;
    let workflow = state.workflow.lock().ok().map(|w| {
        lock = w.belief_lock();
        WorkflowView {
            phase: w.phase(),
            epoch: w.epoch(),
            suspected_joint: w.suspected_joint(),
            confirmed_joint: w.confirmed_joint(),
            calibration: w.calibration().map(|c| CalibrationView {
                method: c.method.clone(),
                rms_px: Some(c.rms_px).filter(|r| r.is_finite()),
                base_from_camera: vlink_vision::bundle::to_rows(&c.hand_eye.base_from_camera),
                tool_from_tag: vlink_vision::bundle::to_rows(&c.hand_eye.tool_from_tag),
            }),
            recovery: w.recovery().cloned(),
            current_plan: w.current_plan().map(str::to_string),
            verification: w.verification().cloned(),
            abort_reason: w.abort_reason().map(str::to_string),
        }
    });
    let believed_deg =
        crate::server::workflow::believed(&joints.measured_rad(), lock).map(f64::to_degrees);
    StateDoc {
        workflow,
        believed_deg,
        joints,
        link: state.cell.arm.link().borrow().clone(),
        camera: CameraView {
            // The camera's latest frames: how many in a row have not shown the tag (a run that
            // loses it is warned of before its verification fails).
            frames: state.cell.camera.observations().frames(),
            tag_in_view: state.cell.camera.observations().tag_in_view(),
            frame_age_secs: state.cell.camera.observations().frame_age_secs(),
            frames_without_tag: state.cell.camera.observations().frames_without_tag(),
            lens_covered: state.cell.camera.covered(),
        },
        server: ServerView {
            started_unix: state.started_unix,
            records: state.db.writes(),
        },
    }
}

#[utoipa::path(
    get,
    path = "/api/state",
    tag = "system",
    summary = "The workflow's state, the joints, the fault, the calibration, the recovery and the current plan",
    responses((status = 200, description = "the state", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_state(State(state): S, _who: Auth) -> Json<StateDoc> {
    Json(state_doc(&state))
}

#[utoipa::path(
    get,
    path = "/api/audit",
    tag = "system",
    summary = "The audit log, newest first (500 rows)",
    responses((status = 200, description = "the entries", body = super::answers::AuditAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn audit_log(State(state): S, _who: Auth) -> Result<Json<AuditAnswer>, AppError> {
    Ok(Json(AuditAnswer {
        entries: state.db.audit_log(500)?,
    }))
}

#[utoipa::path(
    get,
    path = "/api/robot.urdf",
    tag = "system",
    summary = "The arm as URDF (joint positions: actuator angles, rad)",
    responses((status = 200, description = "the URDF", content_type = "application/xml", body = String), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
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
    responses((status = 200, description = "the scenarios", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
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
    responses((status = 200, description = "the sweep", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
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
    .await?;
    let out = crate::wire::Sweep {
        cells: cells.iter().map(Into::into).collect(),
    };
    let mut v = serde_json::to_value(&out)?;
    v["angles_deg"] = json!(vlink_engine::scenario::TABLE2_ANGLES_DEG);
    v["secs"] = json!(started.elapsed().as_secs_f64());
    Ok(Json(v))
}
