//! The cell's events: a suspected fault, a plan stopped, a plan run to its end (verified in
//! verify.rs).

use super::calibration_run::finish_calibration_run;
use super::common::log_failed;
use super::look::finish_look;
use super::verify::finish_execution;
use crate::server::cell::CellEvent;
use crate::server::db::AuditEntry;
use crate::server::state::AppState;
use crate::server::workflow::{PlanKind, PlanStatus};
use std::sync::Arc;

/// Reacts to the cell: suspicions, the end of an execution and its verification.
pub async fn watch_cell(state: Arc<AppState>) {
    let mut rx = state.cell.arm.events();
    loop {
        let ev = match rx.recv().await {
            Ok(e) => e,
            Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
            Err(_) => return,
        };
        match ev {
            CellEvent::FaultSuspected(j) => {
                if let Ok(mut w) = state.workflow.lock() {
                    w.suspect(j);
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
            CellEvent::ExecutionStopped { plan_id, reason } => {
                stopped_by_the_arm(
                    &state,
                    &plan_id,
                    &format!("the arm stopped the plan: {reason}"),
                );
            }
            CellEvent::LinkLost(reason) => {
                let aborted = match state.workflow.lock() {
                    Ok(mut w) => w.link_lost(&format!("the arm's driver was lost: {reason}")),
                    Err(_) => None,
                };
                let mut audit = vec![AuditEntry::system("cell", "arm_disconnected", &reason)];
                if let Some(id) = &aborted {
                    audit.push(AuditEntry::system("cell", "plan_aborted", id));
                    log_failed(
                        "a plan aborted by a lost driver",
                        state.db.set_plan_status(
                            id,
                            PlanStatus::Aborted.name(),
                            Some(&format!("the arm's driver was lost: {reason}")),
                            &audit,
                        ),
                    );
                } else {
                    log_failed(
                        "a lost driver",
                        state
                            .db
                            .audit("cell", "system", "arm_disconnected", &reason, None),
                    );
                }
            }
            CellEvent::LinkRestored => {
                log_failed(
                    "a driver back",
                    state
                        .db
                        .audit("cell", "system", "arm_reconnected", "", None),
                );
            }
            CellEvent::ExecutionDone(id) => {
                // The hold at rest (or the calibration's solve) can take seconds: the other
                // events go on meanwhile.
                let (calibration, look) = state.workflow.lock().ok().map_or((false, false), |w| {
                    let kind = w.plan(&id).map(|p| &p.kind);
                    (
                        matches!(kind, Some(PlanKind::Calibration { .. })),
                        matches!(kind, Some(PlanKind::Look { .. })),
                    )
                });
                if calibration {
                    tokio::spawn(finish_calibration_run(state.clone(), id));
                } else if look {
                    tokio::spawn(finish_look(state.clone(), id));
                } else {
                    tokio::spawn(finish_execution(state.clone(), id));
                }
            }
        }
    }
}

/// The arm stopped plan `id` before its end (or did not take it): aborted, with `reason`,
/// unless the e-stop's record already aborted it.
pub(super) fn stopped_by_the_arm(state: &AppState, id: &str, reason: &str) {
    let mine = match state.workflow.lock() {
        Ok(mut w) => w.execution_stopped(id, reason),
        Err(_) => false,
    };
    if mine {
        log_failed(
            "an aborted plan",
            state.db.set_plan_status(
                id,
                PlanStatus::Aborted.name(),
                Some(reason),
                &[AuditEntry::system("cell", "plan_aborted", id)],
            ),
        );
    }
}
