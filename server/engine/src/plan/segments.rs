//! The segment planner: [`plan`] checks the request, turns the task into moves, follows each
//! move as a straight tool segment with waypoints at most `step_m` apart (IK seeded from the
//! waypoint before), falls back to a joint-space path for a transit that cannot be straight,
//! times every move within the limits and validates the whole. The request's bounds
//! ([`MIN_STEP_M`], [`MAX_STEP_M`], [`MIN_SPEED_SCALE`], [`MAX_WAYPOINTS_PER_SEGMENT`]), its
//! errors ([`PlanError`]) and the [`Plan`] it returns live here too.

use crate::ik::{self, Goal, IkOptions, Locks, Require};
use crate::plan_types::{Gripper, PlanOptions, Segment, Task, Waypoint};
use crate::pose::top_down;
use crate::robot::{Joints, Robot, RobotError};
use crate::trajectory::{self, Limits};
use crate::validate::{validate, ValidationReport};
use nalgebra::{UnitQuaternion, Vector3};
use std::time::Duration;

/// A timed, validated plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The waypoints (up to the first unreachable one, if planning failed).
    pub waypoints: Vec<Waypoint>,
    /// The validation report.
    pub report: ValidationReport,
    /// The locks the controller planned with.
    pub planned_locks: Locks,
    /// The locks the arm really has when this plan runs (the unadapted plan differs).
    pub arm_locks: Locks,
}

/// The smallest waypoint step a plan may ask for, m (the default is 5 mm).
pub const MIN_STEP_M: f64 = 0.0005;

/// The largest waypoint step a plan may ask for, m.
pub const MAX_STEP_M: f64 = 0.05;

/// The smallest speed scale a plan may ask for (1 % of the joints' limits; the server's bound
/// too). Slower is a mistake, not a plan: 1e-9 gave a move of 3.6e9 s.
pub const MIN_SPEED_SCALE: f64 = 0.01;

/// The most waypoints one segment may have, counted before anything is allocated or solved.
/// A straight move across the whole workspace (2 m) at [`MIN_STEP_M`] needs 4 000; the
/// joint-space transit, whose tool path is longer than the straight line, refines up to this
/// many. 16 384 waypoints are about 3 MB. A longer segment (at the default 5 mm step, one
/// longer than 82 m) is refused with [`PlanError::TooManyWaypoints`].
pub const MAX_WAYPOINTS_PER_SEGMENT: usize = 1 << 14;

/// Errors in a planning request (an unreachable task is not an error: its plan fails
/// validation with reasons).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// A bad start or lock.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// A task point or option is not a finite number or out of range.
    #[error("{0}")]
    Invalid(String),
    /// A segment would need more than [`MAX_WAYPOINTS_PER_SEGMENT`] waypoints: its end lies far
    /// outside any arm's workspace (refused before anything is allocated).
    #[error(
        "the move where the arm {} is {length_m:.3e} m long and would need {needed:.0} waypoints {step_m} m apart, more than the {limit} a segment may have: the point is far outside the arm's workspace",
        .segment.label()
    )]
    TooManyWaypoints {
        /// The segment.
        segment: Segment,
        /// Its straight-line length, m (may be infinite).
        length_m: f64,
        /// The waypoint step asked for, m.
        step_m: f64,
        /// Waypoints it would need (may be infinite).
        needed: f64,
        /// [`MAX_WAYPOINTS_PER_SEGMENT`].
        limit: usize,
    },
}

/// How many waypoints the straight segment from `from` to `to` needs at `step_m` (at least
/// one), or [`PlanError::TooManyWaypoints`] when that is more than
/// [`MAX_WAYPOINTS_PER_SEGMENT`] (or not a number).
fn waypoint_count(
    from: &Vector3<f64>,
    to: &Vector3<f64>,
    step_m: f64,
    segment: Segment,
) -> Result<usize, PlanError> {
    let length_m = (to - from).norm();
    let needed = (length_m / step_m).ceil();
    // Written so that NaN fails too (`f64::max` would swallow it).
    if needed <= MAX_WAYPOINTS_PER_SEGMENT as f64 {
        Ok((needed as usize).max(1))
    } else {
        Err(PlanError::TooManyWaypoints {
            segment,
            length_m,
            step_m,
            needed,
            limit: MAX_WAYPOINTS_PER_SEGMENT,
        })
    }
}

