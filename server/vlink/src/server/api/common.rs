//! What the handlers share: the state extractor, audit rows, joint numbers from a body, the
//! believed joints, the e-stop's refusal; and how a workflow refusal becomes an API error.

use crate::server::auth::Auth;
use crate::server::db::{AuditEntry, DbError};
use crate::server::error::AppError;
use crate::server::state::AppState;
use crate::server::workflow::JointNo;
use axum::extract::State;
use std::sync::Arc;
use vlink_engine::robot::{Joints, N_JOINTS};

pub(super) type S = State<Arc<AppState>>;

/// Writes the audit row of an action before it takes effect: a write that fails refuses the
/// action (the caller holds the workflow's lock, so nothing changes in between).
pub(super) fn audit(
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
pub(super) fn entry(who: &Auth, action: &str, detail: &str, hash: Option<&str>) -> AuditEntry {
    AuditEntry {
        user: who.user.clone(),
        role: who.role.name().into(),
        action: action.into(),
        detail: detail.into(),
        plan_hash: hash.map(str::to_string),
    }
}

/// Logs a write the cell's events make (the event happened whatever the database says).
pub(super) fn log_failed(what: &str, r: Result<(), DbError>) {
    if let Err(e) = r {
        tracing::error!(error = %e, "could not record {what}");
    }
}

pub(super) fn check_joint(j: i64) -> Result<JointNo, AppError> {
    JointNo::new(j).ok_or_else(|| {
        AppError::bad_request(
            "unknown_joint",
            format!("unknown joint {j}: joints are numbered 1 to {N_JOINTS}"),
        )
    })
}

/// Where the arm is, as the pipeline knows it: the encoder readings, with the broken joint at
/// its recovered angle when there is one (`lock`: 1-based joint, rad).
pub(super) fn believed_joints(state: &AppState, lock: Option<(JointNo, f64)>) -> Joints {
    let readings = state.cell.arm.state().borrow().measured_rad();
    crate::server::workflow::believed(&readings, lock)
}

/// Refuses (409) while the arm's driver is lost, or the cell holds after an e-stop.
/// Refuses `what` (a run or a measurement that needs the camera's frames) while the camera gives
/// none: before its first frame, or for over [`crate::server::rig::CAMERA_STALLED_SECS`].
pub(super) fn refuse_unless_camera_live(state: &AppState, what: &str) -> Result<(), AppError> {
    match state
        .cell
        .camera
        .observations()
        .stalled(state.cell.camera.name())
    {
        Some(why) => Err(AppError::conflict(format!(
            "{what} needs the camera's frames, and {why}"
        ))),
        None => Ok(()),
    }
}

pub(super) fn refuse_unless_arm_ready(state: &AppState, what: &str) -> Result<(), AppError> {
    let link = state.cell.arm.link().borrow().clone();
    if !link.connected {
        return Err(AppError::conflict(format!(
            "{what} is not possible while the arm's driver is disconnected ({}): nothing moves until it is back, and plans from before must be approved again",
            link.reason.as_deref().unwrap_or("no word from it")
        )));
    }
    if state.cell.arm.state().borrow().estopped {
        return Err(AppError::conflict(format!(
            "{what} is not possible while the arm is e-stopped: release the e-stop first"
        )));
    }
    Ok(())
}

impl From<crate::server::workflow::Refused> for AppError {
    fn from(r: crate::server::workflow::Refused) -> Self {
        match r {
            crate::server::workflow::Refused::NotFound(s) => AppError::not_found(s),
            crate::server::workflow::Refused::Conflict(s) => AppError::conflict(s),
        }
    }
}

/// A previewed plan as it is stored and answered: its content hash over `adapted` (what the
/// technician approves), its text, the trajectory's times and joints.
pub(super) struct Previewed {
    hash: String,
    text: String,
    times: Vec<f64>,
    qs: Vec<Joints>,
}

/// What a previewed plan is stored with besides [`Previewed`]: its kind, the answer's JSON,
/// whether it validated, its gripper steps and end point, the epochs it was planned in, and its
/// audit entry (the detail follows the plan's id).
pub(super) struct ToStore<'a> {
    pub(super) kind: crate::server::workflow::PlanKind,
    pub(super) json: &'a serde_json::Value,
    pub(super) ok: bool,
    pub(super) grips: Vec<crate::server::rig::GripStep>,
    pub(super) target_m: [f64; 3],
    pub(super) epoch: u64,
    pub(super) link_epoch: u64,
    pub(super) action: &'static str,
    pub(super) detail: String,
}

impl Previewed {
    pub(super) fn of(
        json: &serde_json::Value,
        waypoints: &[vlink_engine::plan::Waypoint],
    ) -> Result<Self, AppError> {
        use sha2::Digest;
        Ok(Self {
            hash: format!(
                "{:x}",
                sha2::Sha256::digest(serde_json::to_vec(&json["adapted"])?)
            ),
            text: serde_json::to_string(json)?,
            times: waypoints.iter().map(|w| w.t_secs).collect(),
            qs: waypoints.iter().map(|w| w.q).collect(),
        })
    }

    /// Stores the plan, with its audit row, before it exists for anyone (a plan that is not in
    /// the database cannot be approved), and makes it the workflow's preview: its id and hash.
    pub(super) fn store(
        self,
        state: &AppState,
        who: &Auth,
        s: ToStore<'_>,
    ) -> Result<(String, String), AppError> {
        let Self {
            hash,
            text,
            times,
            qs,
        } = self;
        let id = state.lock_workflow()?.preview(s.epoch, |id| {
            state.db.save_plan(
                id,
                &hash,
                &text,
                &entry(who, s.action, &format!("{id} {}", s.detail), Some(&hash)),
            )?;
            Ok::<_, AppError>(crate::server::workflow::PlanRecord {
                id: id.to_string(),
                kind: s.kind,
                hash: hash.clone(),
                json: s.json.clone(),
                ok: s.ok,
                times,
                qs,
                grips: s.grips,
                target_m: s.target_m,
                epoch: s.epoch,
                link_epoch: s.link_epoch,
                status: crate::server::workflow::PlanStatus::Previewed,
            })
        })?;
        Ok((id, hash))
    }

    /// The API's answer for it.
    pub(super) fn answer(
        id: String,
        hash: String,
        ok: bool,
        json: serde_json::Value,
    ) -> super::answers::PlanAnswer {
        super::answers::PlanAnswer {
            id,
            hash,
            ok: Some(ok),
            status: None,
            status_reason: None,
            plans: json,
            offer: None,
        }
    }
}
