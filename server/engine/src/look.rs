//! The recovery's look motion: when the camera does not see the tag where the arm stopped, or
//! one view leaves the locked joint's interval too wide, a short motion of the healthy joints
//! to a few nearby configurations from which the tag is in view for every angle the locked
//! joint may have. One timed trajectory, holding still at each configuration (the start
//! included) and back to the start, planned with the locked joint at its current estimate and
//! validated like any plan, so that it is previewed and approved before the arm moves. The
//! recovery then fits the angle over every configuration seen ([`crate::recover::fit`] counts
//! each configuration's shared error once).
//!
//! Pure math: no camera, no arm.

use crate::calibration_run::{tour, Hold};
use crate::plan_types::{PlanOptions, Waypoint};
use crate::recover::Cell;
use crate::rng::SplitMix64;
use crate::robot::{Joints, Robot, N_JOINTS};
use crate::validate::ValidationReport;

/// Settings of a look motion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookOptions {
    /// Configurations visited besides the start.
    pub poses: usize,
    /// The largest change of a healthy joint from the start, rad.
    pub reach_rad: f64,
    /// How long the arm holds still at each configuration, s.
    pub hold_secs: f64,
    /// The tag must be fully in view this far inside the image, px.
    pub margin_px: f64,
    /// And face the camera within this, rad.
    pub max_tilt_rad: f64,
    /// Seed of the choice (the same inputs give the same motion).
    pub seed: u64,
}

impl Default for LookOptions {
    fn default() -> Self {
        Self {
            poses: 3,
            reach_rad: 12f64.to_radians(),
            hold_secs: 1.5,
            margin_px: 25.0,
            max_tilt_rad: 55f64.to_radians(),
            seed: 11,
        }
    }
}

/// A look motion: the configurations held (the start first), the trajectory and its holds.
#[derive(Debug, Clone)]
pub struct LookRun {
    /// The configurations, in the order visited; the first is the start.
    pub poses: Vec<Joints>,
    /// From the start through every configuration and back.
    pub waypoints: Vec<Waypoint>,
    pub holds: Vec<Hold>,
    pub report: ValidationReport,
    /// Whether the tag is in view at the start for every angle of the range.
    pub start_sees_tag: bool,
}

/// Why there is no look motion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LookError {
    #[error("joint {0} is not a joint of this arm")]
    BadJoint(usize),
    #[error("{0}")]
    Options(String),
    #[error("no configuration within {reach_deg:.0} deg of the healthy joints keeps the tag in view for every angle the locked joint may have ({lo_deg:.1} to {hi_deg:.1} deg): move the arm with its pendant so that the camera sees the tag, or check the calibration")]
    NoView {
        reach_deg: f64,
        lo_deg: f64,
        hi_deg: f64,
    },
}

