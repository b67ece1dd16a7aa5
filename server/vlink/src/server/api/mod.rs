//! The HTTP API, one module per resource. A handler checks the role, parses the body into a
//! typed request, calls the engine off the async runtime when it computes, calls one method of
//! the workflow (which owns every phase change), stores and audits, and answers.

use super::auth::Auth;
use super::db::{AuditEntry, DbError};
use super::error::AppError;
use super::workflow::JointNo;
use super::AppState;
use axum::extract::State;
use std::sync::Arc;
use vlink_engine::robot::{Joints, N_JOINTS};

pub mod calibration;
pub mod estop;
pub mod events;
pub mod faults;
pub mod plans;
pub mod recordings;
pub mod recovery;
pub mod session;
pub mod system;
pub mod users;
pub mod verify;

pub use self::{
    calibration::*, estop::*, events::*, faults::*, plans::*, recordings::*, recovery::*,
    session::*, system::*, users::*,
};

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

fn check_joint(j: i64) -> Result<JointNo, AppError> {
    JointNo::new(j).ok_or_else(|| {
        AppError::bad_request(
            "unknown_joint",
            format!("unknown joint {j}: joints are numbered 1 to {N_JOINTS}"),
        )
    })
}

/// Where the arm is, as the pipeline knows it: the encoder readings, the broken joint at its
/// recovered angle.
fn believed_joints(state: &AppState, joint: JointNo, angle: f64) -> Joints {
    let m = state.cell.arm.state().borrow().q_measured_deg;
    super::workflow::believed(&m.map(f64::to_radians), Some((joint, angle)))
}

/// Refuses (409) while the cell holds after an e-stop.
fn refuse_if_estopped(state: &AppState, what: &str) -> Result<(), AppError> {
    if state.cell.arm.state().borrow().estopped {
        return Err(AppError::conflict(format!(
            "{what} is not possible while the arm is e-stopped: release the e-stop first"
        )));
    }
    Ok(())
}

impl From<super::workflow::Refused> for AppError {
    fn from(r: super::workflow::Refused) -> Self {
        match r {
            super::workflow::Refused::NotFound(s) => AppError::not_found(s),
            super::workflow::Refused::Conflict(s) => AppError::conflict(s),
        }
    }
}
