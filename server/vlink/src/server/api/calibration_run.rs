//! The hand-eye calibration run: the arm itself visits the calibration poses, as a plan that is
//! previewed and approved by its hash like any other (`/api/plans/{id}/approve`, `execute`), and
//! the camera's frames taken while it holds still at each pose are the calibration's samples.
//! Only through the `Arm` and `Camera` interfaces: the same run in the simulated cell and on a
//! real arm.

use super::answers::PlanAnswer;
use super::common::{
    believed_joints, refuse_unless_arm_ready, refuse_unless_camera_live, Previewed, ToStore, S,
};
use crate::server::auth::{Auth, Role};
use crate::server::db::AuditEntry;
use crate::server::error::AppError;
use crate::server::state::AppState;
use crate::server::workflow::{Calibration, PlanKind, PlanStatus};
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use std::sync::Arc;
use vlink_engine::calibration_run::{plan_run, rough_hand_eye, Hold, RunOptions, MIN_POSES};
use vlink_engine::robot::{nearest_turn, Joints, N_JOINTS};
use vlink_engine::PlanOptions;
use vlink_vision::pipeline::Observed;

/// The speed scale a run moves at (of every joint's velocity and acceleration limit).
pub const RUN_SPEED_SCALE: f64 = 0.25;
/// A sample's frames: the encoders within this of the pose (rad), every joint (a real driver
/// ends its moves a few tenths of a degree off; the sample uses the encoders, not the pose).
const NEAR_POSE_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// And within this of the hold's median reading (rad): the arm still.
const STILL_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
/// Frames at a pose skipped while the arm settles.
const SETTLING_FRAMES: usize = 3;
/// Frames averaged into a pose's sample.
const FRAMES_PER_POSE: usize = 12;
/// A calibration is stored only with at most this reprojection error (RMS, px).
pub const MAX_RMS_PX: f64 = 1.0;

/// What the run's plan shows: the trajectory as any plan's (`adapted`, so the console previews
/// it the same way and its hash covers it), the poses and holds.
#[derive(Debug, Serialize)]
struct RunOut {
    kind: &'static str,
    adapted: crate::wire::PlanOut,
    poses_deg: Vec<[f64; 6]>,
    holds: Vec<HoldOut>,
    /// The camera placement the poses were chosen with (from one view; not a calibration).
    rough_base_from_camera: [[f64; 4]; 4],
    request: RunRequest,
}

/// A hold of a motion's plan as the console reads it (the calibration run's and the look's).
#[derive(Debug, Serialize)]
pub(super) struct HoldOut {
    pose: usize,
    from_secs: f64,
    to_secs: f64,
}

impl HoldOut {
    pub(super) fn all(holds: &[Hold]) -> Vec<Self> {
        holds
            .iter()
            .map(|h| HoldOut {
                pose: h.pose,
                from_secs: h.from_secs,
                to_secs: h.to_secs,
            })
            .collect()
    }
}

#[derive(Debug, Serialize)]
struct RunRequest {
    task: &'static str,
    poses: usize,
    hold_secs: f64,
    speed_scale: f64,
}

/// What a calibration run may be asked (every field optional): its number of poses (10 to 60,
/// default 25), its hold at each (0.2 to 10 s, default 1.5), its speed (0.05 to 1 of the limits,
/// default 0.25).
#[derive(Debug, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunBody {
    poses: Option<usize>,
    hold_secs: Option<f64>,
    speed_scale: Option<f64>,
}

/// An empty body asks for the defaults; another is checked field by field.
fn run_body(body: &[u8]) -> Result<RunBody, AppError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(RunBody::default());
    }
    let b: RunBody = serde_json::from_slice(body).map_err(|e| {
        AppError::bad_request("invalid_body", format!("the calibration run's body: {e}"))
    })?;
    if let Some(n) = b.poses {
        if !(vlink_engine::calibration_run::MIN_POSES..=60).contains(&n) {
            return Err(AppError::bad_request(
                "out_of_range",
                format!("poses {n} must be in [{MIN_POSES}, 60]"),
            ));
        }
    }
    if let Some(h) = b.hold_secs {
        if !(h.is_finite() && (0.2..=10.0).contains(&h)) {
            return Err(AppError::bad_request(
                "out_of_range",
                format!("hold_secs {h} must be in [0.2, 10]"),
            ));
        }
    }
    if let Some(v) = b.speed_scale {
        if !(v.is_finite() && (0.05..=1.0).contains(&v)) {
            return Err(AppError::bad_request(
                "out_of_range",
                format!("speed_scale {v} must be in [0.05, 1]"),
            ));
        }
    }
    Ok(b)
}

