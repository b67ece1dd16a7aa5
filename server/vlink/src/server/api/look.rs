//! The recovery's look motion: when the camera does not see the tag where the arm stopped, or
//! one view leaves the interval wide (the recovery says `look_advised`), the healthy joints
//! visit a few nearby configurations from which the tag is in view for every angle the locked
//! joint may have. A plan like any other: previewed, approved by its hash, executed
//! (`/api/plans/{id}/approve`, `execute`); the recovery is then fitted over the frames taken
//! while the arm held still at every configuration. Only through the `Arm` and `Camera`
//! interfaces: the same motion in the simulated cell and on a real arm.

use super::answers::PlanAnswer;
use super::calibration_run::{frames_at_holds, HoldOut};
use super::common::{
    believed_joints, refuse_unless_arm_ready, refuse_unless_camera_live, Previewed, ToStore, S,
};
use super::recovery::{frame_of, pipeline_cell, recover_from};
use crate::server::auth::{Auth, Role};
use crate::server::db::AuditEntry;
use crate::server::error::AppError;
use crate::server::state::AppState;
use crate::server::workflow::{JointNo, PlanKind, PlanStatus, Recovery};
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use std::sync::Arc;
use vlink_engine::calibration_run::Hold;
use vlink_engine::look::{plan_look, LookOptions};
use vlink_engine::recover::Frame;
use vlink_engine::robot::Joints;
use vlink_engine::PlanOptions;

/// The speed scale a look moves at, by default (of every joint's limits).
pub const LOOK_SPEED_SCALE: f64 = 0.25;
/// With no estimate yet, the locked joint is taken within this of the controller's last
/// command to it (deg): a joint that failed while moving stopped near where it was sent.
pub const UNKNOWN_RANGE_DEG: f64 = 15.0;
/// With an estimate, the look keeps the tag in view over this many of its interval's
/// half-widths around it (and at least 1 deg each side).
const INTERVALS: f64 = 3.0;

/// What a look motion may be asked (every field optional): its configurations besides the
/// start (1 to 8, default 3), the largest change of a healthy joint (2 to 30 deg, default 12),
/// the hold at each (0.2 to 10 s, default 1.5), its speed (0.05 to 1 of the limits, default
/// 0.25).
#[derive(Debug, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LookBody {
    poses: Option<usize>,
    reach_deg: Option<f64>,
    hold_secs: Option<f64>,
    speed_scale: Option<f64>,
}

fn in_range(name: &str, v: Option<f64>, lo: f64, hi: f64) -> Result<(), AppError> {
    match v {
        Some(x) if !(x.is_finite() && (lo..=hi).contains(&x)) => Err(AppError::bad_request(
            "out_of_range",
            format!("{name} {x} must be in [{lo}, {hi}]"),
        )),
        _ => Ok(()),
    }
}

/// An empty body asks for the defaults; another is checked field by field.
fn look_body(body: &[u8]) -> Result<LookBody, AppError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(LookBody::default());
    }
    // The field a wrong value is in, named.
    let b: LookBody = serde_path_to_error::deserialize(&mut serde_json::Deserializer::from_slice(
        body,
    ))
    .map_err(|e| {
        AppError::bad_request(
            "invalid_body",
            format!("the look's body, at {}: {}", e.path(), e.inner()),
        )
    })?;
    if let Some(n) = b.poses {
        if !(1..=8).contains(&n) {
            return Err(AppError::bad_request(
                "out_of_range",
                format!("poses {n} must be in [1, 8]"),
            ));
        }
    }
    in_range("reach_deg", b.reach_deg, 2.0, 30.0)?;
    in_range("hold_secs", b.hold_secs, 0.2, 10.0)?;
    in_range("speed_scale", b.speed_scale, 0.05, 1.0)?;
    Ok(b)
}

/// What the look's plan shows: the trajectory as any plan's (`adapted`: the console previews it
/// the same way and its hash covers it), the configurations and holds, and the locked joint's
/// angle it was planned with and the range the tag stays in view over.
#[derive(Debug, Serialize)]
struct LookOut {
    kind: &'static str,
    adapted: crate::wire::PlanOut,
    poses_deg: Vec<[f64; 6]>,
    holds: Vec<HoldOut>,
    joint: JointNo,
    planned_with_deg: f64,
    range_deg: [f64; 2],
    /// Whether the camera sees the tag from the start for every angle of the range (if not,
    /// the start's frames may hold no tag: the others make the recovery).
    start_sees_tag: bool,
    request: LookRequest,
}

