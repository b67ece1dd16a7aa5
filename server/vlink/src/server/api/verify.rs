//! The camera's verdict on an execution: the arm holds at the end until the camera has frames
//! at rest, then the tag is compared with where the calibration and the accepted angle put it.

use super::common::log_failed;
use super::recovery::pipeline_cell;
use crate::server::db::AuditEntry;
use crate::server::state::AppState;
use crate::server::workflow::{JointNo, Verdict};
use serde_json::{json, Value};
use std::sync::Arc;
use vlink_engine::recover::Cell;
use vlink_engine::robot::{nearest_turn, Joints, N_JOINTS};

/// Frames at rest the verification waits for after the last waypoint.
const SETTLED_FRAMES: usize = 10;
/// How long it waits for them before it aborts, s.
const SETTLE_TIMEOUT_SECS: f64 = 15.0;

/// After the last waypoint: the arm holds until the camera has [`SETTLED_FRAMES`] frames at
/// rest on it (and, while it sees the tag there, until it has the tag in enough frames to
/// judge), or [`SETTLE_TIMEOUT_SECS`] pass; then the camera's verdict.
pub(super) async fn finish_execution(state: Arc<AppState>, id: String) {
    let started = std::time::Instant::now();
    let target = state.workflow.lock().ok().and_then(|w| {
        let p = w.plan(&id)?;
        let r = w.recovery()?;
        Some((*p.qs.last()?, r.joint))
    });
    let mut starved = None;
    if let Some((last_q, joint)) = target {
        loop {
            let c = state
                .cell
                .camera
                .observations()
                .observed
                .lock()
                .map(|o| settled_counts(&o, &last_q, joint))
                .unwrap_or_default();
            let enough_tag = c.with_tag >= MIN_TAG_FRAMES || c.settled_with_tag == 0;
            if c.settled >= SETTLED_FRAMES && enough_tag {
                tracing::info!(plan = %id, ?c, held_secs = started.elapsed().as_secs_f64(), "at rest: judging");
                break;
            }
            if started.elapsed().as_secs_f64() > SETTLE_TIMEOUT_SECS {
                if c.settled < SETTLED_FRAMES {
                    starved = Some(format!(
                        "the camera delivered {} frames at rest on the last waypoint in {SETTLE_TIMEOUT_SECS} s ({SETTLED_FRAMES} are needed): it is starved or stopped",
                        c.settled
                    ));
                }
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
    }
    let verdict = match starved {
        Some(reason) => Verdict::failed(reason),
        None => {
            let st = state.clone();
            let id2 = id.clone();
            tokio::task::spawn_blocking(move || verify(&st, &id2))
                .await
                .map(Verdict::from_figures)
                .unwrap_or_else(|e| Verdict::failed(format!("the verification failed: {e}")))
        }
    };
    let status = match state.workflow.lock() {
        Ok(mut w) => w.finish(&id, &verdict),
        Err(_) => None,
    };
    if let Some(status) = status {
        log_failed(
            "a verification",
            state.db.set_plan_status(
                &id,
                status.name(),
                verdict.reason.as_deref(),
                &[AuditEntry::system(
                    "cell",
                    if verdict.verified {
                        "verified"
                    } else {
                        "verification_failed"
                    },
                    &verdict.figures.to_string(),
                )],
            ),
        );
    }
}

/// The fewest frames with the tag that the verification judges on.
const MIN_TAG_FRAMES: usize = 5;

/// What the camera saw since the execution began, counted for the hold at rest.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct SettledCounts {
    /// Frames whose encoder readings are on the last waypoint (every healthy joint within
    /// 0.002 rad).
    settled: usize,
    /// Of those, the ones with the tag.
    settled_with_tag: usize,
    /// Frames with the tag, moving or at rest.
    with_tag: usize,
}

fn settled_counts(
    obs: &[vlink_vision::pipeline::Observed],
    last_q: &Joints,
    joint: JointNo,
) -> SettledCounts {
    let mut c = SettledCounts::default();
    for o in obs {
        let seen = o.detection.is_some();
        c.with_tag += usize::from(seen);
        if at_rest_on(&o.q_reading, last_q, joint) {
            c.settled += 1;
            c.settled_with_tag += usize::from(seen);
        }
    }
    c
}

/// A reading at rest on a waypoint: every healthy joint within this of it, rad.
const AT_REST_RAD: f64 = 2e-3;

/// Whether `reading` is at rest on `q`, the broken `joint` aside (false when not a number).
fn at_rest_on(reading: &Joints, q: &Joints, joint: JointNo) -> bool {
    healthy_deviation(reading, q, joint) < AT_REST_RAD
}

/// The tool by the camera against `target` (mm) in each frame of `seen` at rest on `q`.
fn camera_mm_at_rest(
    seen: &[(&Joints, nalgebra::Vector3<f64>)],
    q: &Joints,
    joint: JointNo,
    target: &nalgebra::Vector3<f64>,
) -> Vec<f64> {
    seen.iter()
        .filter(|(reading, _)| at_rest_on(reading, q, joint))
        .map(|(_, p)| (p - target).norm() * 1e3)
        .collect()
}

/// The largest distance of a healthy joint (not the 1-based `joint`) of `reading` from
/// `last_q`, rad, continuous joints on the nearest turn. A reading that is not a number gives
/// not a number.
fn healthy_deviation(reading: &Joints, last_q: &Joints, joint: JointNo) -> f64 {
    (0..N_JOINTS)
        .filter(|&i| i != joint.index())
        .map(|i| (nearest_turn(reading[i], last_q[i]) - last_q[i]).abs())
        .fold(0.0, |a: f64, b: f64| {
            if a.is_nan() || b.is_nan() {
                f64::NAN
            } else {
                a.max(b)
            }
        })
}

/// The camera's word on the execution. For every frame in which it saw the tag while the plan
/// ran: the tag against where the calibration and the recovered angle put it for the joints the
/// encoders read then (px), and the tool where the virtual link puts it (base_from_camera, the
/// tag's PnP pose, tag_from_tool) against where the model does (mm). At the end: the healthy
/// joints on the plan's last waypoint, the tool there by the model against the plan's target,
/// and, when the camera sees the tag at rest there, the tool by the camera against the target.
fn verify(state: &AppState, id: &str) -> Value {
    let (cal, rec, plan) = match state.workflow.lock() {
        Ok(w) => (
            w.calibration().cloned(),
            w.recovery().cloned(),
            w.plan(id).cloned(),
        ),
        Err(_) => return json!({"verified": false, "reason": "internal"}),
    };
    let (Some(cal), Some(rec), Some(plan)) = (cal, rec, plan) else {
        return json!({"verified": false, "reason": "missing calibration, recovery or plan"});
    };
    let Some(last_q) = plan.qs.last().copied() else {
        return json!({"verified": false, "reason": "the plan has no waypoints"});
    };
    let obs = state.cell.camera.observations().snapshot();
    let cell = pipeline_cell(&cal, &state.cell.camera.tag());
    let target = nalgebra::Vector3::from(plan.target_m);
    // The encoders now, the arm at rest: where it ended (the camera's frames may lag behind).
    let end_reading = state.cell.arm.state().borrow().measured_rad();
    let grips: Vec<GripPoint> = plan
        .grips
        .iter()
        .filter_map(|g| {
            Some(GripPoint {
                q: *plan.qs.get(g.waypoint)?,
                target_m: nalgebra::Vector3::from(g.target_m),
                close: g.close,
            })
        })
        .collect();
    judge(
        &state.robot,
        &cell,
        rec.joint,
        rec.angle_rad,
        (&last_q, &target),
        &end_reading,
        &obs,
        &grips,
    )
}

/// A grip or a release on the way: the plan's joints there (rad), where it puts the tool point
/// (m), and whether the fingers close.
struct GripPoint {
    q: Joints,
    target_m: nalgebra::Vector3<f64>,
    close: bool,
}

/// The verdict of [`verify`] on what the camera and the encoders saw (`obs`, oldest first) for a
/// plan ending on `last_q` at `target` (m), the arm's `joint` believed stuck at `angle` (rad),
/// the encoders reading `end_reading` (rad) at the end, gripping and releasing at `grips`.
#[allow(clippy::too_many_arguments)]
fn judge(
    robot: &vlink_engine::Robot,
    cell: &Cell,
    joint: JointNo,
    angle: f64,
    (last_q, target): (&Joints, &nalgebra::Vector3<f64>),
    end_reading: &Joints,
    obs: &[vlink_vision::pipeline::Observed],
    grips: &[GripPoint],
) -> Value {
    // The joints as the pipeline believes them: the readings, the broken joint at its angle.
    let believed =
        |reading: &Joints| crate::server::workflow::believed(reading, Some((joint, angle)));
    // The tool where the virtual link puts it, for a frame in which the camera saw the tag.
    let camera_tool = |o: &vlink_vision::pipeline::Observed| {
        let d = o.detection.as_ref()?;
        let pose =
            vlink_vision::pose::solve(&cell.intrinsics, &d.corners_opencv(), cell.tag_size_m)
                .ok()?;
        let base_from_tool = cell.hand_eye.base_from_camera
            * pose.camera_from_tag
            * cell.hand_eye.tool_from_tag.inverse();
        Some(base_from_tool.translation.vector)
    };
    let mut px = Vec::new();
    let mut tool_mm = Vec::new();
    // The frames with the tool by the camera, for the end's check below (one PnP a frame).
    let mut seen: Vec<(&Joints, nalgebra::Vector3<f64>)> = Vec::new();
    for o in obs {
        let Some(d) = o.detection.as_ref() else {
            continue;
        };
        let q = believed(&o.q_reading);
        if let Some(predicted) = vlink_engine::camera::project_tag(
            &cell.intrinsics,
            &cell.camera_from_tag(robot, &q, 0),
            cell.tag_size_m,
        ) {
            px.push(
                (d.corners_opencv()
                    .iter()
                    .zip(&predicted)
                    .map(|(a, b)| (a - b).norm_squared())
                    .sum::<f64>()
                    / 4.0)
                    .sqrt(),
            );
        }
        if let Some(p) = camera_tool(o) {
            tool_mm.push((p - robot.fk(&q).translation.vector).norm() * 1e3);
            seen.push((&o.q_reading, p));
        }
    }
    if px.len() < MIN_TAG_FRAMES || tool_mm.len() < MIN_TAG_FRAMES {
        return json!({"verified": false, "frames": px.len(), "pose_frames": tool_mm.len(), "frames_total": obs.len(),
                      "reason": format!("the camera saw the tag in {} frames of the execution and had its pose in {}: at least 5 of each are needed", px.len(), tool_mm.len())});
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (median_px, max_px) = (median(&mut px), px[px.len() - 1]);
    let (median_tool_mm, max_tool_mm) = (median(&mut tool_mm), tool_mm[tool_mm.len() - 1]);
    // The end: the frames at rest on the last waypoint (every healthy joint within 0.002 rad).
    // A reading that is not a number makes the deviation not a number, which fails.
    let end_dev_rad = healthy_deviation(end_reading, last_q, joint);
    let end_model_mm = (robot.fk(&believed(end_reading)).translation.vector - target).norm() * 1e3;
    let mut end_camera_mm = camera_mm_at_rest(&seen, last_q, joint, target);
    let end_camera = (!end_camera_mm.is_empty()).then(|| median(&mut end_camera_mm));
    // At each grip and release: the frames at rest there (the arm holds still while the fingers
    // move), and the tool by the camera in those that showed the tag, against the pick or place
    // point.
    let mut grip_camera_mm = Vec::new();
    let grip_rows: Vec<Value> = grips
        .iter()
        .map(|g| {
            let at_rest = obs
                .iter()
                .filter(|o| at_rest_on(&o.q_reading, &g.q, joint))
                .count();
            let mut mm = camera_mm_at_rest(&seen, &g.q, joint, &g.target_m);
            let camera_frames = mm.len();
            let camera_mm = (camera_frames >= MIN_TAG_FRAMES).then(|| median(&mut mm));
            let at = if g.close { "grip" } else { "release" };
            if let Some(e) = camera_mm {
                grip_camera_mm.push((at, e));
            }
            json!({"at": at, "target_m": [g.target_m.x, g.target_m.y, g.target_m.z],
                   "frames_at_rest": at_rest, "camera_frames": camera_frames,
                   "camera_error_mm": camera_mm})
        })
        .collect();
    let figures = Figures {
        median_px,
        median_tool_mm,
        end_dev_rad,
        end_model_mm,
        end_camera_mm: end_camera,
        grip_camera_mm: grip_camera_mm.clone(),
    };
    let reason = refusal(&figures);
    json!({"verified": reason.is_none(), "frames": px.len(), "pose_frames": tool_mm.len(), "frames_total": obs.len(),
           "median_px": median_px, "max_px": max_px, "reprojection_px": median_px,
           "tool_vs_model_mm": median_tool_mm, "tool_vs_model_max_mm": max_tool_mm,
           "end_joint_error_deg": end_dev_rad.to_degrees(), "end_error_mm": end_model_mm,
           "end_camera_error_mm": end_camera, "end_camera_frames": end_camera_mm.len(),
           "grips": grip_rows, "grips_seen": grip_camera_mm.len(),
           "tolerance_mm": TOOL_TOLERANCE_MM, "target_m": [target.x, target.y, target.z], "reason": reason})
}

/// What [`judge`] measured.
#[derive(Clone)]
struct Figures {
    /// The tag against the model, px (median over the frames).
    median_px: f64,
    /// The tool by the camera against the tool by the model, mm (median).
    median_tool_mm: f64,
    /// The largest healthy joint's distance from the plan's last waypoint at the end, rad.
    end_dev_rad: f64,
    /// The tool by the model at the end against the plan's last target, mm.
    end_model_mm: f64,
    /// The tool by the camera at rest at the end against that target, mm (None: not seen).
    end_camera_mm: Option<f64>,
    /// At each grip or release the camera saw (the tag in enough frames at rest there): which,
    /// and the tool by the camera against the pick or place point, mm (median).
    grip_camera_mm: Vec<(&'static str, f64)>,
}

/// `x < limit`, false when `x` is not a number.
fn under(x: f64, limit: f64) -> bool {
    x < limit
}

/// `x <= limit`, false when `x` is not a number.
fn at_most(x: f64, limit: f64) -> bool {
    x <= limit
}

/// Why the figures do not verify the execution, or None. Every test is written so that a
/// figure that is not a number fails it.
fn refusal(f: &Figures) -> Option<String> {
    // 3 px at 0.6 m is about 3 mm of the tag's position.
    if !under(f.median_px, 3.0) {
        return Some(format!(
            "the tag was {:.1} px (median) from where the model puts it",
            f.median_px
        ));
    }
    if !at_most(f.median_tool_mm, TOOL_TOLERANCE_MM) {
        return Some(format!("the camera put the tool {:.1} mm (median) from where the model does (tolerance {TOOL_TOLERANCE_MM} mm)", f.median_tool_mm));
    }
    if !under(f.end_dev_rad, AT_REST_RAD) {
        return Some(format!(
            "the arm ended {:.2} deg from the plan's last waypoint",
            f.end_dev_rad.to_degrees()
        ));
    }
    if !at_most(f.end_model_mm, 1.0) {
        return Some(format!(
            "the tool ended {:.1} mm from the plan's last waypoint",
            f.end_model_mm
        ));
    }
    if let Some(e) = f.end_camera_mm.filter(|&e| !at_most(e, TOOL_TOLERANCE_MM)) {
        return Some(format!("at the end the camera puts the tool {e:.1} mm from the plan's last waypoint (tolerance {TOOL_TOLERANCE_MM} mm)"));
    }
    f.grip_camera_mm
        .iter()
        .find(|(_, e)| !at_most(*e, TOOL_TOLERANCE_MM))
        .map(|(at, e)| {
            let point = if *at == "grip" { "pick" } else { "place" };
            format!("at the {at} the camera puts the tool {e:.1} mm from the {point} point (tolerance {TOOL_TOLERANCE_MM} mm)")
        })
}

/// How far the camera may put the tool from where the model does (and, when it sees the end,
/// from the target), mm: the virtual link's own error (a 3 cm tag's PnP pose at about 0.6 m,
/// 10 cm from the tool, and the hand-eye calibration) is a few millimetres (docs/API.md).
const TOOL_TOLERANCE_MM: f64 = 10.0;

#[cfg(test)]
mod tests {
    use super::*;
    use vlink_vision::detect::Detection;
    use vlink_vision::pipeline::Observed;
    use vlink_vision::sim::{SimCell, SimConfig};

    /// A cell and an execution seen by it: the arm moves joint 1 and 2 by a few degrees from home
    /// with joint 4 truly stuck at `true_deg` (its encoder dead, reading 0), the camera sees the
    /// tag where `cell` puts it. The last `rest` frames are at the end.
    fn seen(true_deg: f64, rest: usize) -> (vlink_engine::Robot, Cell, Joints, Vec<Observed>) {
        let robot = vlink_engine::arms::jaco2();
        let sim = SimCell::new(robot.clone(), SimConfig::default()).expect("sim");
        let cell = Cell {
            hand_eye: sim.nominal.hand_eye,
            intrinsics: sim.nominal.intrinsics,
            tag_size_m: sim.config.tag_size_m,
            uncertainty: None,
            layout: Vec::new(),
            view_error_px: 0.0,
        };
        let mut start = robot.home;
        start[3] = true_deg.to_radians();
        let mut end = start;
        end[0] += 4f64.to_radians();
        end[1] -= 3f64.to_radians();
        let n = 40;
        let obs = (0..n + rest)
            .map(|k| {
                let s = (k.min(n) as f64) / n as f64;
                let q: Joints = std::array::from_fn(|i| start[i] + s * (end[i] - start[i]));
                let corners = vlink_engine::camera::project_tag(
                    &cell.intrinsics,
                    &cell.camera_from_tag(&robot, &q, 0),
                    cell.tag_size_m,
                )
                .expect("the tag in front of the camera");
                let mut reading = q;
                reading[3] = 0.0;
                Observed {
                    q_reading: reading,
                    t_secs: k as f64 / 30.0,
                    detection: Some(Detection {
                        id: 0,
                        family: "tag36h11".into(),
                        corners_px: std::array::from_fn(|i| {
                            [corners[i].x + 0.5, corners[i].y + 0.5]
                        }),
                        hamming: 0,
                        decision_margin: 50.0,
                    }),
                    others: Vec::new(),
                    pose: None,
                    windowed: false,
                }
            })
            .collect();
        (robot, cell, end, obs)
    }

    /// [`judge`] with the pipeline believing joint 4 at `believed_deg`: the plan ends on `end`
    /// with joint 4 at that angle, at the tool point there; the encoders read `end_reading`.
    fn judged(
        (robot, cell): (&vlink_engine::Robot, &Cell),
        end: &Joints,
        believed_deg: f64,
        end_reading: &Joints,
        obs: &[Observed],
    ) -> Value {
        let mut plan_end = *end;
        plan_end[3] = believed_deg.to_radians();
        let target = robot.fk(&plan_end).translation.vector;
        judge(
            robot,
            cell,
            JointNo::new(4).expect("joint 4"),
            believed_deg.to_radians(),
            (&plan_end, &target),
            end_reading,
            obs,
            &[],
        )
    }

    fn last_reading(obs: &[Observed]) -> Joints {
        obs.last().expect("frames").q_reading
    }

    #[test]
    fn the_camera_verifies_an_execution_the_model_explains() {
        let (robot, cell, end, obs) = seen(200.0, 10);
        let v = judged((&robot, &cell), &end, 200.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], true, "{v}");
        assert!(v["median_px"].as_f64().expect("px") < 1e-6, "{v}");
        assert!(v["tool_vs_model_mm"].as_f64().expect("mm") < 0.01, "{v}");
        assert!(v["end_error_mm"].as_f64().expect("mm") < 1e-6, "{v}");
        assert!(v["end_camera_frames"].as_u64().expect("n") >= 10, "{v}");
        assert!(v["end_camera_error_mm"].as_f64().expect("mm") < 0.01, "{v}");
    }

    #[test]
    fn each_figure_can_refuse_and_not_a_number_always_does() {
        let good = Figures {
            median_px: 0.3,
            median_tool_mm: 2.5,
            end_dev_rad: 1e-4,
            end_model_mm: 0.2,
            end_camera_mm: Some(3.0),
            grip_camera_mm: vec![("grip", 2.0), ("release", 4.0)],
        };
        assert_eq!(refusal(&good), None);
        assert_eq!(
            refusal(&Figures {
                end_camera_mm: None,
                ..good.clone()
            }),
            None,
            "the camera need not see the end"
        );
        let cases: [(Figures, &str); 7] = [
            (
                Figures {
                    grip_camera_mm: vec![("grip", 10.5)],
                    ..good.clone()
                },
                "at the grip the camera puts the tool 10.5 mm from the pick point",
            ),
            (
                Figures {
                    grip_camera_mm: vec![("grip", 1.0), ("release", f64::NAN)],
                    ..good.clone()
                },
                "at the release the camera puts the tool",
            ),
            (
                Figures {
                    median_px: 3.0,
                    ..good.clone()
                },
                "px",
            ),
            (
                Figures {
                    median_tool_mm: 10.5,
                    ..good.clone()
                },
                "from where the model does",
            ),
            (
                Figures {
                    end_dev_rad: 2e-3,
                    ..good.clone()
                },
                "deg from the plan's last waypoint",
            ),
            (
                Figures {
                    end_model_mm: 1.2,
                    ..good.clone()
                },
                "mm from the plan's last waypoint",
            ),
            (
                Figures {
                    end_camera_mm: Some(10.5),
                    ..good.clone()
                },
                "the camera puts the tool",
            ),
        ];
        for (f, needle) in cases {
            let why = refusal(&f).expect("refused");
            assert!(why.contains(needle), "{why}");
        }
        for nan in [
            Figures {
                median_px: f64::NAN,
                ..good.clone()
            },
            Figures {
                median_tool_mm: f64::NAN,
                ..good.clone()
            },
            Figures {
                end_dev_rad: f64::NAN,
                ..good.clone()
            },
            Figures {
                end_model_mm: f64::NAN,
                ..good.clone()
            },
            Figures {
                end_camera_mm: Some(f64::NAN),
                ..good.clone()
            },
        ] {
            assert!(refusal(&nan).is_some());
        }
    }

    #[test]
    fn the_camera_judges_a_grip_it_saw_at_rest_and_says_so_of_one_it_did_not() {
        let (robot, cell, end, obs) = seen(200.0, 10);
        let mut plan_end = end;
        plan_end[3] = 200f64.to_radians();
        let at_end = robot.fk(&plan_end).translation.vector;
        let judge_with = |grips: &[GripPoint]| {
            judge(
                &robot,
                &cell,
                JointNo::new(4).expect("joint 4"),
                200f64.to_radians(),
                (&plan_end, &at_end),
                &last_reading(&obs),
                &obs,
                grips,
            )
        };
        // The release at the end's hold, where the camera sees the tag at rest: verified by it.
        let v = judge_with(&[GripPoint {
            q: plan_end,
            target_m: at_end,
            close: false,
        }]);
        assert_eq!(v["verified"], true, "{v}");
        assert_eq!(v["grips_seen"], 1, "{v}");
        let row = &v["grips"][0];
        assert_eq!(row["at"], "release", "{v}");
        assert!(row["camera_frames"].as_u64().expect("n") >= 10, "{v}");
        assert!(row["camera_error_mm"].as_f64().expect("mm") < 0.01, "{v}");
        // The same hold, the plan's place point 15 mm away: the camera refuses it.
        let v = judge_with(&[GripPoint {
            q: plan_end,
            target_m: at_end + nalgebra::Vector3::new(0.015, 0.0, 0.0),
            close: false,
        }]);
        assert_eq!(v["verified"], false, "{v}");
        assert!(
            v["reason"]
                .as_str()
                .unwrap_or("")
                .contains("at the release the camera puts the tool 15.0 mm from the place point"),
            "{v}"
        );
        // A grip where the arm never held: no frames at rest, not seen, said so.
        let mut elsewhere = plan_end;
        elsewhere[0] += 0.2;
        let v = judge_with(&[GripPoint {
            q: elsewhere,
            target_m: at_end,
            close: true,
        }]);
        assert_eq!(v["grips_seen"], 0, "{v}");
        assert_eq!(v["grips"][0]["frames_at_rest"], 0, "{v}");
        assert!(v["grips"][0]["camera_error_mm"].is_null(), "{v}");
    }

    #[test]
    fn the_camera_refuses_an_execution_on_a_wrong_angle_or_short_of_its_end() {
        // The pipeline believes joint 4 at 203 deg; the arm is at 200: the tag is elsewhere.
        let (robot, cell, end, obs) = seen(200.0, 10);
        let v = judged((&robot, &cell), &end, 203.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], false, "{v}");
        assert!(v["median_px"].as_f64().expect("px") >= 3.0, "{v}");
        assert!(v["reason"].as_str().unwrap_or("").contains("px"), "{v}");
        // The arm stopped short: the last frames are not on the plan's last waypoint.
        let (robot, cell, end, mut obs) = seen(200.0, 0);
        obs.truncate(obs.len() - 3);
        let v = judged((&robot, &cell), &end, 200.0, &last_reading(&obs), &obs);
        assert_eq!(v["verified"], false, "{v}");
        assert!(
            v["reason"]
                .as_str()
                .unwrap_or("")
                .contains("from the plan's last waypoint"),
            "{v}"
        );
        // Too few frames with the tag.
        let (robot, cell, end, obs) = seen(200.0, 0);
        let v = judged((&robot, &cell), &end, 200.0, &end, &obs[..4]);
        assert_eq!(v["verified"], false, "{v}");
        assert!(
            v["reason"].as_str().unwrap_or("").contains("at least 5"),
            "{v}"
        );
    }
}