#[utoipa::path(
    post,
    path = "/api/calibration/run",
    tag = "calibration",
    request_body(content = Option<RunBody>, description = "optional: poses, hold_secs, speed_scale"),
    summary = "Technician: plan the hand-eye calibration run of the healthy arm (poses chosen from what the camera sees now), previewed like any plan: approve it by its hash, execute it, and the calibration is stored when it passes its gates",
    responses((status = 201, description = "the previewed run: its id and content hash", body = super::answers::PlanAnswer), (status = "4XX", description = "refused: {error, detail}", body = crate::server::error::ErrorBody), (status = "5XX", description = "internal error: {error, detail}", body = crate::server::error::ErrorBody)),
    security(("bearer" = []), ("cookie" = [])),
)]
pub async fn plan_calibration_run(
    State(state): S,
    who: Auth,
    body: axum::body::Bytes,
) -> Result<(StatusCode, Json<PlanAnswer>), AppError> {
    who.require(&[Role::Technician], "a calibration run")?;
    let asked = run_body(&body)?;
    let epoch = {
        let w = state.lock_workflow()?;
        let epoch = w.calibration_run_epoch()?;
        refuse_unless_arm_ready(&state, "a calibration run")?;
        epoch
    };
    // Before the intrinsics: a ROS camera learns them from its first frame.
    refuse_unless_camera_live(&state, "a calibration run")?;
    let Some(k) = state.cell.camera.intrinsics() else {
        return Err(AppError::conflict(format!(
            "the camera {} knows no intrinsics: give its camera_info (--camera-info) so that the tag gets a pose",
            state.cell.camera.name()
        )));
    };
    let tag = state.cell.camera.tag();
    // The latest view of the tag with its pose, from the last second of frames.
    let seen = state.cell.camera.observations().latest(30);
    let Some(view) = seen
        .iter()
        .rev()
        .find(|o| o.detection.is_some() && o.pose.is_some())
    else {
        return Err(AppError::conflict(format!(
            "the camera does not see tag {} now: move the arm (with its pendant) so that the tag faces the camera, then ask again",
            tag.id
        )));
    };
    let camera_from_tag = view.pose.map(|p| p.camera_from_tag).unwrap_or_default();
    let start = believed_joints(&state, None);
    // A failed run's placement if there is one, else one view's with the nominal mount.
    let rough = state.lock_workflow()?.rough_hand_eye().unwrap_or_else(|| {
        rough_hand_eye(
            &state.robot,
            &view.q_reading,
            &camera_from_tag,
            &state.config.tool_from_tag_nominal,
        )
    });
    let robot = state.robot.clone();
    let link_epoch = state.cell.arm.link().borrow().epoch;
    let defaults = RunOptions::default();
    let opts = RunOptions {
        poses: asked.poses.unwrap_or(defaults.poses),
        hold_secs: asked.hold_secs.unwrap_or(defaults.hold_secs),
        ..defaults
    };
    let speed_scale = asked.speed_scale.unwrap_or(RUN_SPEED_SCALE);
    let plan_opts = PlanOptions {
        speed_scale,
        ..PlanOptions::default()
    };
    let size = tag.size_m;
    let run = tokio::task::spawn_blocking(move || {
        plan_run(&robot, &start, &rough, &k, size, &opts, &plan_opts)
    })
    .await?
    .map_err(|e| AppError::conflict(e.to_string()))?;
    let out = RunOut {
        kind: "calibration",
        adapted: crate::wire::PlanOut::motion(&state.robot, &run.waypoints, &run.report),
        poses_deg: run.poses.iter().map(|q| q.map(f64::to_degrees)).collect(),
        holds: HoldOut::all(&run.holds),
        rough_base_from_camera: vlink_vision::bundle::to_rows(&rough.base_from_camera),
        request: RunRequest {
            task: "calibration_run",
            poses: run.poses.len(),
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
            kind: PlanKind::Calibration {
                poses: run.poses.clone(),
                holds: run.holds.clone(),
            },
            json: &json,
            ok,
            grips: Vec::new(),
            target_m: state.robot.fk(&start).translation.vector.into(),
            epoch,
            link_epoch,
            action: "calibration_run_previewed",
            detail: format!("{} poses ok={ok}", run.poses.len()),
        },
    )?;
    Ok((
        StatusCode::CREATED,
        Json(Previewed::answer(id, hash, ok, json)),
    ))
}

