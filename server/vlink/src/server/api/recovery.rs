//! The recovery of the locked joint's angle from the camera, and its acceptance.

use super::answers::PhaseAnswer;
use super::common::{audit, entry, refuse_unless_camera_live, S};
use super::recordings::write_recording;
use crate::server::auth::{new_token, Auth, Role};
use crate::server::error::AppError;
use crate::server::workflow::JointNo;
use crate::server::workflow::Phase;
use crate::server::workflow::{Calibration, Estimate, RankedJoint, Recovery, RecoveryInputs};
use axum::extract::State;
use axum::Json;
use serde_json::{json, Value};
use vlink_engine::recover::{self, Cell, Frame, Unknown};
use vlink_engine::robot::nearest_turn;

/// What the fit reads of an observation: the encoders and the tag's corners.
pub(super) fn frame_of(o: &vlink_vision::pipeline::Observed) -> Frame {
    Frame::single(
        o.q_reading,
        o.detection.as_ref().map(|d| d.corners_opencv()),
    )
}

/// The recovery of `joint` from `frames` (one configuration or several): the joints ranked,
/// the estimate as frames came (the paper's Fig. 4: the same fit on the first 3, 6, 9, ...
/// frames), the fit over all; a continuous joint's angle on the turn `commanded_rad` is on.
pub(super) fn recover_from(
    robot: &vlink_engine::Robot,
    cell: &Cell,
    frames: &[Frame],
    joint: JointNo,
    commanded_rad: f64,
) -> Result<Recovery, recover::RecoverError> {
    let ranking = recover::rank_joints(robot, cell, frames);
    let unknown = Unknown::Locked(joint.index());
    let history: Vec<(usize, f64, f64)> = (3..frames.len())
        .step_by(3)
        .filter_map(|n| recover::fit(robot, cell, &frames[..n], unknown).ok())
        .map(|f| (f.frames_used, f.params[0], f.ci95[0]))
        .collect();
    let f = recover::fit(robot, cell, frames, unknown)?;
    let on_turn = |a: f64| {
        if robot.joints[joint.index()].is_continuous() {
            nearest_turn(a, commanded_rad)
        } else {
            a
        }
    };
    let angle = on_turn(f.params[0]);
    let history = history
        .iter()
        .map(|&(frames, a, ci)| (frames, on_turn(a), ci))
        .chain(std::iter::once((f.frames_used, angle, f.ci95[0])))
        .map(|(frames, a, ci)| Estimate {
            frames,
            angle_deg: a.to_degrees(),
            ci95_deg: ci.to_degrees(),
        })
        .collect();
    Ok(Recovery {
        joint,
        angle_rad: angle,
        ci95_rad: f.ci95[0],
        frames_used: f.frames_used,
        ranking: ranking
            .iter()
            .map(|h| RankedJoint {
                joint: JointNo::from_index(h.joint),
                score: h.rms_px,
                angle_deg: h.angle.to_degrees(),
            })
            .collect(),
        history,
        accepted: false,
        configurations: f.configurations,
    })
}

pub(super) fn pipeline_cell(c: &Calibration, tag: &crate::server::rig::TagSpec) -> Cell {
    Cell {
        hand_eye: c.hand_eye,
        intrinsics: c.intrinsics,
        tag_size_m: tag.size_m,
        uncertainty: c.uncertainty.clone(),
        layout: Vec::new(),
        view_error_px: if c.rms_px.is_finite() { c.rms_px } else { 0.0 },
    }
}

