//! The hand-eye calibration: made on the healthy arm, reused once a joint is confirmed.

use super::answers::CalibrationAnswer;
use super::common::{audit, entry, S};
use crate::server::auth::{Auth, Role};
use crate::server::error::AppError;
use crate::server::workflow::{Calibration, CalibrationStep};
use axum::extract::State;
use axum::Json;

#[utoipa::path(
    post,
    path = "/api/calibration/hand-eye",
    tag = "calibration",
    summary = "Technician: calibrate the healthy arm, or reuse its calibration once a joint is confirmed",
    responses((status = 200, description = "calibrated or reused", body = super::answers::CalibrationAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn hand_eye(State(state): S, who: Auth) -> Result<Json<CalibrationAnswer>, AppError> {
    who.require(&[Role::Technician], "hand-eye calibration")?;
    let (phase, step) = {
        let w = state.lock_workflow()?;
        (w.phase(), w.calibration_step()?)
    };
    match step {
        CalibrationStep::Run => {
            // Run: the healthy arm's calibration poses, simulated off-line. A real arm has no
            // off-line calibration: its calibration run is motions it makes, each approved.
            let Some(sim) = state.cell.offline_calibration.clone() else {
                return Err(AppError::conflict(format!(
                    "the {} has no off-line calibration: a real arm's calibration run (motions it makes, previewed and approved) is not built yet",
                    state.cell.arm.name()
                )));
            };
            let result = tokio::task::spawn_blocking(move || {
                let det = vlink_vision::detect::TagDetector::spawn(
                    &vlink_vision::detect::DetectorConfig::default(),
                )
                .map_err(|e| e.to_string())?;
                vlink_vision::evaluate::calibrate_cell(&sim, &det, 25, 7, true)
                    .map_err(|e| e.to_string())
            })
            .await?
            .map_err(|e| AppError::conflict(format!("calibration failed: {e}")))?;
            let (cal, _) = result;
            let rec = Calibration::solved(&cal);
            let text = serde_json::to_string(&rec.file())?;
            let mut w = state.lock_workflow()?;
            w.calibrated(rec, || {
                state
                    .db
                    .save_calibration(
                        &text,
                        &entry(
                            &who,
                            "calibrated",
                            &format!("{} rms {:.3} px", cal.chosen, cal.residuals.rms_px),
                            None,
                        ),
                    )
                    .map_err(AppError::from)
            })?;
            Ok(Json(CalibrationAnswer {
                ran: true,
                method: Some(cal.chosen.clone()),
                reused: None,
                rms_px: Some(cal.residuals.rms_px),
                phase,
            }))
        }
        CalibrationStep::Reuse(_) => {
            // Reuse the healthy arm's calibration: a broken joint cannot visit calibration poses.
            let mut w = state.lock_workflow()?;
            let c = w.reuse_calibration(|c| {
                audit(&state, &who, "calibration_reused", &c.method, None)
            })?;
            Ok(Json(CalibrationAnswer {
                ran: false,
                method: None,
                reused: Some(c.method.clone()),
                rms_px: Some(c.rms_px).filter(|r| r.is_finite()),
                phase: w.phase(),
            }))
        }
    }
}