/// The frames taken at each pose held, in the order of `holds`: those whose encoder readings
/// are near the pose (2 deg) and still (within 0.05 deg of where the arm held), after the first
/// few while it settles, with the tag seen, at most 12. `ignore`: a joint (0-based) whose
/// reading means nothing (a dead encoder).
pub(super) fn frames_at_holds<'a>(
    observed: &'a [Observed],
    poses: &[Joints],
    holds: &[Hold],
    ignore: Option<usize>,
) -> Vec<Vec<&'a Observed>> {
    let used = |i: &usize| Some(*i) != ignore;
    holds
        .iter()
        .map(|h| {
            let Some(pose) = poses.get(h.pose) else {
                return Vec::new();
            };
            let near: Vec<&Observed> = observed
                .iter()
                .filter(|o| {
                    (0..N_JOINTS).filter(used).all(|i| {
                        (nearest_turn(o.q_reading[i], pose[i]) - pose[i]).abs() < NEAR_POSE_RAD
                    })
                })
                .collect();
            if near.is_empty() {
                return Vec::new();
            }
            // Where the arm held: the median reading of the frames near the pose.
            let held: Joints = std::array::from_fn(|i| {
                let mut v: Vec<f64> = near
                    .iter()
                    .map(|o| nearest_turn(o.q_reading[i], pose[i]))
                    .collect();
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            });
            near.into_iter()
                .filter(|o| {
                    (0..N_JOINTS).filter(used).all(|i| {
                        (nearest_turn(o.q_reading[i], held[i]) - held[i]).abs() < STILL_RAD
                    })
                })
                .skip(SETTLING_FRAMES)
                .filter(|o| o.detection.is_some() && o.pose.is_some())
                .take(FRAMES_PER_POSE)
                .collect()
        })
        .collect()
}

/// One sample per pose held: the frames at it ([`frames_at_holds`]) averaged as a bundle's
/// frames of one pose are ([`vlink_vision::pipeline::averaged_sample`]: their tag corners and
/// readings, with the middle frame's pose). Poses where the camera did not see the tag in 2
/// frames or more give none.
pub fn samples_at_holds(
    observed: &[Observed],
    poses: &[Joints],
    holds: &[Hold],
) -> Vec<vlink_engine::handeye::Sample> {
    frames_at_holds(observed, poses, holds, None)
        .into_iter()
        .filter(|at| at.len() >= 2)
        .filter_map(|at| vlink_vision::pipeline::averaged_sample(&at))
        .collect()
}

