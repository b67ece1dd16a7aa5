//! Plans: preview (bounded before any work), read, approve by hash, withdraw, execute.

use super::answers::{PhaseAnswer, PlanAnswer};
use super::common::{
    believed_joints, entry, refuse_unless_arm_ready, refuse_unless_camera_live, Previewed, ToStore,
    S,
};
use super::events::stopped_by_the_arm;
use crate::server::auth::{Auth, Role};
use crate::server::error::{finite, ApiJson, ApiPath, AppError};
use crate::server::rig::{GripStep, Motion};
use crate::server::workflow::JointNo;
use crate::server::workflow::Phase;
use crate::server::workflow::{PlanKind, PlanStatus, PlanningInputs};
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Deserialize;
use serde_json::Value;
use vlink_engine::plan::{compare_with_offer, PlanOptions, Task};
use vlink_engine::robot::{nearest_turn, Joints, N_JOINTS};
use vlink_engine::Locks;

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
    responses((status = 201, description = "the previewed plan: its id and content hash", body = super::answers::PlanAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn create_plan(
    State(state): S,
    who: Auth,
    ApiJson(b): ApiJson<PlanBody>,
) -> Result<(StatusCode, Json<PlanAnswer>), AppError> {
    who.require(&[Role::Technician], "planning")?;
    // Every number bounded before any work (and before the workflow is asked).
    let (task, speed_scale) = checked_task(&state.robot, &b)?;
    let PlanningInputs {
        joint,
        angle_rad: angle,
        epoch,
    } = {
        let w = state.lock_workflow()?;
        let inputs = w.planning_inputs()?;
        refuse_unless_arm_ready(&state, "planning")?;
        inputs
    };
    let robot = state.robot.clone();
    let link_epoch = state.cell.arm.link().borrow().epoch;
    let start = believed_joints(&state, Some((joint, angle)));
    let locks =
        Locks::one(&robot, joint.get(), angle).map_err(|e| AppError::conflict(e.to_string()))?;
    let opts = PlanOptions {
        speed_scale,
        ..PlanOptions::default()
    };
    // When the adapted plan fails, the nearest task found that validates is offered with it: a
    // new request for the technician to preview and approve, never applied here.
    let (c, offer) = tokio::task::spawn_blocking(move || {
        compare_with_offer(&robot, &start, &task, &locks, &opts)
    })
    .await?
    .map_err(|e| AppError::bad_request("invalid_task", e.to_string()))?;
    let wire = crate::wire::Comparison::new(&state.robot, &task, &c, offer.as_ref(), speed_scale);
    let json = serde_json::to_value(&wire)?;
    let ok = c.adapted.report.ok;
    let (id, hash) = Previewed::of(&json, &c.adapted.waypoints)?.store(
        &state,
        &who,
        ToStore {
            kind: PlanKind::Task,
            json: &json,
            ok,
            grips: grip_steps(&c.adapted.waypoints),
            target_m: c
                .adapted
                .waypoints
                .last()
                .map(|w| w.target_position_m.into())
                .unwrap_or([0.0; 3]),
            epoch,
            link_epoch,
            action: "plan_previewed",
            detail: format!("ok={ok}"),
        },
    )?;
    Ok((
        StatusCode::CREATED,
        Json(PlanAnswer {
            id,
            hash,
            ok: Some(ok),
            status: None,
            status_reason: None,
            offer: json.get("offer").cloned(),
            plans: json,
        }),
    ))
}

#[utoipa::path(
    get,
    path = "/api/plans/{id}",
    tag = "plans",
    summary = "A plan: its three plans, validation report and latest status",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "the plan", body = super::answers::PlanAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_plan(
    State(state): S,
    _who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<PlanAnswer>, AppError> {
    if let Some(p) = state.lock_workflow()?.plan(&id) {
        return Ok(Json(PlanAnswer {
            id: p.id.clone(),
            hash: p.hash.clone(),
            ok: Some(p.ok),
            status: Some(p.status.name().to_string()),
            status_reason: None,
            plans: p.json.clone(),
            offer: None,
        }));
    }
    // A plan of an earlier run: as it was stored, with its last status.
    match state.db.plan(&id)? {
        Some(row) => {
            let plans = serde_json::from_str::<Value>(&row.json).unwrap_or(Value::Null);
            Ok(Json(PlanAnswer {
                ok: plans.pointer("/adapted/ok").and_then(Value::as_bool),
                id,
                hash: row.hash,
                status: Some(row.status),
                status_reason: row.reason,
                plans,
                offer: None,
            }))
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

#[utoipa::path(
    post,
    path = "/api/plans/{id}/approve",
    tag = "plans",
    summary = "Technician: approve the plan being previewed by its content hash",
    request_body = ApproveBody,
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "approved", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn approve(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
    ApiJson(b): ApiJson<ApproveBody>,
) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "approving a plan")?;
    let mut w = state.lock_workflow()?;
    w.approve(&id, &b.hash, |p| {
        refuse_unless_arm_ready(&state, "approving a plan")?;
        state
            .db
            .set_plan_status(
                &id,
                PlanStatus::Approved.name(),
                None,
                &[entry(&who, "plan_approved", &id, Some(&p.hash))],
            )
            .map_err(AppError::from)
    })?;
    Ok(Json(PhaseAnswer::plan(Phase::Approved, &id)))
}

#[utoipa::path(
    post,
    path = "/api/plans/{id}/withdraw",
    tag = "plans",
    summary = "Technician: withdraw the approval of the approved plan (it is previewed again; nothing moves)",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "the approval is withdrawn", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Approving and executing are two acts: between them the technician may change their mind.
pub async fn withdraw(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "withdrawing an approval")?;
    let mut w = state.lock_workflow()?;
    let reason = format!("approval withdrawn by {}", who.user);
    w.withdraw(&id, |p| {
        state
            .db
            .set_plan_status(
                &id,
                PlanStatus::Previewed.name(),
                Some(&reason),
                &[entry(&who, "plan_approval_withdrawn", &id, Some(&p.hash))],
            )
            .map_err(AppError::from)
    })?;
    Ok(Json(PhaseAnswer::plan(Phase::PlanPreviewed, &id)))
}

#[utoipa::path(
    post,
    path = "/api/plans/{id}/execute",
    tag = "plans",
    summary = "Technician: execute the approved plan",
    params(("id" = String, Path, description = "a plan id such as plan-1")),
    responses((status = 200, description = "executing", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn execute(
    State(state): S,
    who: Auth,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "executing a plan")?;
    // One hold of the workflow's lock from the checks to the command: two requests cannot both
    // start it.
    let mut w = state.lock_workflow()?;
    let (p, lock) = w.ready_to_execute(&id)?;
    refuse_unless_arm_ready(&state, "executing")?;
    // Every run is judged by the camera (a task's verification, a calibration run's or a look's
    // samples): none starts that the camera could not see.
    refuse_unless_camera_live(&state, "executing")?;
    let link_epoch = state.cell.arm.link().borrow().epoch;
    if p.link_epoch != link_epoch {
        return Err(AppError::conflict(format!(
            "{id} was planned before the arm's driver was lost and found again (link {} then, {link_epoch} now): plan and approve it again",
            p.link_epoch
        )));
    }
    // The arm must be where the plan starts: within 0.01 rad, continuous joints normalised.
    let now = believed_joints(&state, lock);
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
                JointNo::from_index(i).map_or(0, JointNo::get)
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
    w.begin_execution(&id, |p| {
        state
            .db
            .set_plan_status(
                &id,
                PlanStatus::Executing.name(),
                None,
                &[entry(&who, "plan_executing", &id, Some(&p.hash))],
            )
            .map_err(AppError::from)
    })?;
    state.cell.camera.observations().clear();
    if let Err(e) = state.cell.arm.execute(
        &id,
        p.link_epoch,
        lock.map(|(j, _)| j),
        Motion {
            times: p.times.clone(),
            qs,
            grips: p.grips.clone(),
        },
    ) {
        // The arm did not take it: nothing moves, and the plan is recorded stopped.
        drop(w);
        stopped_by_the_arm(&state, &id, &e.to_string());
        return Err(AppError::conflict(format!("the arm refused {id}: {e}")));
    }
    drop(w);
    Ok(Json(PhaseAnswer {
        duration_secs: Some(p.times.last().copied().unwrap_or(0.0)),
        ..PhaseAnswer::plan(Phase::Executing, &id)
    }))
}

/// Where the plan's fingers close and open: the grip's and the release's waypoints end the
/// gripper's hold, which starts at the waypoint before (the arm holding still there).
pub(super) fn grip_steps(waypoints: &[vlink_engine::plan::Waypoint]) -> Vec<GripStep> {
    use vlink_engine::plan::Segment;
    waypoints
        .iter()
        .enumerate()
        .skip(1)
        .filter_map(|(i, w)| match w.segment {
            Segment::Grip => Some(GripStep {
                waypoint: i - 1,
                close: true,
                target_m: w.target_position_m.into(),
            }),
            Segment::Release => Some(GripStep {
                waypoint: i - 1,
                close: false,
                target_m: w.target_position_m.into(),
            }),
            _ => None,
        })
        .collect()
}
