//! The hand-eye calibration as a run of motions the arm makes: a rough camera placement from
//! one view of the tag, the calibration poses chosen with it, and one timed joint trajectory that
//! visits them, holding still at each, and returns to its start. Planned like any plan, so it is
//! validated, previewed and approved before the arm moves.
//!
//! Pure math: no camera, no arm. The server takes the camera's frames taken while the arm held
//! still at each pose as the calibration's samples.

use crate::handeye::{choose_poses, HandEye};
use crate::plan_types::{Gripper, PlanOptions, Segment, Waypoint};
use crate::robot::{Joints, Robot, N_JOINTS};
use crate::trajectory::{parameterise, Limits};
use crate::validate::{validate, ValidationReport};
use nalgebra::Isometry3;

/// The tag's nominal mounting on the Jaco2's hand: on its back, facing back towards the base at
/// home, 10 cm behind the tool point and 4.5 cm to its side (docs/CELL.md says how to mount it).
pub fn default_tool_from_tag() -> Isometry3<f64> {
    Isometry3::from_parts(
        nalgebra::Translation3::new(0.0, 0.045, -0.10),
        nalgebra::UnitQuaternion::identity(),
    )
}

/// Another mounting, for a camera on a stand in front of the arm (the ROS test cell's, and the
/// simulated cell's `front` layout): on the side of the hand, its centre 4.5 cm out along the
/// tool's -x and 10 cm back from the tool point, its face turned to the tool's -x and tilted
/// 30 deg back (towards the tool's -z), its top edge along the tool's y. Such a camera sees it at
/// home and with the tool pointing down at the table. The face's outward normal is the tag's -z
/// (AprilTag's convention).
pub fn side_tool_from_tag() -> Isometry3<f64> {
    let tilt = 30f64.to_radians();
    let z = nalgebra::Vector3::new(tilt.cos(), 0.0, tilt.sin());
    let x = nalgebra::Vector3::new(0.0, 1.0, 0.0);
    let y = z.cross(&x);
    Isometry3::from_parts(
        nalgebra::Translation3::new(-0.045, 0.0, -0.10),
        nalgebra::UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_basis_unchecked(
            &[x, y, z],
        )),
    )
}

/// Where the camera roughly is, from one view of the tag: the arm's forward kinematics at the
/// readings `q`, the tag's nominal mounting on the tool, and the tag's pose as the camera saw it.
/// Good to a few millimetres and degrees (the mounting's error): enough to choose poses that keep
/// the tag in view, not a calibration.
pub fn rough_hand_eye(
    robot: &Robot,
    q: &Joints,
    camera_from_tag: &Isometry3<f64>,
    tool_from_tag_nominal: &Isometry3<f64>,
) -> HandEye {
    let base_from_tag = robot.fk(q) * tool_from_tag_nominal;
    HandEye {
        base_from_camera: base_from_tag * camera_from_tag.inverse(),
        tool_from_tag: *tool_from_tag_nominal,
    }
}

/// Where the arm holds still during a run: pose `pose` (an index into [`CalibrationRun::poses`]),
/// from `from_secs` to `to_secs` of the trajectory's time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hold {
    pub pose: usize,
    pub from_secs: f64,
    pub to_secs: f64,
}

/// A calibration run: its poses, in the order visited, and the trajectory.
#[derive(Debug, Clone)]
pub struct CalibrationRun {
    pub poses: Vec<Joints>,
    /// From the start, through every pose (holding at each), back to the start.
    pub waypoints: Vec<Waypoint>,
    pub holds: Vec<Hold>,
    pub report: ValidationReport,
}

/// Settings of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunOptions {
    /// How many poses to visit.
    pub poses: usize,
    /// How long the arm holds still at each, s (the camera takes its frames then).
    pub hold_secs: f64,
    /// Seed of the pose choice (the same inputs give the same run).
    pub seed: u64,
}

impl Default for RunOptions {
    fn default() -> Self {
        Self {
            poses: 25,
            hold_secs: 1.5,
            seed: 7,
        }
    }
}

/// Why there is no run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    #[error("only {found} calibration poses keep the tag in view from here (at least {needed} are needed): move the arm so that the camera sees the tag face on, then try again")]
    TooFewPoses { found: usize, needed: usize },
    #[error("{0}")]
    Options(String),
}

/// The fewest poses a run may have (the hand-eye solve wants 10 or more).
pub const MIN_POSES: usize = 10;