/// The run `id` ended at its start: the calibration from the frames at its holds, stored only
/// when it passes its gates (enough poses, a small reprojection error); otherwise the run ends
/// aborted with the reason.
pub(super) async fn finish_calibration_run(state: Arc<AppState>, id: String) {
    let inputs = state
        .workflow
        .lock()
        .ok()
        .and_then(|w| match &w.plan(&id)?.kind {
            PlanKind::Calibration { poses, holds } => Some((poses.clone(), holds.clone())),
            _ => None,
        });
    let Some((poses, holds)) = inputs else {
        return;
    };
    let observed = state.cell.camera.observations().snapshot();
    let k = state.cell.camera.intrinsics();
    let size = state.cell.camera.tag().size_m;
    let robot = state.robot.clone();
    let outcome = tokio::task::spawn_blocking(move || {
        let k = k.ok_or_else(|| RunFailure::new("the camera knows no intrinsics"))?;
        solve_run(&robot, &observed, (&poses, &holds), &k, size)
    })
    .await
    .unwrap_or_else(|e| Err(RunFailure::new(format!("the calibration failed: {e}"))));
    let Ok(mut w) = state.workflow.lock() else {
        return;
    };
    let (outcome, rough) = match outcome {
        Ok((cal, n)) => {
            tracing::info!(plan = %id, samples = n, rms_px = cal.rms_px, method = %cal.method, "calibration run: calibrated");
            (Ok((cal, n)), None)
        }
        Err(f) => (Err(f.reason), f.rough),
    };
    if let Some(he) = rough {
        w.keep_rough_hand_eye(*he);
    }
    let record = |o: &Result<Calibration, String>, n: usize| -> Result<(), AppError> {
        match o {
            Ok(c) => state.db.save_run_calibration(
                &serde_json::to_string(&c.file())?,
                &id,
                &[
                    AuditEntry::system(
                        "cell",
                        "calibrated",
                        &format!("{id}: {} from {n} poses, rms {:.3} px", c.method, c.rms_px),
                    ),
                    AuditEntry::system("cell", "calibration_run_done", &id),
                ],
            )?,
            Err(reason) => state.db.set_plan_status(
                &id,
                PlanStatus::Aborted.name(),
                Some(reason),
                &[AuditEntry::system("cell", "calibration_run_failed", reason)],
            )?,
        }
        Ok(())
    };
    let n = outcome.as_ref().map_or(0, |(_, n)| *n);
    let outcome = outcome.map(|(c, _)| c);
    if let Err(e) = w.calibration_run_finished(&id, outcome, |o| record(o, n)) {
        // Not recorded: the run still ends (aborted, nothing kept), so that nothing waits on it.
        tracing::error!(plan = %id, error = ?e, "could not record a calibration run's end");
        let _ = w.calibration_run_finished(
            &id,
            Err(format!(
                "the calibration run's end could not be recorded: {}",
                e.detail
            )),
            |_| Ok::<(), AppError>(()),
        );
    }
}

/// Why a run stored nothing, and the rough placement it leaves for the next run, if any.
#[derive(Debug)]
struct RunFailure {
    reason: String,
    rough: Option<Box<vlink_engine::handeye::HandEye>>,
}

impl RunFailure {
    fn new(reason: impl Into<String>) -> Self {
        Self {
            reason: reason.into(),
            rough: None,
        }
    }
}

/// The calibration from a run's frames (`observed`) at its poses and holds, when it passes its
/// gates, with the number of poses seen; else why not, with a rough placement when the poses
/// seen allow one.
fn solve_run(
    robot: &vlink_engine::Robot,
    observed: &[Observed],
    (poses, holds): (&[Joints], &[Hold]),
    k: &vlink_engine::camera::Intrinsics,
    size: f64,
) -> Result<(Calibration, usize), RunFailure> {
    let samples = samples_at_holds(observed, poses, holds);
    let seen = observed.iter().filter(|o| o.detection.is_some()).count();
    tracing::info!(
        frames = observed.len(),
        with_tag = seen,
        samples = samples.len(),
        poses = poses.len(),
        "calibration run: samples"
    );
    if samples.len() < MIN_POSES {
        // Too few to store, enough to guess the placement better for the next run.
        let rough = (samples.len() >= 3)
            .then(|| vlink_vision::handeye::calibrate(robot, &samples, k, size, None, &[]).ok())
            .flatten()
            .map(|c| Box::new(c.hand_eye));
        let next = if rough.is_some() {
            "; the next run chooses its poses from what these showed"
        } else {
            ""
        };
        return Err(RunFailure {
            reason: format!(
                "the camera saw the tag at rest at {} of the {} poses ({MIN_POSES} are needed): nothing was stored{next}",
                samples.len(),
                poses.len(),
            ),
            rough,
        });
    }
    let prior = vlink_vision::pipeline::default_prior(k);
    let cal = vlink_vision::handeye::calibrate(robot, &samples, k, size, Some(&prior), &[])
        .map_err(|e| RunFailure::new(format!("the calibration failed: {e}")))?;
    if cal.residuals.rms_px.is_nan() || cal.residuals.rms_px > MAX_RMS_PX {
        return Err(RunFailure {
            reason: format!(
                "the calibration's reprojection error is {:.2} px RMS (at most {MAX_RMS_PX} px is stored): nothing was stored",
                cal.residuals.rms_px
            ),
            rough: Some(Box::new(cal.hand_eye)),
        });
    }
    Ok((Calibration::solved(&cal), samples.len()))
}