struct Move {
    to: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
    /// The approach axis is required along the move (grasp segments) ...
    axis_required: bool,
    /// ... or at least where it ends, because a grasp segment follows.
    end_axis_required: bool,
    gripper: Gripper,
    segment: Segment,
}

fn check_options(opts: &PlanOptions) -> Result<(), PlanError> {
    let positive = [
        ("hover height", opts.hover_m),
        ("waypoint step", opts.step_m),
        ("speed scale", opts.speed_scale),
        ("tool speed cap", opts.max_tool_speed_m_s),
        ("position tolerance", opts.position_tolerance_m),
        ("axis tolerance", opts.axis_tolerance_rad),
        ("gripper time", opts.gripper_secs),
    ];
    for (name, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return Err(PlanError::Invalid(format!(
                "{name} must be a positive number, got {v}"
            )));
        }
    }
    if !(MIN_SPEED_SCALE..=1.0).contains(&opts.speed_scale) {
        return Err(PlanError::Invalid(format!(
            "speed scale must be between {MIN_SPEED_SCALE} (1 %) and 1 (100 %), got {}",
            opts.speed_scale
        )));
    }
    if !(MIN_STEP_M..=MAX_STEP_M).contains(&opts.step_m) {
        return Err(PlanError::Invalid(format!(
            "waypoint step must be between {MIN_STEP_M} m and {MAX_STEP_M} m, got {}",
            opts.step_m
        )));
    }
    let finite = [
        ("table height", opts.table_z_m),
        ("table margin", opts.table_margin_m),
    ];
    for (name, v) in finite {
        if !v.is_finite() {
            return Err(PlanError::Invalid(format!(
                "{name} must be a finite number, got {v}"
            )));
        }
    }
    if !(opts.max_joint_step_rad.is_finite() && opts.max_joint_step_rad > 0.0) {
        return Err(PlanError::Invalid(format!(
            "the largest joint step must be a positive number, got {}",
            opts.max_joint_step_rad
        )));
    }
    Ok(())
}

pub(super) fn check_point(name: &str, p: &Vector3<f64>) -> Result<(), PlanError> {
    if p.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(PlanError::Invalid(format!(
            "the {name} point is not finite"
        )))
    }
}