/// Plans a calibration run from `start` (the arm's readings, rad): `opts.poses` poses around it
/// chosen with the rough placement `rough` (tag in view, tilted, within limits, above the table),
/// visited in nearest-first order by straight joint moves within `plan`'s speed scale, holding
/// still `opts.hold_secs` at each, and back to `start`. The trajectory is validated as any plan
/// is (limits, velocities, accelerations, clearance); `report.ok` says whether it passed.
pub fn plan_run(
    robot: &Robot,
    start: &Joints,
    rough: &HandEye,
    intrinsics: &crate::camera::Intrinsics,
    tag_size_m: f64,
    opts: &RunOptions,
    plan: &PlanOptions,
) -> Result<CalibrationRun, RunError> {
    if !(opts.hold_secs.is_finite() && (0.2..=10.0).contains(&opts.hold_secs)) {
        return Err(RunError::Options(format!(
            "hold {} s must be in [0.2, 10]",
            opts.hold_secs
        )));
    }
    if !(MIN_POSES..=60).contains(&opts.poses) {
        return Err(RunError::Options(format!(
            "{} poses: a run has {MIN_POSES} to 60",
            opts.poses
        )));
    }
    let chosen = choose_poses(
        robot, intrinsics, rough, tag_size_m, start, opts.poses, opts.seed,
    );
    if chosen.len() < MIN_POSES {
        return Err(RunError::TooFewPoses {
            found: chosen.len(),
            needed: MIN_POSES,
        });
    }
    let poses = nearest_first(start, chosen);
    let (waypoints, holds, report) = tour(robot, start, &poses, opts.hold_secs, plan);
    Ok(CalibrationRun {
        poses,
        waypoints,
        holds,
        report,
    })
}

/// One timed joint trajectory from `start` through every pose in order, holding still
/// `hold_secs` at each (a pose equal to where the arm is gets its hold with no move), and back
/// to `start`; validated as any plan is (limits, velocities, accelerations, clearance).
pub(crate) fn tour(
    robot: &Robot,
    start: &Joints,
    poses: &[Joints],
    hold_secs: f64,
    plan: &PlanOptions,
) -> (Vec<Waypoint>, Vec<Hold>, ValidationReport) {
    let limits = Limits {
        speed_scale: plan.speed_scale,
        max_tool_speed_m_s: plan.max_tool_speed_m_s,
    };
    let at = |t_secs: f64, q: Joints| {
        let tool = robot.fk(&q);
        Waypoint {
            t_secs,
            q,
            q_actual: q,
            target_position_m: tool.translation.vector,
            target_rotation: tool.rotation,
            axis_required: false,
            gripper: Gripper::Open,
            segment: Segment::Move,
        }
    };
    let mut waypoints = vec![at(0.0, *start)];
    let mut holds = Vec::with_capacity(poses.len());
    let stops: Vec<(Option<usize>, Joints)> = poses
        .iter()
        .enumerate()
        .map(|(i, q)| (Some(i), *q))
        .chain(std::iter::once((None, *start)))
        .collect();
    for (pose, to) in stops {
        let from = waypoints.last().map(|w| w.q).unwrap_or(*start);
        let mut t = waypoints.last().map(|w| w.t_secs).unwrap_or(0.0);
        if from != to {
            let n = steps(robot, &from, &to, plan.step_m);
            let qs: Vec<Joints> = (0..=n)
                .map(|k| {
                    let s = k as f64 / n as f64;
                    std::array::from_fn(|i| from[i] + (to[i] - from[i]) * s)
                })
                .collect();
            let tool: Vec<[f64; 3]> = qs
                .iter()
                .map(|q| {
                    let p = robot.fk(q).translation.vector;
                    [p.x, p.y, p.z]
                })
                .collect();
            let dts = parameterise(robot, &qs, &tool, &limits);
            for (q, dt) in qs.iter().skip(1).zip(dts) {
                t += dt;
                waypoints.push(at(t, *q));
            }
        }
        if let Some(pose) = pose {
            holds.push(Hold {
                pose,
                from_secs: t,
                to_secs: t + hold_secs,
            });
            waypoints.push(at(t + hold_secs, to));
        }
    }
    let report = validate(robot, &waypoints, plan);
    (waypoints, holds, report)
}

/// Straight joint moves short enough that the tool moves at most `step_m` between waypoints
/// (at least one step; at most 400).
fn steps(robot: &Robot, from: &Joints, to: &Joints, step_m: f64) -> usize {
    let mut n = 1usize;
    loop {
        let mut longest = 0.0f64;
        let mut previous = robot.fk(from).translation.vector;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let q: Joints = std::array::from_fn(|i| from[i] + (to[i] - from[i]) * s);
            let p = robot.fk(&q).translation.vector;
            longest = longest.max((p - previous).norm());
            previous = p;
        }
        if longest <= step_m || n >= 400 {
            return n;
        }
        n *= 2;
    }
}

