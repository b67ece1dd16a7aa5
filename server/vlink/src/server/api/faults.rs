//! The fault: a trainer stages, clears or resets it (simulation), covers the simulated camera;
//! a technician confirms the broken joint.

use super::answers::{LensAnswer, PhaseAnswer, StagedAnswer, StagedFault};
use super::common::{audit, check_joint, S};
use crate::server::auth::{Auth, Role};
use crate::server::cell::Fault;
use crate::server::error::{finite, ApiJson, AppError};
use crate::server::workflow::Phase;
use axum::extract::State;
use axum::Json;
use serde::Deserialize;
use vlink_engine::Locks;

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
    responses((status = 200, description = "staged", body = super::answers::StagedAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn stage_fault(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<FaultBody>,
) -> Result<Json<StagedAnswer>, AppError> {
    who.require(&[Role::Trainer], "staging a fault")?;
    refuse_unless_simulated(&state, "staging a fault")?;
    let j = check_joint(b.joint)?;
    let robot = &state.robot;
    let fault = match b.kind.as_str() {
        "locked" => {
            let a = b.angle_deg.ok_or_else(|| {
                AppError::bad_request("missing_field", "a locked fault needs angle_deg")
            })?;
            finite("angle_deg", &[a])?;
            Locks::one(robot, j.get(), a.to_radians())
                .map_err(|e| AppError::bad_request("outside_limits", e.to_string()))?;
            Fault {
                joint: j.index(),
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
                joint: j.index(),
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
        let mut w = state.lock_workflow()?;
        w.stage_fault(|| {
            audit(
                &state,
                &who,
                "fault_staged",
                &format!("joint {j} {}", b.kind),
                None,
            )
        })?;
    }
    let _ = state.cell.arm.stage_fault(Some(fault));
    Ok(Json(StagedAnswer {
        staged: StagedFault {
            joint: j,
            kind: b.kind,
        },
    }))
}

#[utoipa::path(
    post,
    path = "/api/sim/reset",
    tag = "faults",
    summary = "Trainer, simulation: clear the fault and put the arm at home",
    responses((status = 200, description = "reset", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Trainer, simulation only: clears any fault and puts the simulated arm back at home, so that
/// a scenario starts where the paper's do. Refused while a plan is approved or executing.
pub async fn reset_sim(State(state): S, who: Auth) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Trainer], "resetting the simulation")?;
    refuse_unless_simulated(&state, "resetting the arm")?;
    {
        let mut w = state.lock_workflow()?;
        w.reset_sim(|| audit(&state, &who, "sim_reset", "arm at home, no fault", None))?;
    }
    let _ = state.cell.arm.stage_fault(None);
    let _ = state.cell.arm.reset_home();
    let _ = state.cell.arm.release();
    let _ = state.cell.camera.cover(false);
    Ok(Json(PhaseAnswer::new(Phase::Normal)))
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
    responses((status = 200, description = "done", body = super::answers::LensAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Trainer, simulation only: covers or uncovers the simulated camera, in any state (a camera that
/// loses the tag mid-run is what the exercise is for). A real camera is not touched.
pub async fn sim_camera(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<LensBody>,
) -> Result<Json<LensAnswer>, AppError> {
    who.require(&[Role::Trainer], "covering the simulated camera")?;
    if !state.cell.camera.can_cover() {
        return Err(AppError::conflict(
            "the camera is a real one: only the simulated camera can be covered from here",
        ));
    }
    {
        let _w = state.lock_workflow()?;
        let (action, detail) = if b.covered {
            ("camera_covered", "the simulated camera's lens covered")
        } else {
            ("camera_uncovered", "the simulated camera's lens uncovered")
        };
        audit(&state, &who, action, detail, None)?;
        state
            .cell
            .camera
            .cover(b.covered)
            .map_err(|e| AppError::conflict(e.to_string()))?;
    }
    Ok(Json(LensAnswer { covered: b.covered }))
}

#[utoipa::path(
    delete,
    path = "/api/faults",
    tag = "faults",
    summary = "Trainer: clear the fault",
    responses((status = 200, description = "cleared", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn clear_fault(State(state): S, who: Auth) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Trainer], "clearing a fault")?;
    {
        let mut w = state.lock_workflow()?;
        w.clear_fault(|| audit(&state, &who, "fault_cleared", "", None))?;
    }
    let _ = state.cell.arm.stage_fault(None);
    let _ = state.cell.arm.release();
    Ok(Json(PhaseAnswer::new(Phase::Normal)))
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
    responses((status = 200, description = "confirmed", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn confirm_joint(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<JointBody>,
) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "confirming the broken joint")?;
    let j = check_joint(b.joint)?;
    {
        let mut w = state.lock_workflow()?;
        w.confirm_joint(j, || {
            audit(&state, &who, "joint_confirmed", &format!("joint {j}"), None)
        })?;
    }
    Ok(Json(PhaseAnswer {
        joint: Some(j),
        ..PhaseAnswer::new(Phase::JointConfirmed)
    }))
}

#[utoipa::path(
    post,
    path = "/api/fault/report",
    tag = "faults",
    summary = "Technician: report a joint as faulty (a real arm's controller stopped the line with a joint fault): -> fault_suspected",
    request_body = JointBody,
    responses((status = 200, description = "suspected", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn report_fault(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<JointBody>,
) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "reporting a faulty joint")?;
    let j = check_joint(b.joint)?;
    {
        let mut w = state.lock_workflow()?;
        w.report_fault(j, || {
            audit(&state, &who, "fault_reported", &format!("joint {j}"), None)
        })?;
    }
    Ok(Json(PhaseAnswer {
        joint: Some(j),
        ..PhaseAnswer::new(Phase::FaultSuspected)
    }))
}

/// Refuses (409) what only a simulated arm can do.
fn refuse_unless_simulated(
    state: &crate::server::state::AppState,
    what: &str,
) -> Result<(), AppError> {
    let caps = state.cell.arm.capabilities();
    if caps.stage_faults && caps.reset_home {
        Ok(())
    } else {
        Err(AppError::conflict(format!(
            "{what} is for a simulated arm; this one is {}",
            state.cell.arm.name()
        )))
    }
}