/// Plans `task` from `start` for an arm whose controller knows `locks`.
pub fn plan(
    robot: &Robot,
    start: &Joints,
    task: &Task,
    locks: &Locks,
    opts: &PlanOptions,
) -> Result<Plan, PlanError> {
    check_options(opts)?;
    let start = locks.apply(*start);
    robot.check_joints(&start)?;
    ik::check_seed(&start, locks).map_err(|e| PlanError::Invalid(format!("the start: {e}")))?;
    let start_pose = robot.fk(&start);
    let down = top_down(&(start_pose.rotation * Vector3::x()));
    let up = Vector3::new(0.0, 0.0, opts.hover_m);
    let mv = |to, rotation, axis_required, gripper, segment| Move {
        to,
        rotation,
        axis_required,
        end_axis_required: axis_required
            || matches!(segment, Segment::Approach | Segment::Transfer),
        gripper,
        segment,
    };
    let moves = match *task {
        Task::PickAndPlace { pick_m, place_m } => {
            check_point("pick", &pick_m)?;
            check_point("place", &place_m)?;
            vec![
                mv(pick_m + up, down, false, Gripper::Open, Segment::Approach),
                mv(pick_m, down, true, Gripper::Open, Segment::DescendToPick),
                mv(pick_m, down, true, Gripper::Closed, Segment::Grip),
                mv(
                    pick_m + up,
                    down,
                    true,
                    Gripper::Closed,
                    Segment::RiseFromPick,
                ),
                mv(
                    place_m + up,
                    down,
                    false,
                    Gripper::Closed,
                    Segment::Transfer,
                ),
                mv(
                    place_m,
                    down,
                    true,
                    Gripper::Closed,
                    Segment::DescendToPlace,
                ),
                mv(place_m, down, true, Gripper::Open, Segment::Release),
                mv(
                    place_m + up,
                    down,
                    true,
                    Gripper::Open,
                    Segment::RiseFromPlace,
                ),
            ]
        }
        Task::PointToPoint { target_m } => {
            check_point("target", &target_m)?;
            vec![mv(target_m, down, false, Gripper::Open, Segment::Move)]
        }
    };
    // The points above the task's (a huge hover height can overflow).
    if let Some(m) = moves.iter().find(|m| !m.to.iter().all(|v| v.is_finite())) {
        return Err(PlanError::Invalid(format!(
            "the point where the arm {} is not finite (hover height {} m)",
            m.segment.label(),
            opts.hover_m
        )));
    }

    let mut wps = vec![Waypoint {
        t_secs: 0.0,
        q: start,
        q_actual: start,
        target_position_m: start_pose.translation.vector,
        target_rotation: start_pose.rotation,
        axis_required: false,
        gripper: Gripper::Open,
        segment: Segment::Start,
    }];
    let mut failure: Option<String> = None;
    let mut notes: Vec<String> = Vec::new();
    let limits = Limits {
        speed_scale: opts.speed_scale,
        max_tool_speed_m_s: opts.max_tool_speed_m_s,
    };
    for m in &moves {
        let Some(&from) = wps.last() else { break };
        let first = wps.len();
        if m.segment.is_task_point() {
            // A dwell: the arm holds still while the gripper works.
            wps.push(Waypoint {
                t_secs: from.t_secs + opts.gripper_secs,
                gripper: m.gripper,
                segment: m.segment,
                axis_required: m.axis_required,
                ..from
            });
            continue;
        }
        // Counted before anything is allocated or solved.
        let n = waypoint_count(&from.target_position_m, &m.to, opts.step_m, m.segment)?;
        match straight_move(robot, &from, m, n, locks, opts) {
            Ok(mut path) => wps.append(&mut path),
            Err(reason) if m.axis_required => {
                failure = Some(reason);
            }
            Err(reason) => {
                // A transit need not be straight: go in joint space to where the straight line
                // would end (the locked joint stays put, so the path is feasible by construction).
                match joint_space_move(robot, &from, m, n, locks, opts) {
                    Ok(mut path) => {
                        notes.push(format!(
                            "the arm {} along a joint-space path, not a straight line ({reason})",
                            m.segment.label()
                        ));
                        wps.append(&mut path);
                    }
                    Err(end_reason) => failure = Some(end_reason),
                }
            }
        }
        // Time the move (it starts at the previous waypoint and ends at rest).
        let qs: Vec<Joints> = std::iter::once(from.q)
            .chain(wps[first..].iter().map(|w| w.q))
            .collect();
        let tool: Vec<[f64; 3]> = std::iter::once(from.target_position_m)
            .chain(wps[first..].iter().map(|w| w.target_position_m))
            .map(Into::into)
            .collect();
        let dts = trajectory::parameterise(robot, &qs, &tool, &limits);
        let mut t = from.t_secs;
        for (w, dt) in wps[first..].iter_mut().zip(dts) {
            t += dt;
            w.t_secs = t;
        }
        if failure.is_some() {
            break;
        }
    }
    let mut report = validate(robot, &wps, opts);
    report.notes = notes;
    if let Some(f) = failure {
        report.reasons.insert(0, f);
        report.ok = false;
    }
    Ok(Plan {
        waypoints: wps,
        report,
        planned_locks: *locks,
        arm_locks: *locks,
    })
}

fn goal_for(
    m: &Move,
    position: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
    at_end: bool,
    opts: &PlanOptions,
) -> Goal {
    let axis = m.axis_required || (at_end && m.end_axis_required);
    Goal {
        position,
        rotation: Some(rotation),
        require: if axis {
            Require::Axis
        } else {
            Require::Position
        },
        axis_tolerance_rad: opts.axis_tolerance_rad,
    }
}