#[utoipa::path(
    post,
    path = "/api/recovery",
    tag = "recovery",
    summary = "Technician: recover the locked joint's angle from 30 camera frames",
    responses((status = 200, description = "the recovered angle, its interval and the joint ranking", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn run_recovery(State(state): S, who: Auth) -> Result<Json<Value>, AppError> {
    who.require(&[Role::Technician], "recovering the angle")?;
    let RecoveryInputs {
        joint,
        calibration: cal,
    } = state.lock_workflow()?.recovery_inputs()?;
    refuse_unless_camera_live(&state, "recovering the angle")?;
    // 30 fresh frames from the camera.
    let seen = state.cell.camera.observations();
    seen.clear();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    loop {
        let n = seen.len();
        if n >= 30 || std::time::Instant::now() > deadline {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    let observed = seen.snapshot();
    if observed.is_empty() {
        // Not a tag out of view: no frame at all (the camera stopped while it was waited for).
        return Err(AppError::conflict(format!(
            "no estimate: the camera {} gave no frame in 5 s: check that it is connected and running",
            state.cell.camera.name()
        )));
    }
    let cell = pipeline_cell(&cal, &state.cell.camera.tag());
    let robot = state.robot.clone();
    // A continuous joint's angle on the turn the controller last commanded.
    let commanded = state.cell.arm.state().borrow().q_cmd_deg[joint.index()].to_radians();
    let rec = tokio::task::spawn_blocking(move || {
        let frames: Vec<Frame> = observed.iter().map(frame_of).collect();
        recover_from(&robot, &cell, &frames, joint, commanded)
    })
    .await?
    .map_err(|e| {
        AppError::conflict(format!(
            "no estimate: {e}; if the camera cannot see the tag from here, plan a look motion (POST /api/recovery/look)"
        ))
    })?;
    // The recording first, under a name of its own; it gets the recovery's id once that is
    // stored, so a failure leaves neither a recovery without its recording nor one half-written.
    let frames = seen.last_frames(30);
    let recordings = state.config.data_dir.join("recordings");
    let partial = recordings.join(format!(
        ".partial-{}",
        new_token().map_err(AppError::internal)?
    ));
    // The camera's own intrinsics and tag (a camera that knows none: the calibration's).
    let camera_k = state.cell.camera.intrinsics().unwrap_or(cal.intrinsics);
    let tag = state.cell.camera.tag();
    let file = cal.file();
    let dir = partial.clone();
    let arm = state.robot.clone();
    tokio::task::spawn_blocking(move || {
        write_recording(&dir, (&camera_k, &tag), &frames, &file, &arm)
    })
    .await?
    .map_err(AppError::internal)?;
    let stored = (|| -> Result<String, AppError> {
        let mut w = state.lock_workflow()?;
        w.recovered(rec.clone(), |rec| {
            let rec_id = state.db.next_recovery_id()?;
            let recording = format!("rec-{rec_id}");
            state.db.save_recovery(
                rec_id,
                &serde_json::to_string(&rec)?,
                &entry(
                    &who,
                    "angle_recovered",
                    &format!(
                        "joint {joint}: {:.4} +- {:.4} deg ({recording})",
                        rec.angle_rad.to_degrees(),
                        rec.ci95_rad.to_degrees()
                    ),
                    None,
                ),
            )?;
            std::fs::rename(&partial, recordings.join(&recording))?;
            Ok(recording)
        })
    })();
    let recording = match stored {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(e);
        }
    };
    {
        let st = state.clone();
        let id = recording.clone();
        tokio::task::spawn_blocking(move || {
            crate::server::foxglove::recorder::prune_after(&st, &id)
        });
    }
    let mut v = serde_json::to_value(&rec)?;
    v["recording"] = json!(recording);
    Ok(Json(v))
}

#[utoipa::path(
    get,
    path = "/api/recovery",
    tag = "recovery",
    summary = "The latest recovery",
    responses((status = 200, description = "the recovery", body = Object), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn get_recovery(State(state): S, _who: Auth) -> Result<Json<Value>, AppError> {
    let w = state.lock_workflow()?;
    match w.recovery() {
        Some(r) => Ok(Json(serde_json::to_value(r)?)),
        None => Err(AppError::not_found("no recovery yet")),
    }
}

#[utoipa::path(
    post,
    path = "/api/recovery/accept",
    tag = "recovery",
    summary = "Technician: accept the recovered angle",
    responses((status = 200, description = "accepted", body = super::answers::PhaseAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn accept_recovery(State(state): S, who: Auth) -> Result<Json<PhaseAnswer>, AppError> {
    who.require(&[Role::Technician], "accepting the recovered angle")?;
    {
        let mut w = state.lock_workflow()?;
        w.accept(|r| {
            let detail = format!("joint {} at {:.4} deg", r.joint, r.angle_rad.to_degrees());
            audit(&state, &who, "angle_accepted", &detail, None)
        })?;
    }
    Ok(Json(PhaseAnswer::new(Phase::AngleAccepted)))
}