/// Plans a look motion from `start` (the believed joints: the healthy joints' readings, the
/// locked joint `locked` (0-based) at its current estimate) for every angle of the locked joint
/// in `range` (rad): `opts.poses` configurations of the healthy joints within `opts.reach_rad`
/// of the start from which the tag is in view at all 7 angles of the range sampled, spread
/// apart (each chosen the farthest from those already chosen, the start included), visited
/// nearest first and back to the start, validated at the estimate.
pub fn plan_look(
    robot: &Robot,
    cell: &Cell,
    start: &Joints,
    locked: usize,
    range: (f64, f64),
    opts: &LookOptions,
    plan: &PlanOptions,
) -> Result<LookRun, LookError> {
    if locked >= N_JOINTS {
        return Err(LookError::BadJoint(locked + 1));
    }
    if !(1..=8).contains(&opts.poses) {
        return Err(LookError::Options(format!(
            "{} configurations: a look motion has 1 to 8",
            opts.poses
        )));
    }
    if !(opts.hold_secs.is_finite() && (0.2..=10.0).contains(&opts.hold_secs)) {
        return Err(LookError::Options(format!(
            "hold {} s must be in [0.2, 10]",
            opts.hold_secs
        )));
    }
    let reach_ok = opts.reach_rad.is_finite() && opts.reach_rad > 0.0 && opts.reach_rad <= 0.8;
    let range_ok = range.0.is_finite() && range.1.is_finite() && range.0 <= range.1;
    if !(reach_ok && range_ok) {
        return Err(LookError::Options(
            "the reach must be in (0, 0.8] rad and the range finite, low to high".into(),
        ));
    }
    let angles: Vec<f64> = (0..7)
        .map(|k| range.0 + (range.1 - range.0) * k as f64 / 6.0)
        .collect();
    let sees = |c: &Joints| {
        angles.iter().all(|&a| {
            let mut x = *c;
            x[locked] = a;
            robot.check_joints(&x).is_ok()
                && cell.any_tag_visible(robot, &x, opts.margin_px, opts.max_tilt_rad)
        })
    };
    let start_sees_tag = sees(start);
    let mut rng = SplitMix64::new(opts.seed);
    let candidates: Vec<Joints> = (0..1500)
        .map(|_| {
            std::array::from_fn(|i| {
                if i == locked {
                    start[i]
                } else {
                    start[i] + rng.range(-opts.reach_rad, opts.reach_rad)
                }
            })
        })
        .filter(|c| sees(c))
        .collect();
    if candidates.len() < opts.poses {
        return Err(LookError::NoView {
            reach_deg: opts.reach_rad.to_degrees(),
            lo_deg: range.0.to_degrees(),
            hi_deg: range.1.to_degrees(),
        });
    }
    // Spread: each pick the farthest (largest joint change) from the start and every pick.
    let distance = |a: &Joints, b: &Joints| {
        (0..N_JOINTS)
            .map(|i| (a[i] - b[i]).abs())
            .fold(0.0f64, f64::max)
    };
    let mut chosen: Vec<Joints> = Vec::with_capacity(opts.poses);
    while chosen.len() < opts.poses {
        let far = candidates
            .iter()
            .map(|c| {
                let d = chosen
                    .iter()
                    .chain(std::iter::once(start))
                    .map(|p| distance(c, p))
                    .fold(f64::INFINITY, f64::min);
                (d, c)
            })
            .fold((f64::NEG_INFINITY, None), |best, (d, c)| {
                if d > best.0 {
                    (d, Some(*c))
                } else {
                    best
                }
            });
        match far.1 {
            Some(c) => chosen.push(c),
            None => break,
        }
    }
    let mut poses = vec![*start];
    let mut here = *start;
    while !chosen.is_empty() {
        let k = (0..chosen.len())
            .min_by(|&a, &b| distance(&here, &chosen[a]).total_cmp(&distance(&here, &chosen[b])))
            .unwrap_or(0);
        here = chosen.swap_remove(k);
        poses.push(here);
    }
    let (waypoints, holds, report) = tour(robot, start, &poses, opts.hold_secs, plan);
    Ok(LookRun {
        poses,
        waypoints,
        holds,
        report,
        start_sees_tag,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Intrinsics;
    use crate::handeye::HandEye;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    /// A camera 0.8 m in front of the home tag, looking at it (the tag faces along its -z).
    fn cell(robot: &Robot) -> Cell {
        let tool_from_tag = crate::calibration_run::default_tool_from_tag();
        let r = robot.fk(&robot.home) * tool_from_tag;
        let eye = r.translation.vector + r.rotation * -Vector3::z() * 0.8;
        let camera =
            Isometry3::face_towards(&eye.into(), &r.translation.vector.into(), &Vector3::z());
        Cell {
            hand_eye: HandEye {
                base_from_camera: camera,
                tool_from_tag,
            },
            intrinsics: Intrinsics::pinhole(640, 480, 600.0, 600.0, 320.0, 240.0),
            tag_size_m: 0.04,
            uncertainty: None,
            layout: Vec::new(),
            view_error_px: 0.0,
        }
    }

    #[test]
    fn a_look_sees_the_tag_from_every_configuration_for_every_angle_and_comes_back() {
        let robot = crate::arms::jaco2();
        let c = cell(&robot);
        let start = robot.home;
        assert!(c.any_tag_visible(&robot, &start, 25.0, 55f64.to_radians()));
        let j = 2;
        let range = (start[j] - 3f64.to_radians(), start[j] + 3f64.to_radians());
        let run = plan_look(
            &robot,
            &c,
            &start,
            j,
            range,
            &LookOptions::default(),
            &PlanOptions::default(),
        )
        .expect("a look");
        assert_eq!(run.poses.len(), 4, "the start and 3 more");
        assert_eq!(run.poses[0], start);
        assert_eq!(run.holds.len(), 4);
        assert!(run.report.ok, "{:?}", run.report);
        for p in &run.poses[1..] {
            assert_eq!(p[j], start[j], "the locked joint never moves");
            let change = (0..N_JOINTS)
                .map(|i| (p[i] - start[i]).abs())
                .fold(0.0, f64::max);
            assert!(change <= 12f64.to_radians() + 1e-12, "{change}");
            assert!(change >= 2f64.to_radians(), "spread apart: {change}");
            for a in [range.0, range.1] {
                let mut x = *p;
                x[j] = a;
                assert!(c.any_tag_visible(&robot, &x, 25.0, 55f64.to_radians()));
            }
        }
        let last = run.waypoints.last().expect("waypoints");
        assert_eq!(last.q, start, "back at the start");
        for w in &run.waypoints {
            assert!((w.q[j] - start[j]).abs() < 1e-12);
        }
        // Holds in order, each as long as asked.
        for h in run.holds.windows(2) {
            assert!(h[1].from_secs >= h[0].to_secs);
        }
        assert!(run
            .holds
            .iter()
            .all(|h| (h.to_secs - h.from_secs - 1.5).abs() < 1e-9));
    }

    #[test]
    fn a_look_is_refused_with_a_reason_when_nothing_is_in_view_or_asked_absurdly() {
        let robot = crate::arms::jaco2();
        let mut c = cell(&robot);
        // A camera behind the arm's base, looking away.
        c.hand_eye.base_from_camera = Isometry3::from_parts(
            Translation3::new(0.0, 3.0, 0.5),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.0),
        );
        let start = robot.home;
        let err = plan_look(
            &robot,
            &c,
            &start,
            2,
            (start[2] - 0.05, start[2] + 0.05),
            &LookOptions::default(),
            &PlanOptions::default(),
        )
        .expect_err("nothing in view");
        assert!(matches!(err, LookError::NoView { .. }), "{err}");
        assert!(err.to_string().contains("keeps the tag in view"), "{err}");
        let c = cell(&robot);
        for (opts, joint, range) in [
            (
                LookOptions {
                    poses: 0,
                    ..LookOptions::default()
                },
                2,
                (0.0, 0.1),
            ),
            (
                LookOptions {
                    hold_secs: f64::NAN,
                    ..LookOptions::default()
                },
                2,
                (0.0, 0.1),
            ),
            (
                LookOptions {
                    reach_rad: 3.0,
                    ..LookOptions::default()
                },
                2,
                (0.0, 0.1),
            ),
            (LookOptions::default(), 6, (0.0, 0.1)),
            (LookOptions::default(), 2, (0.2, 0.1)),
            (LookOptions::default(), 2, (f64::NAN, 0.1)),
        ] {
            let e = plan_look(
                &robot,
                &c,
                &start,
                joint,
                range,
                &opts,
                &PlanOptions::default(),
            );
            assert!(e.is_err(), "{opts:?} {joint} {range:?}");
        }
    }
}