fn waypoint(
    m: &Move,
    q: Joints,
    position: Vector3<f64>,
    rotation: UnitQuaternion<f64>,
) -> Waypoint {
    Waypoint {
        t_secs: 0.0,
        q,
        q_actual: q,
        target_position_m: position,
        target_rotation: rotation,
        axis_required: m.axis_required,
        gripper: m.gripper,
        segment: m.segment,
    }
}

/// An IK answer that misses by a tenth of the plan's position tolerance or less (and meets the
/// axis tolerance where required) is as good as met: the validation still checks the whole path.
fn accept_close(
    r: Result<ik::IkSolution, ik::Unreachable>,
    goal: &Goal,
    opts: &PlanOptions,
) -> Result<ik::IkSolution, ik::Unreachable> {
    match r {
        Err(u)
            if u.best.position_error_m <= 0.1 * opts.position_tolerance_m
                && (goal.require < Require::Axis
                    || u.best.axis_error_rad.unwrap_or(0.0) <= opts.axis_tolerance_rad) =>
        {
            Ok(*u.best)
        }
        other => other,
    }
}

/// Planning needs 0.01 mm, not the solver's default micrometre.
fn planning_ik(max_attempts: usize, budget_ms: u64) -> IkOptions {
    IkOptions {
        max_attempts,
        max_iterations: 80,
        time_budget: Duration::from_millis(budget_ms),
        tolerance_m: 1e-5,
        tolerance_rad: 1e-5,
        ..IkOptions::default()
    }
}

/// The straight Cartesian segment in `n` waypoints (from [`waypoint_count`]), each seeded from
/// the one before (never restarted, so the path cannot jump to another branch).
fn straight_move(
    robot: &Robot,
    from: &Waypoint,
    m: &Move,
    n: usize,
    locks: &Locks,
    opts: &PlanOptions,
) -> Result<Vec<Waypoint>, String> {
    let n = n.clamp(1, MAX_WAYPOINTS_PER_SEGMENT);
    let near = planning_ik(1, 5);
    let mut seed = from.q;
    let mut path = Vec::with_capacity(n);
    for k in 1..=n {
        let s = k as f64 / n as f64;
        let position = from.target_position_m + (m.to - from.target_position_m) * s;
        let rotation = from
            .target_rotation
            .try_slerp(&m.rotation, s, 1e-9)
            .unwrap_or(m.rotation);
        let goal = goal_for(m, position, rotation, k == n, opts);
        match ik::solve(robot, &goal, locks, &seed, &near).map(|r| accept_close(r, &goal, opts)) {
            Ok(Ok(sol)) => {
                let (joint, jump) = (0..sol.q.len())
                    .map(|i| (i, (sol.q[i] - seed[i]).abs()))
                    .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
                if jump > opts.max_joint_step_rad {
                    return Err(format!(
                        "joint {} turns {:.1} deg within {:.0} mm near ({:.3}, {:.3}, {:.3}) m while the arm {} (a singularity or a branch flip)",
                        joint + 1,
                        jump.to_degrees(),
                        opts.step_m * 1e3,
                        position.x,
                        position.y,
                        position.z,
                        m.segment.label()
                    ));
                }
                seed = sol.q;
                path.push(waypoint(m, sol.q, position, rotation));
            }
            Ok(Err(u)) => {
                return Err(format!(
                    "no configuration reaches ({:.3}, {:.3}, {:.3}) m on the straight line while the arm {}: {}",
                    position.x,
                    position.y,
                    position.z,
                    m.segment.label(),
                    u.reason
                ))
            }
            Err(e) => return Err(e.to_string()),
        }
    }
    Ok(path)
}