#[derive(Debug, Serialize)]
struct LookRequest {
    task: &'static str,
    poses: usize,
    reach_deg: f64,
    hold_secs: f64,
    speed_scale: f64,
}

#[utoipa::path(
    post,
    path = "/api/recovery/look",
    tag = "recovery",
    request_body(content = Option<LookBody>, description = "optional: poses, reach_deg, hold_secs, speed_scale"),
    summary = "Technician: plan a look motion of the healthy joints (the locked joint at its estimate) from which the camera sees the tag for every angle the joint may have; approve it by its hash, execute it, and the angle is recovered over every configuration seen",
    responses((status = 201, description = "the previewed look: its id and content hash", body = super::answers::PlanAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn plan_look_motion(
    State(state): S,
    who: Auth,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<PlanAnswer>), AppError> {
    who.require(&[Role::Technician], "a look motion")?;
    let asked = look_body(&body)?;
    let (inputs, epoch, estimate) = {
        let w = state.lock_workflow()?;
        let got = w.look_inputs()?;
        refuse_unless_arm_ready(&state, "a look motion")?;
        got
    };
    // The look is for the camera's frames: a camera that gives none cannot be looked through.
    refuse_unless_camera_live(&state, "a look motion")?;
    let joint = inputs.joint;
    let j = joint.index();
    let (center, half) = match estimate {
        Some((a, ci)) => (a, (INTERVALS * ci).max(1f64.to_radians())),
        None => (
            state.cell.arm.state().borrow().q_cmd_deg[j].to_radians(),
            UNKNOWN_RANGE_DEG.to_radians(),
        ),
    };
    let (lo, hi) = state.robot.joints[j]
        .limits
        .unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
    let range = ((center - half).max(lo), (center + half).min(hi));
    let start = believed_joints(&state, Some((joint, center)));
    let cell = pipeline_cell(&inputs.calibration, &state.cell.camera.tag());
    let defaults = LookOptions::default();
    let opts = LookOptions {
        poses: asked.poses.unwrap_or(defaults.poses),
        reach_rad: asked.reach_deg.map_or(defaults.reach_rad, f64::to_radians),
        hold_secs: asked.hold_secs.unwrap_or(defaults.hold_secs),
        ..defaults
    };
    let speed_scale = asked.speed_scale.unwrap_or(LOOK_SPEED_SCALE);
    let plan_opts = PlanOptions {
        speed_scale,
        ..PlanOptions::default()
    };
    let robot = state.robot.clone();
    let link_epoch = state.cell.arm.link().borrow().epoch;
    let run = tokio::task::spawn_blocking(move || {
        plan_look(&robot, &cell, &start, j, range, &opts, &plan_opts)
    })
    .await?
    .map_err(|e| AppError::conflict(e.to_string()))?;
    let out = LookOut {
        kind: "look",
        adapted: crate::wire::PlanOut::motion(&state.robot, &run.waypoints, &run.report),
        poses_deg: run.poses.iter().map(|q| q.map(f64::to_degrees)).collect(),
        holds: HoldOut::all(&run.holds),
        joint,
        planned_with_deg: center.to_degrees(),
        range_deg: [range.0.to_degrees(), range.1.to_degrees()],
        start_sees_tag: run.start_sees_tag,
        request: LookRequest {
            task: "look",
            poses: opts.poses,
            reach_deg: opts.reach_rad.to_degrees(),
            hold_secs: opts.hold_secs,
            speed_scale,
        },
    };
    let json = serde_json::to_value(&out)?;
    let ok = run.report.ok;
    let (id, hash) = Previewed::of(&json, &run.waypoints)?.store(
        &state,
        &who,
        ToStore {
            kind: PlanKind::Look {
                joint,
                estimate_rad: center,
                poses: run.poses.clone(),
                holds: run.holds.clone(),
            },
            json: &json,
            ok,
            grips: Vec::new(),
            target_m: state.robot.fk(&start).translation.vector.into(),
            epoch,
            link_epoch,
            action: "look_previewed",
            detail: format!(
                "joint {joint} at {:.2} deg, {} configurations ok={ok}",
                center.to_degrees(),
                run.poses.len()
            ),
        },
    )?;
    Ok((
        StatusCode::CREATED,
        Json(Previewed::answer(id, hash, ok, json)),
    ))
}

/// The look `id` ended at its start: the recovery over the frames held still at every
/// configuration (the locked joint's reading ignored), stored; or why there is none (aborted
/// with the reason).
pub(super) async fn finish_look(state: Arc<AppState>, id: String) {
    let inputs = state.workflow.lock().ok().and_then(|w| {
        let cal = w.calibration()?.clone();
        match &w.plan(&id)?.kind {
            PlanKind::Look {
                joint,
                poses,
                holds,
                ..
            } => Some((*joint, poses.clone(), holds.clone(), cal)),
            _ => None,
        }
    });
    let Some((joint, poses, holds, cal)) = inputs else {
        return;
    };
    let observed = state.cell.camera.observations().snapshot();
    let cell = pipeline_cell(&cal, &state.cell.camera.tag());
    let robot = state.robot.clone();
    let commanded = state.cell.arm.state().borrow().q_cmd_deg[joint.index()].to_radians();
    let outcome = tokio::task::spawn_blocking(move || {
        recover_at_holds(&robot, &cell, &observed, (&poses, &holds), joint, commanded)
    })
    .await
    .unwrap_or_else(|e| Err(format!("the recovery failed: {e}")));
    let Ok(mut w) = state.workflow.lock() else {
        return;
    };
    let record = |o: &Result<Recovery, String>| -> Result<(), AppError> {
        match o {
            Ok(r) => {
                let detail = format!(
                    "joint {joint}: {:.4} +- {:.4} deg over {} configurations ({id})",
                    r.angle_rad.to_degrees(),
                    r.ci95_rad.to_degrees(),
                    r.configurations
                );
                state.db.save_look_recovery(
                    &serde_json::to_string(r)?,
                    &id,
                    &[
                        AuditEntry::system("cell", "angle_recovered", &detail),
                        AuditEntry::system("cell", "look_done", &id),
                    ],
                )?;
            }
            Err(reason) => state.db.set_plan_status(
                &id,
                PlanStatus::Aborted.name(),
                Some(reason),
                &[AuditEntry::system("cell", "look_failed", reason)],
            )?,
        }
        Ok(())
    };
    if let Err(e) = w.look_finished(&id, outcome, record) {
        // Not recorded: the look still ends (aborted, nothing kept), so that nothing waits.
        tracing::error!(plan = %id, error = ?e, "could not record a look motion's end");
        let _ = w.look_finished(
            &id,
            Err(format!(
                "the look motion's end could not be recorded: {}",
                e.detail
            )),
            |_| Ok::<(), AppError>(()),
        );
    }
}

/// The recovery from the frames held still at each configuration of a look, when the tag was
/// seen at rest at one configuration or more; else why not.
fn recover_at_holds(
    robot: &vlink_engine::Robot,
    cell: &vlink_engine::recover::Cell,
    observed: &[vlink_vision::pipeline::Observed],
    (poses, holds): (&[Joints], &[Hold]),
    joint: JointNo,
    commanded_rad: f64,
) -> Result<Recovery, String> {
    let at = frames_at_holds(observed, poses, holds, Some(joint.index()));
    let seen = at.iter().filter(|f| f.len() >= 2).count();
    tracing::info!(
        frames = observed.len(),
        configurations = poses.len(),
        seen,
        "look: frames at rest"
    );
    if seen == 0 {
        return Err(format!(
            "the camera saw the tag at rest at none of the look's {} configurations: nothing was recovered",
            poses.len()
        ));
    }
    let frames: Vec<Frame> = at
        .iter()
        .filter(|f| f.len() >= 2)
        .flatten()
        .map(|o| frame_of(o))
        .collect();
    recover_from(robot, cell, &frames, joint, commanded_rad)
        .map_err(|e| format!("no estimate from the look's frames: {e}"))
}
