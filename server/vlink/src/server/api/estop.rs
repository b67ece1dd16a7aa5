//! The e-stop (every role, never refused, answered before anything is written) and its release.

use super::answers::StopAnswer;
use super::common::{audit, entry, log_failed, S};
use crate::server::auth::{Auth, Role};
use crate::server::error::AppError;
use crate::server::state::AppState;
use crate::server::workflow::PlanStatus;
use axum::extract::State;
use axum::Json;

#[utoipa::path(
    post,
    path = "/api/estop/release",
    tag = "estop",
    summary = "Technician: release the e-stop (nothing moves)",
    responses((status = 200, description = "released", body = super::answers::StopAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// A technician releases the e-stop: the cell accepts commands again. Nothing moves: a plan
/// still has to be previewed, approved and executed. Refused while nothing is stopped.
pub async fn release_estop(State(state): S, who: Auth) -> Result<Json<StopAnswer>, AppError> {
    who.require(&[Role::Technician], "releasing the e-stop")?;
    if !state.cell.arm.state().borrow().estopped {
        return Err(AppError::conflict("the arm is not e-stopped"));
    }
    // The arm first (a real driver's start service can take seconds: off the runtime's
    // workers); only a release the arm took is recorded.
    let st = state.clone();
    tokio::task::spawn_blocking(move || st.cell.arm.release())
        .await?
        .map_err(|e| AppError::conflict(format!("the arm was not released: {e}")))?;
    let recorded = state
        .lock_workflow()
        .and_then(|mut w| w.release(|| audit(&state, &who, "estop_released", "", None)));
    if let Err(e) = recorded {
        // Not recorded: not released either (fail closed).
        state.cell.arm.stop();
        return Err(e);
    }
    let mut watch = state.cell.arm.state();
    let _ = tokio::time::timeout(
        std::time::Duration::from_millis(500),
        watch.wait_for(|s| !s.estopped),
    )
    .await;
    Ok(Json(StopAnswer {
        estopped: state.cell.arm.state().borrow().estopped,
    }))
}

#[utoipa::path(
    post,
    path = "/api/estop",
    tag = "estop",
    summary = "Every role: stop the arm now; never refused",
    responses((status = 200, description = "stopped", body = super::answers::StopAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
/// Every logged-in role, never refused: the arm is told first and the answer comes once it has
/// stopped. Its path reads only the sessions in memory and the cell's state: the workflow's
/// lock and the database (which a login or a plan may be holding) are for the record, written
/// after the answer.
pub async fn estop(State(state): S, who: Auth) -> Json<StopAnswer> {
    state.cell.arm.stop();
    let mut watch = state.cell.arm.state();
    let _ = tokio::time::timeout(
        std::time::Duration::from_millis(500),
        watch.wait_for(|s| s.estopped),
    )
    .await;
    let stopped = state.cell.arm.state().borrow().estopped;
    let reason = format!("e-stop by {}", who.user);
    // The workflow sees the stop before the answer when its lock is free, which it nearly always
    // is (it is held for short sections); when another request holds it, the e-stop does not
    // wait: the transition is made with the record, after the answer.
    let applied = match state.workflow.try_lock() {
        Ok(mut w) => Some(w.estop(&reason)),
        Err(_) => None,
    };
    let st = state.clone();
    tokio::task::spawn_blocking(move || record_estop(&st, &who, &reason, applied));
    Json(StopAnswer { estopped: stopped })
}

/// The e-stop's record (and its transition, when the answer could not make it).
fn record_estop(state: &AppState, who: &Auth, reason: &str, applied: Option<Option<String>>) {
    let aborted = match applied {
        Some(a) => a,
        None => match state.workflow.lock() {
            Ok(mut w) => w.estop(reason),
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