/// A transit in joint space to the move's end pose, from `n` waypoints (the straight line's
/// count) refined until the tool moves at most `step_m` between waypoints or there are
/// [`MAX_WAYPOINTS_PER_SEGMENT`]. The waypoints' target positions are where the tool then is.
fn joint_space_move(
    robot: &Robot,
    from: &Waypoint,
    m: &Move,
    n: usize,
    locks: &Locks,
    opts: &PlanOptions,
) -> Result<Vec<Waypoint>, String> {
    let goal = goal_for(m, m.to, m.rotation, true, opts);
    let end = match ik::solve(robot, &goal, locks, &from.q, &planning_ik(40, 40))
        .map(|r| accept_close(r, &goal, opts))
    {
        Ok(Ok(sol)) => sol.q,
        Ok(Err(u)) => {
            return Err(format!(
                "no configuration reaches ({:.3}, {:.3}, {:.3}) m where the arm {}: {}",
                m.to.x,
                m.to.y,
                m.to.z,
                m.segment.label(),
                u.reason
            ))
        }
        Err(e) => return Err(e.to_string()),
    };
    let mut n = n.clamp(1, MAX_WAYPOINTS_PER_SEGMENT);
    loop {
        let qs: Vec<Joints> = (1..=n)
            .map(|k| {
                let s = k as f64 / n as f64;
                std::array::from_fn(|i| from.q[i] + (end[i] - from.q[i]) * s)
            })
            .collect();
        let tool: Vec<Vector3<f64>> = qs.iter().map(|q| robot.fk(q).translation.vector).collect();
        let mut previous = robot.fk(&from.q).translation.vector;
        let mut longest = 0.0f64;
        for p in &tool {
            longest = longest.max((p - previous).norm());
            previous = *p;
        }
        if longest <= opts.step_m || n >= MAX_WAYPOINTS_PER_SEGMENT {
            return Ok(qs
                .iter()
                .zip(&tool)
                .enumerate()
                .map(|(k, (q, p))| {
                    let s = (k + 1) as f64 / n as f64;
                    let rotation = from
                        .target_rotation
                        .try_slerp(&m.rotation, s, 1e-9)
                        .unwrap_or(m.rotation);
                    waypoint(m, *q, *p, rotation)
                })
                .collect());
        }
        n = (n * 2).min(MAX_WAYPOINTS_PER_SEGMENT);
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::arms;
    use crate::scenario;

    /// The paper's task: pick at A, place at C (the comparison's and the offer's tests use it too).
    pub(in crate::plan) fn paper_task() -> Task {
        Task::PickAndPlace {
            pick_m: scenario::POINT_A,
            place_m: scenario::POINT_C,
        }
    }

    #[test]
    fn healthy_pick_and_place_passes_and_follows_the_path() {
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let p = plan(&robot, &robot.home, &paper_task(), &Locks::none(), &opts).expect("valid");
        assert!(p.report.ok, "{:?}", p.report.reasons);
        assert!(p.report.max_position_error_m < 1e-4);
        assert!(
            p.report.max_axis_error_rad < 1e-3,
            "the healthy arm holds the axis within 0.06 deg"
        );
        assert!(p.report.notes.is_empty(), "{:?}", p.report.notes);
        // Waypoints at most 5 mm apart along the path, time strictly increasing.
        for w in p.waypoints.windows(2) {
            assert!(
                (w[1].target_position_m - w[0].target_position_m).norm() <= opts.step_m + 1e-12
            );
            assert!(w[1].t_secs > w[0].t_secs);
        }
        assert!(
            p.report.max_velocity_ratio <= 1.0 + 1e-6
                && p.report.max_acceleration_ratio <= 1.0 + 1e-6
        );
        let grips: Vec<_> = p
            .waypoints
            .iter()
            .filter(|w| w.segment == Segment::Grip)
            .collect();
        assert_eq!(grips.len(), 1);
        assert!((grips[0].target_position_m - scenario::POINT_A).norm() < 1e-12);
    }

    #[test]
    fn full_speed_timing_keeps_every_limit_where_the_rounds_do_not_settle() {
        // At full speed from this pose the rate-lowering rounds once left a bend at 113 % of
        // a joint's acceleration limit; the path is now slowed as a whole where they do not
        // settle. (The task itself ends out of reach: only the timing is under test.)
        let robot = arms::jaco2();
        let opts = PlanOptions {
            speed_scale: 1.0,
            ..PlanOptions::default()
        };
        let lock = Locks::one(&robot, 4, 200f64.to_radians()).expect("lock");
        let start: Joints = [295.28, 230.10, 100.56, 200.0, -60.38, 280.64].map(f64::to_radians);
        let task = Task::PickAndPlace {
            pick_m: scenario::POINT_A,
            place_m: Vector3::new(-0.23, -0.72, 0.03),
        };
        let p = plan(&robot, &start, &task, &lock, &opts).expect("valid");
        assert!(p.waypoints.len() > 100);
        assert!(
            p.report.max_acceleration_ratio <= 1.0 + 1e-6,
            "{}",
            p.report.max_acceleration_ratio
        );
        assert!(p.report.max_velocity_ratio <= 1.0 + 1e-6);
        assert!(!p.report.reasons.iter().any(|r| r.contains("accelerates")));
    }

    #[test]
    fn unreachable_task_fails_with_a_reason() {
        let robot = arms::jaco2();
        let task = Task::PickAndPlace {
            pick_m: Vector3::new(1.5, 0.0, 0.02),
            place_m: scenario::POINT_C,
        };
        let p = plan(
            &robot,
            &robot.home,
            &task,
            &Locks::none(),
            &PlanOptions::default(),
        )
        .expect("valid");
        assert!(!p.report.ok);
        assert!(
            p.report.reasons[0].contains("no configuration reaches"),
            "{:?}",
            p.report.reasons
        );
    }

    #[test]
    fn table_clearance_is_checked() {
        let robot = arms::jaco2();
        let task = Task::PickAndPlace {
            pick_m: Vector3::new(0.16, -0.25, 0.002),
            place_m: scenario::POINT_C,
        };
        let p = plan(
            &robot,
            &robot.home,
            &task,
            &Locks::none(),
            &PlanOptions::default(),
        )
        .expect("valid");
        assert!(!p.report.ok);
        assert!(
            p.report.reasons.iter().any(|r| r.contains("of the table")),
            "{:?}",
            p.report.reasons
        );
    }

    #[test]
    fn bad_requests_are_errors() {
        let robot = arms::jaco2();
        let nan = Task::PointToPoint {
            target_m: Vector3::new(f64::NAN, 0.0, 0.0),
        };
        assert!(plan(
            &robot,
            &robot.home,
            &nan,
            &Locks::none(),
            &PlanOptions::default()
        )
        .is_err());
        let opts = PlanOptions {
            speed_scale: 2.0,
            ..PlanOptions::default()
        };
        assert!(plan(&robot, &robot.home, &paper_task(), &Locks::none(), &opts).is_err());
    }

    #[test]
    fn ur5e_plans_too() {
        let robot = arms::ur5e();
        let task = Task::PickAndPlace {
            pick_m: Vector3::new(0.4, -0.2, 0.05),
            place_m: Vector3::new(0.3, 0.3, 0.05),
        };
        let p = plan(
            &robot,
            &robot.home,
            &task,
            &Locks::none(),
            &PlanOptions::default(),
        )
        .expect("valid");
        assert!(p.report.ok, "{:?}", p.report.reasons);
    }

    /// A point-to-point task (the offer's tests use it too).
    pub(in crate::plan) fn point_to(target_m: Vector3<f64>) -> Task {
        Task::PointToPoint { target_m }
    }

    #[test]
    fn a_move_across_the_workspace_at_the_smallest_step_fits() {
        let from = Vector3::new(-1.0, 0.0, 0.2);
        let to = Vector3::new(1.0, 0.0, 0.2);
        let n = waypoint_count(&from, &to, MIN_STEP_M, Segment::Move).expect("fits");
        assert_eq!(n, 4000);
        assert!(
            4 * n <= MAX_WAYPOINTS_PER_SEGMENT,
            "room for a longer joint-space path"
        );
        // Just past the limit, and not a number.
        let past = Vector3::new(0.01 * (MAX_WAYPOINTS_PER_SEGMENT as f64 + 1.0), 0.0, 0.0);
        assert!(waypoint_count(&Vector3::zeros(), &past, 0.01, Segment::Move).is_err());
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(waypoint_count(&Vector3::zeros(), &nan, 0.01, Segment::Move).is_err());
        assert_eq!(
            waypoint_count(&from, &from, MIN_STEP_M, Segment::Move).expect("fits"),
            1
        );
        // A real plan at the smallest step passes and keeps its waypoints that close.
        let robot = arms::jaco2();
        let opts = PlanOptions {
            step_m: MIN_STEP_M,
            ..PlanOptions::default()
        };
        let p = plan(
            &robot,
            &robot.home,
            &point_to(scenario::P2P_END),
            &Locks::none(),
            &opts,
        )
        .expect("valid");
        assert!(p.report.ok, "{:?}", p.report.reasons);
        assert!(p.waypoints.len() > 500, "{}", p.waypoints.len());
        for w in p.waypoints.windows(2) {
            assert!((w[1].target_position_m - w[0].target_position_m).norm() <= MIN_STEP_M + 1e-12);
        }
    }

    #[test]
    fn the_joint_space_transit_never_refines_past_the_limit() {
        // A step no path can meet: the refinement doubles up to the limit and stops there.
        let robot = arms::jaco2();
        let opts = PlanOptions {
            step_m: 1e-12,
            ..PlanOptions::default()
        };
        let pose = robot.fk(&robot.home);
        let from = Waypoint {
            t_secs: 0.0,
            q: robot.home,
            q_actual: robot.home,
            target_position_m: pose.translation.vector,
            target_rotation: pose.rotation,
            axis_required: false,
            gripper: Gripper::Open,
            segment: Segment::Start,
        };
        let m = Move {
            to: scenario::P2P_END,
            rotation: top_down(&(pose.rotation * Vector3::x())),
            axis_required: false,
            end_axis_required: false,
            gripper: Gripper::Open,
            segment: Segment::Move,
        };
        let path =
            joint_space_move(&robot, &from, &m, 3, &Locks::none(), &opts).expect("reachable");
        assert_eq!(path.len(), MAX_WAYPOINTS_PER_SEGMENT);
    }

    #[test]
    fn speed_scale_and_step_are_bounded() {
        let robot = arms::jaco2();
        let task = point_to(scenario::P2P_END);
        let with = |speed_scale: f64, step_m: f64| PlanOptions {
            speed_scale,
            step_m,
            ..PlanOptions::default()
        };
        for (speed, step) in [
            (0.009, 0.005),
            (1e-9, 0.005),
            (1.01, 0.005),
            (0.1, 0.0004),
            (0.1, 1e-300),
            (0.1, 0.051),
        ] {
            let err = plan(
                &robot,
                &robot.home,
                &task,
                &Locks::none(),
                &with(speed, step),
            )
            .expect_err("refused");
            let PlanError::Invalid(m) = &err else {
                panic!("{err:?}");
            };
            assert!(
                m.contains("between 0.01 (1 %) and 1") || m.contains("between 0.0005 m and 0.05 m"),
                "{m}"
            );
        }
        // The bounds themselves plan; at 1 % the move takes long, and is timed, not sampled.
        let slow = plan(
            &robot,
            &robot.home,
            &task,
            &Locks::none(),
            &with(MIN_SPEED_SCALE, 0.05),
        )
        .expect("valid");
        assert!(slow.report.ok, "{:?}", slow.report.reasons);
        let fast =
            plan(&robot, &robot.home, &task, &Locks::none(), &with(1.0, 0.05)).expect("valid");
        assert!(slow.report.duration_secs > 5.0 * fast.report.duration_secs);
        for bad in [
            PlanOptions {
                table_z_m: f64::NAN,
                ..PlanOptions::default()
            },
            PlanOptions {
                table_margin_m: f64::INFINITY,
                ..PlanOptions::default()
            },
            PlanOptions {
                max_joint_step_rad: f64::NAN,
                ..PlanOptions::default()
            },
        ] {
            assert!(matches!(
                plan(&robot, &robot.home, &task, &Locks::none(), &bad),
                Err(PlanError::Invalid(_))
            ));
        }
    }

    #[test]
    fn a_start_beyond_the_seed_range_is_refused() {
        let robot = arms::jaco2();
        let mut start = robot.home;
        start[0] = 1e300; // joint 1 is continuous: finite and within its (absent) limits
        assert!(robot.check_joints(&start).is_ok());
        let err = plan(
            &robot,
            &start,
            &point_to(scenario::P2P_END),
            &Locks::none(),
            &PlanOptions::default(),
        )
        .expect_err("refused");
        assert!(err.to_string().contains("seed joint 1"), "{err}");
    }
}