/// The poses in the order a greedy nearest-neighbour tour from `start` visits them (largest
/// joint change as the distance).
fn nearest_first(start: &Joints, mut poses: Vec<Joints>) -> Vec<Joints> {
    let distance = |a: &Joints, b: &Joints| {
        (0..N_JOINTS)
            .map(|i| (a[i] - b[i]).abs())
            .fold(0.0f64, f64::max)
    };
    let mut out = Vec::with_capacity(poses.len());
    let mut here = *start;
    while !poses.is_empty() {
        let (k, _) = poses
            .iter()
            .enumerate()
            .map(|(k, q)| (k, distance(&here, q)))
            .fold(
                (0, f64::INFINITY),
                |best, c| if c.1 < best.1 { c } else { best },
            );
        here = poses.swap_remove(k);
        out.push(here);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::camera::Intrinsics;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A camera 0.6 m from the tag at home, looking at it; the tag on the back of the hand.
    fn cell() -> (Robot, HandEye, Intrinsics) {
        let robot = arms::jaco2();
        let tool_from_tag = Isometry3::from_parts(
            Translation3::new(0.0, 0.045, -0.10),
            UnitQuaternion::identity(),
        );
        let tag = robot.fk(&robot.home) * tool_from_tag;
        let outward = tag.rotation * -Vector3::z();
        let eye = tag.translation.vector + outward * 0.6;
        let base_from_camera =
            Isometry3::face_towards(&eye.into(), &tag.translation.vector.into(), &Vector3::z());
        // face_towards points +z at the target: a camera looks along its +z.
        let he = HandEye {
            base_from_camera,
            tool_from_tag,
        };
        (
            robot,
            he,
            Intrinsics::pinhole(640, 480, 600.0, 600.0, 320.0, 240.0),
        )
    }

    #[test]
    fn the_rough_placement_from_one_view_is_the_camera_when_the_mount_is_right() {
        let (robot, he, _) = cell();
        let q = robot.home;
        let seen = he.camera_from_tag(&robot, &q);
        let rough = rough_hand_eye(&robot, &q, &seen, &he.tool_from_tag);
        let d = rough.base_from_camera.inverse() * he.base_from_camera;
        assert!(d.translation.vector.norm() < 1e-9);
        assert!(d.rotation.angle() < 1e-9);
    }

    #[test]
    fn a_run_visits_every_pose_holding_still_and_returns_within_limits() {
        let (robot, he, k) = cell();
        let opts = RunOptions::default();
        let plan = PlanOptions {
            speed_scale: 0.3,
            ..PlanOptions::default()
        };
        let run = plan_run(&robot, &robot.home, &he, &k, 0.03, &opts, &plan).expect("a run");
        assert!(run.poses.len() >= MIN_POSES, "{} poses", run.poses.len());
        assert_eq!(run.holds.len(), run.poses.len());
        assert!(run.report.ok, "{:?}", run.report.reasons);
        // Times rise; it starts and ends at the start.
        assert!(run.waypoints.windows(2).all(|w| w[1].t_secs > w[0].t_secs));
        let first = run.waypoints.first().expect("waypoints").q;
        let last = run.waypoints.last().expect("waypoints").q;
        assert_eq!(first, robot.home);
        assert!((0..6).all(|i| (last[i] - robot.home[i]).abs() < 1e-12));
        // At each hold the arm is at its pose at both ends, for the hold's length.
        for h in &run.holds {
            assert!((h.to_secs - h.from_secs - opts.hold_secs).abs() < 1e-9);
            for t in [h.from_secs, h.to_secs] {
                let w = run
                    .waypoints
                    .iter()
                    .find(|w| (w.t_secs - t).abs() < 1e-9)
                    .expect("a waypoint at the hold's ends");
                assert!((0..6).all(|i| (w.q[i] - run.poses[h.pose][i]).abs() < 1e-12));
            }
        }
        // Every pose keeps the tag in view of the camera the run was planned with.
        for q in &run.poses {
            assert!(crate::handeye::tag_visible(
                &robot,
                &k,
                &he,
                0.03,
                q,
                0.0,
                80f64.to_radians()
            ));
        }
    }

    #[test]
    fn a_camera_that_cannot_see_the_tag_gives_no_run_and_says_why() {
        let (robot, mut he, k) = cell();
        // The camera turned away from the arm.
        he.base_from_camera = Isometry3::from_parts(
            he.base_from_camera.translation,
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                * he.base_from_camera.rotation,
        );
        let err = plan_run(
            &robot,
            &robot.home,
            &he,
            &k,
            0.03,
            &RunOptions::default(),
            &PlanOptions::default(),
        )
        .expect_err("no run");
        assert!(matches!(err, RunError::TooFewPoses { .. }), "{err}");
        assert!(err.to_string().contains("keep the tag in view"));
    }

    #[test]
    fn bad_settings_are_named() {
        let (robot, he, k) = cell();
        for (o, needle) in [
            (
                RunOptions {
                    hold_secs: f64::NAN,
                    ..RunOptions::default()
                },
                "hold",
            ),
            (
                RunOptions {
                    poses: 3,
                    ..RunOptions::default()
                },
                "poses",
            ),
        ] {
            let e = plan_run(
                &robot,
                &robot.home,
                &he,
                &k,
                0.03,
                &o,
                &PlanOptions::default(),
            )
            .expect_err("refused");
            assert!(e.to_string().contains(needle), "{e}");
        }
    }
}
