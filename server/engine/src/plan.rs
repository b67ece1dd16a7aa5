//! Cartesian planning: point-to-point and pick-and-place as straight tool segments with
//! waypoints at most `step_m` apart, IK seeded along the path, timed within the limits, and
//! validated. A fault gives three plans side by side (the paper's Fig. 6): the healthy arm, the
//! arm with the joint stuck but the controller unaware, and the plan adapted to the lock.
//!
//! Pick-and-place: from the start to above the pick point (hover height), down, grip, up, over
//! to above the place point, down, release, up. The grasp is top-down: the tool's approach axis
//! points along base -z within `axis_tolerance_rad` while it descends, grips, rises and releases;
//! in transit the axis is pursued but not required.

use crate::ik::{self, Goal, IkOptions, Locks, Require};
use crate::pose::top_down;
use crate::robot::{Joints, Robot, RobotError};
use crate::trajectory::{self, Limits};
use crate::validate::{validate, ValidationReport};
use nalgebra::{UnitQuaternion, Vector3};
use std::time::Duration;

/// What the arm is asked to do. Positions are the tool point in the base frame, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Task {
    /// Pick at one point, place at another, both approached from above.
    PickAndPlace {
        /// Where to grip.
        pick_m: Vector3<f64>,
        /// Where to release.
        place_m: Vector3<f64>,
    },
    /// Move the tool to a point, turning it to point down on the way.
    PointToPoint {
        /// Where to go.
        target_m: Vector3<f64>,
    },
}

/// Planning settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanOptions {
    /// Height above the pick and place points to approach from, m.
    pub hover_m: f64,
    /// Largest distance between Cartesian waypoints, m.
    pub step_m: f64,
    /// Fraction of the joints' velocity and acceleration limits to use.
    pub speed_scale: f64,
    /// Tool speed cap, m/s (ISO 10218 reduced speed: 0.25).
    pub max_tool_speed_m_s: f64,
    /// How far the tool may be from its path and still pass, m.
    pub position_tolerance_m: f64,
    /// How far the approach axis may tilt from vertical during a grasp, rad.
    pub axis_tolerance_rad: f64,
    /// Table height in the base frame, m.
    pub table_z_m: f64,
    /// Clearance the tool and the arm's bodies keep above the table, m.
    pub table_margin_m: f64,
    /// Time to close or open the gripper, s.
    pub gripper_secs: f64,
    /// Largest joint change between neighbouring waypoints before it counts as a branch flip.
    pub max_joint_step_rad: f64,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            hover_m: 0.10,
            step_m: 0.005,
            speed_scale: 0.10,
            max_tool_speed_m_s: 0.25,
            position_tolerance_m: 1e-3,
            axis_tolerance_rad: 20f64.to_radians(),
            table_z_m: 0.0,
            table_margin_m: 0.005,
            gripper_secs: 0.5,
            max_joint_step_rad: 10f64.to_radians(),
        }
    }
}

/// The part of a task a waypoint belongs to (the interval that ends at it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Segment {
    /// The start pose.
    Start,
    /// From the start to above the pick point.
    Approach,
    /// Down to the pick point.
    DescendToPick,
    /// Closing the gripper.
    Grip,
    /// Up from the pick point.
    RiseFromPick,
    /// Over to above the place point.
    Transfer,
    /// Down to the place point.
    DescendToPlace,
    /// Opening the gripper.
    Release,
    /// Up from the place point.
    RiseFromPlace,
    /// Point-to-point motion.
    Move,
}

impl Segment {
    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            Segment::Start => "start",
            Segment::Approach => "approach",
            Segment::DescendToPick => "descend_to_pick",
            Segment::Grip => "grip",
            Segment::RiseFromPick => "rise_from_pick",
            Segment::Transfer => "transfer",
            Segment::DescendToPlace => "descend_to_place",
            Segment::Release => "release",
            Segment::RiseFromPlace => "rise_from_place",
            Segment::Move => "move",
        }
    }

    /// A verb phrase for reports: "the tool strays ... while it {label}".
    pub fn label(self) -> &'static str {
        match self {
            Segment::Start => "starts",
            Segment::Approach => "approaches the pick point",
            Segment::DescendToPick => "descends to the pick point",
            Segment::Grip => "grips",
            Segment::RiseFromPick => "rises from the pick point",
            Segment::Transfer => "carries to the place point",
            Segment::DescendToPlace => "descends to the place point",
            Segment::Release => "releases",
            Segment::RiseFromPlace => "rises from the place point",
            Segment::Move => "moves to the target",
        }
    }

    /// Where the task's accuracy matters most: the grip and the release.
    pub fn is_task_point(self) -> bool {
        matches!(self, Segment::Grip | Segment::Release)
    }
}

/// Gripper state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gripper {
    /// Open.
    Open,
    /// Closed on the part.
    Closed,
}

/// One timed waypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Time from the plan's start, s.
    pub t_secs: f64,
    /// Commanded actuator angles, rad.
    pub q: Joints,
    /// What the arm actually does: the commands, with stuck joints where they are stuck.
    pub q_actual: Joints,
    /// Where the path wants the tool point, m.
    pub target_position_m: Vector3<f64>,
    /// The intended tool orientation.
    pub target_rotation: UnitQuaternion<f64>,
    /// Whether the approach axis is required here (grasp segments).
    pub axis_required: bool,
    /// Gripper state at this waypoint.
    pub gripper: Gripper,
    /// The segment that ends here.
    pub segment: Segment,
}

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

/// The paper's Fig. 6: three plans for one task and one fault.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanComparison {
    /// The arm without the fault.
    pub healthy: Plan,
    /// The healthy plan run on the faulty arm: the controller does not know.
    pub unadapted: Plan,
    /// The plan for the locked arm.
    pub adapted: Plan,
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

fn check_point(name: &str, p: &Vector3<f64>) -> Result<(), PlanError> {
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

impl Plan {
    /// This plan's commands run on an arm whose joints are stuck as in `arm_locks`, validated
    /// against what the arm then does.
    pub fn run_on(&self, robot: &Robot, arm_locks: &Locks, opts: &PlanOptions) -> Plan {
        let waypoints: Vec<Waypoint> = self
            .waypoints
            .iter()
            .map(|w| Waypoint {
                q_actual: arm_locks.apply(w.q),
                ..*w
            })
            .collect();
        let report = validate(robot, &waypoints, opts);
        Plan {
            waypoints,
            report,
            planned_locks: self.planned_locks,
            arm_locks: *arm_locks,
        }
    }
}

/// The three plans of the paper's Fig. 6 for `task` with the arm's joints stuck as in `fault`.
/// The start has the stuck joints at their angles, as the arm really is.
pub fn compare(
    robot: &Robot,
    start: &Joints,
    task: &Task,
    fault: &Locks,
    opts: &PlanOptions,
) -> Result<PlanComparison, PlanError> {
    let start = fault.apply(*start);
    let healthy = plan(robot, &start, task, &Locks::none(), opts)?;
    let unadapted = healthy.run_on(robot, fault, opts);
    let adapted = plan(robot, &start, task, fault, opts)?;
    Ok(PlanComparison {
        healthy,
        unadapted,
        adapted,
    })
}

/// A task near the one asked that validates, offered when the asked one does not. The task's
/// last point (the place point, or the point-to-point target) is moved horizontally, at its own
/// height, toward or away from the base's vertical axis: with a joint locked the arm's reach is a
/// shell around the shoulder, and a point beyond it (or inside it) comes within it that way. It
/// is an offer for a technician to plan and approve, never applied by itself.
#[derive(Debug, Clone, PartialEq)]
pub struct NearbyTask {
    /// The asked task with its last point moved.
    pub task: Task,
    /// The moved point, base frame, m (to 0.1 mm, so that a request echoing it plans the same).
    pub point_m: Vector3<f64>,
    /// How far the point moved, m.
    pub moved_m: f64,
    /// Toward the base's axis (the asked point was beyond the reach) or away from it.
    pub toward_base: bool,
    /// The validated plan for `task` (`report.ok`).
    pub plan: Plan,
}

/// Whether `task` validates from `start` with every joint 0.05 deg off, one way and the other
/// (the locked joints stay locked; a joint at a limit is not pushed past it): ten times the
/// encoders' noise.
fn validates_from_nearby_starts(
    robot: &Robot,
    start: &Joints,
    task: &Task,
    locks: &Locks,
    opts: &PlanOptions,
) -> Result<bool, PlanError> {
    let off = 0.05f64.to_radians();
    for sign in [1.0, -1.0] {
        let nearby: Joints = std::array::from_fn(|i| {
            robot.joints[i].clamp(start[i] + sign * off * if i % 2 == 0 { 1.0 } else { -1.0 })
        });
        if !plan(robot, &nearby, task, locks, opts)?.report.ok {
            return Ok(false);
        }
    }
    Ok(true)
}

/// [`compare`], and when the adapted plan fails, the nearest task that validates (searched up to
/// [`OFFER_MAX_MOVE_M`]): what `vlink plan` and the server's plan preview show.
pub fn compare_with_offer(
    robot: &Robot,
    start: &Joints,
    task: &Task,
    fault: &Locks,
    opts: &PlanOptions,
) -> Result<(PlanComparison, Option<NearbyTask>), PlanError> {
    let c = compare(robot, start, task, fault, opts)?;
    let offer = if c.adapted.report.ok {
        None
    } else {
        nearest_valid_task(robot, start, task, fault, opts, OFFER_MAX_MOVE_M)?
    };
    Ok((c, offer))
}

/// How far [`nearest_valid_task`] looks when vlink offers a nearby task, m.
pub const OFFER_MAX_MOVE_M: f64 = 0.05;

/// The largest `max_move_m` [`nearest_valid_task`] accepts, m: the search plans twice per 4 mm,
/// so this bounds its work (about 125 steps).
pub const OFFER_SEARCH_LIMIT_M: f64 = 0.5;

/// The margin an offer keeps beyond the least move that validates, mm.
pub const OFFER_MARGIN_MM: u32 = 2;

/// The least move of `task`'s last point, up to `max_move_m` and to the millimetre, after which
/// `plan` validates, plus [`OFFER_MARGIN_MM`] (which must validate too, and may go past
/// `max_move_m`; see [`NearbyTask`]); `None` when no such move is found. The search plans every
/// 4 mm (and at `max_move_m`) in both directions, then each millimetre of the first interval
/// that validates in each direction that validated, then the margin of the smaller: a window of
/// validity narrower than 4 mm between two steps can be missed.
pub fn nearest_valid_task(
    robot: &Robot,
    start: &Joints,
    task: &Task,
    locks: &Locks,
    opts: &PlanOptions,
    max_move_m: f64,
) -> Result<Option<NearbyTask>, PlanError> {
    if !(max_move_m.is_finite() && max_move_m > 0.0) {
        return Err(PlanError::Invalid(format!(
            "the largest move must be a positive number, got {max_move_m}"
        )));
    }
    if max_move_m > OFFER_SEARCH_LIMIT_M {
        return Err(PlanError::Invalid(format!(
            "the largest move must be at most {OFFER_SEARCH_LIMIT_M} m, got {max_move_m}"
        )));
    }
    let point = match *task {
        Task::PickAndPlace { place_m, .. } => place_m,
        Task::PointToPoint { target_m } => target_m,
    };
    check_point("task", &point)?;
    let radial = Vector3::new(point.x, point.y, 0.0);
    if radial.norm() < 1e-3 {
        return Ok(None); // on the base's axis: no horizontal direction to or from it
    }
    let inward = -radial.normalize();
    let moved = |to: Vector3<f64>| match *task {
        Task::PickAndPlace { pick_m, .. } => Task::PickAndPlace {
            pick_m,
            place_m: to,
        },
        Task::PointToPoint { .. } => Task::PointToPoint { target_m: to },
    };
    // The point `mm` millimetres along the direction, rounded to 0.1 mm, and its plan if it
    // validates; each is planned once (the fine search, the margin and its neighbours ask for
    // some twice).
    type Tried = std::collections::HashMap<(u32, bool), Option<NearbyTask>>;
    let mut tried = Tried::new();
    let validates = |tried: &mut Tried, mm: u32, toward_base: bool| -> Result<bool, PlanError> {
        if let Some(t) = tried.get(&(mm, toward_base)) {
            return Ok(t.is_some());
        }
        let sign = if toward_base { 1.0 } else { -1.0 };
        let to = (point + inward * (sign * f64::from(mm) * 1e-3)).map(|v| (v * 1e4).round() / 1e4);
        let t = moved(to);
        let p = match plan(robot, start, &t, locks, opts) {
            // Moved outward past what a segment may hold: it does not validate either.
            Err(PlanError::TooManyWaypoints { .. }) => {
                tried.insert((mm, toward_base), None);
                return Ok(false);
            }
            other => other?,
        };
        let found = p.report.ok.then(|| NearbyTask {
            task: t,
            point_m: to,
            moved_m: (to - point).norm(),
            toward_base,
            plan: p,
        });
        let ok = found.is_some();
        tried.insert((mm, toward_base), found);
        Ok(ok)
    };
    const COARSE_MM: u32 = 4;
    let max_mm = ((max_move_m * 1e3).floor() as u32).max(1);
    let mut mm = COARSE_MM.min(max_mm);
    loop {
        // Each direction that validates at this step: its first millimetre of the interval that
        // validates (`mm` does) ...
        let mut found = Vec::new();
        for toward_base in [true, false] {
            if validates(&mut tried, mm, toward_base)? {
                let mut least = mm;
                for fine in (mm.saturating_sub(COARSE_MM - 1)).max(1)..mm {
                    if validates(&mut tried, fine, toward_base)? {
                        least = fine;
                        break;
                    }
                }
                found.push((least, toward_base));
            }
        }
        // ... the smaller first, with the margin beyond it, so that the offer does not sit on
        // the edge where the encoders' noise in the next start could tip it over: the offered
        // point validates, so do the points a millimetre either side of it, and so does the
        // offered point from starts a little off this one.
        found.sort_by_key(|&(least, toward_base)| (least, !toward_base));
        for (least, toward_base) in found {
            let offered = least + OFFER_MARGIN_MM;
            if validates(&mut tried, offered, toward_base)?
                && validates(&mut tried, offered - 1, toward_base)?
                && validates(&mut tried, offered + 1, toward_base)?
            {
                let spared = tried
                    .remove(&(offered, toward_base))
                    .flatten()
                    .expect("planned and valid");
                if validates_from_nearby_starts(robot, start, &spared.task, locks, opts)? {
                    return Ok(Some(spared));
                }
                tried.insert((offered, toward_base), Some(spared));
            }
        }
        if mm >= max_mm {
            break;
        }
        mm = (mm + COARSE_MM).min(max_mm);
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::scenario;

    fn paper_task() -> Task {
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
    fn paper_fig6_fault_is_planned_honestly() {
        // Fig. 6: joint 3 stuck at 50 deg, pick at A, place at C. The unaware controller misses
        // by centimetres. With the elbow fixed at 50 deg the point above C lies just outside the
        // arm's reach in this model, so the adapted plan fails closed and says where.
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let fault = Locks::one(&robot, 3, 50f64.to_radians()).expect("lock");
        let c = compare(&robot, &robot.home, &paper_task(), &fault, &opts).expect("valid");
        assert!(c.healthy.report.ok, "{:?}", c.healthy.report.reasons);
        assert!(!c.unadapted.report.ok);
        assert!(
            c.unadapted.report.task_position_error_m > 0.02,
            "the unaware controller misses by centimetres"
        );
        assert!(c
            .unadapted
            .report
            .reasons
            .iter()
            .any(|r| r.contains("misses")));
        assert!(!c.adapted.report.ok);
        assert!(
            c.adapted.report.reasons[0].contains("(-0.160, -0.500, 0.130)"),
            "{:?}",
            c.adapted.report.reasons
        );
        assert!(c
            .adapted
            .waypoints
            .iter()
            .all(|w| w.q[2] == 50f64.to_radians()));
    }

    #[test]
    fn a_table2_cell_just_out_of_tolerance_is_offered_the_nearest_place_that_validates() {
        // Joint 4 stuck at 70 deg: above C the tool cannot point within 20 deg of vertical, a
        // millimetre nearer the base it can. The offer moves the place toward the base at C's
        // height, the pick untouched, and its plan validates.
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let lock = Locks::one(&robot, 4, 70f64.to_radians()).expect("lock");
        let start = lock.apply(robot.home);
        assert!(
            !plan(&robot, &start, &paper_task(), &lock, &opts)
                .expect("valid")
                .report
                .ok
        );
        let near = nearest_valid_task(&robot, &start, &paper_task(), &lock, &opts, 0.05)
            .expect("valid request")
            .expect("a place within 5 cm validates");
        assert!(near.toward_base);
        assert!(
            near.moved_m > 0.0029 && near.moved_m < 0.005,
            "moved {} m",
            near.moved_m
        );
        assert!((near.point_m.z - scenario::POINT_C.z).abs() < 1e-9);
        let radial = |p: &Vector3<f64>| p.xy().norm();
        assert!(
            (radial(&scenario::POINT_C) - radial(&near.point_m) - near.moved_m).abs() < 2e-4,
            "a move straight toward the base's axis"
        );
        assert_eq!(
            near.task,
            Task::PickAndPlace {
                pick_m: scenario::POINT_A,
                place_m: near.point_m
            }
        );
        assert!(near.plan.report.ok, "{:?}", near.plan.report.reasons);
        // The least move to the millimetre, plus the margin: one millimetre less than the
        // least does not validate.
        let toward_c = (scenario::POINT_C - near.point_m).normalize();
        let less = near.point_m + toward_c * (f64::from(OFFER_MARGIN_MM) + 1.0) * 1e-3;
        let shorter = plan(
            &robot,
            &start,
            &Task::PickAndPlace {
                pick_m: scenario::POINT_A,
                place_m: less,
            },
            &lock,
            &opts,
        )
        .expect("valid");
        assert!(!shorter.report.ok);
        // The release happens at the moved point.
        let release = near
            .plan
            .waypoints
            .iter()
            .find(|w| w.segment == Segment::Release)
            .expect("a release");
        assert!((release.target_position_m - near.point_m).norm() < 1e-12);
        assert!(
            (robot.fk(&release.q_actual).translation.vector - near.point_m).norm()
                <= opts.position_tolerance_m
        );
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
    fn no_nearby_task_is_invented_when_none_validates() {
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let lock = Locks::one(&robot, 3, 50f64.to_radians()).expect("lock");
        let start = lock.apply(robot.home);
        let far = Task::PointToPoint {
            target_m: Vector3::new(0.9, -0.9, 0.3),
        };
        assert_eq!(
            nearest_valid_task(&robot, &start, &far, &lock, &opts, 0.02).expect("valid"),
            None
        );
        // The paper's Fig. 6 case: with the elbow fixed at 50 deg the tool cannot point down
        // anywhere within 5 cm of C at C's height (about 60 deg off above C itself).
        assert_eq!(
            nearest_valid_task(&robot, &start, &paper_task(), &lock, &opts, 0.05).expect("valid"),
            None
        );
        assert!(matches!(
            nearest_valid_task(&robot, &start, &far, &lock, &opts, f64::NAN),
            Err(PlanError::Invalid(_))
        ));
    }

    #[test]
    fn a_wrist_fault_is_adapted_and_the_unaware_plan_misses() {
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let fault = Locks::one(&robot, 4, 30f64.to_radians()).expect("lock");
        let c = compare(&robot, &robot.home, &paper_task(), &fault, &opts).expect("valid");
        assert!(!c.unadapted.report.ok);
        assert!(c.unadapted.report.task_position_error_m > 0.02);
        assert!(c.adapted.report.ok, "{:?}", c.adapted.report.reasons);
        assert!(c.adapted.report.task_position_error_m < 1e-4);
        assert!(c.adapted.report.max_axis_error_rad <= opts.axis_tolerance_rad);
        assert!(c
            .adapted
            .waypoints
            .iter()
            .all(|w| w.q[3] == 30f64.to_radians()));
        for w in c.adapted.waypoints.windows(2) {
            assert!((w[1].target_position_m - w[0].target_position_m).norm() <= opts.step_m + 1e-9);
        }
        // With five joints left the roll drifts; it is measured, not hidden.
        assert!(c
            .adapted
            .report
            .max_rpy_deviation_rad
            .iter()
            .any(|&d| d > 1e-3));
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
    fn point_to_point_of_figs_7_and_8() {
        // Start to (0.20, -0.45, 0.02) with joint 3 stuck at 70 deg.
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let task = Task::PointToPoint {
            target_m: scenario::P2P_END,
        };
        let fault = Locks::one(&robot, 3, 70f64.to_radians()).expect("lock");
        let c = compare(&robot, &robot.home, &task, &fault, &opts).expect("valid");
        assert!(c.healthy.report.ok, "{:?}", c.healthy.report.reasons);
        assert!(c.adapted.report.ok, "{:?}", c.adapted.report.reasons);
        let last = c.adapted.waypoints.last().expect("waypoints");
        assert!((robot.fk(&last.q_actual).translation.vector - scenario::P2P_END).norm() < 1e-4);
        assert!(!c.unadapted.report.ok);
        assert!(c
            .unadapted
            .report
            .reasons
            .iter()
            .any(|r| r.contains("misses its target")));
        // Time runs from rest to rest within the limits.
        assert!(c.adapted.report.max_velocity_ratio <= 1.0 + 1e-6);
        assert!(c.adapted.report.max_acceleration_ratio <= 1.0 + 1e-6);
        assert!(c.adapted.report.duration_secs > 1.0);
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

    fn point_to(target_m: Vector3<f64>) -> Task {
        Task::PointToPoint { target_m }
    }

    #[test]
    fn far_targets_are_refused_before_any_waypoint_is_allocated() {
        // Issue 9: 1e7 m asked for 2e9 waypoints (336 GB) and aborted the server; 1e308
        // overflowed the capacity. Both are refused by count; the test running is the proof
        // that nothing was allocated for them.
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        for target in [
            Vector3::new(1e7, 0.0, 0.3),
            Vector3::new(1e308, 0.0, 0.3),
            Vector3::new(-1e308, 1e308, -1e308),
        ] {
            let err = plan(
                &robot,
                &robot.home,
                &point_to(target),
                &Locks::none(),
                &opts,
            )
            .expect_err("refused");
            let PlanError::TooManyWaypoints {
                segment,
                needed,
                limit,
                ..
            } = err
            else {
                panic!("{err:?}");
            };
            assert_eq!(segment, Segment::Move);
            assert_eq!(limit, MAX_WAYPOINTS_PER_SEGMENT);
            assert!(needed > limit as f64, "{needed}");
            assert!(err.to_string().contains("far outside"), "{err}");
            let lock = Locks::one(&robot, 3, 50f64.to_radians()).expect("lock");
            assert!(matches!(
                compare_with_offer(&robot, &robot.home, &point_to(target), &lock, &opts),
                Err(PlanError::TooManyWaypoints { .. })
            ));
        }
        // The place point far away: the pick is planned, the transfer is refused.
        let far_place = Task::PickAndPlace {
            pick_m: scenario::POINT_A,
            place_m: Vector3::new(0.0, -1e7, 0.03),
        };
        assert!(matches!(
            plan(&robot, &robot.home, &far_place, &Locks::none(), &opts),
            Err(PlanError::TooManyWaypoints {
                segment: Segment::Transfer,
                ..
            })
        ));
        // A hover height that overflows the point above the pick.
        let high = Task::PickAndPlace {
            pick_m: Vector3::new(0.1, 0.1, 1e308),
            place_m: scenario::POINT_C,
        };
        let opts_high = PlanOptions {
            hover_m: 1e308,
            ..opts
        };
        let err = plan(&robot, &robot.home, &high, &Locks::none(), &opts_high).expect_err("bad");
        assert!(
            matches!(&err, PlanError::Invalid(m) if m.contains("not finite")),
            "{err:?}"
        );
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
    fn the_offer_search_is_bounded_and_a_start_at_a_limit_is_not_an_error() {
        let robot = arms::jaco2();
        let opts = PlanOptions::default();
        let lock = Locks::one(&robot, 4, 70f64.to_radians()).expect("lock");
        let start = lock.apply(robot.home);
        for max_move_m in [1e308, OFFER_SEARCH_LIMIT_M * 1.01] {
            let err = nearest_valid_task(&robot, &start, &paper_task(), &lock, &opts, max_move_m)
                .expect_err("refused");
            assert!(err.to_string().contains("at most 0.5 m"), "{err}");
        }
        // The nearby starts stay within the limits: a joint at its limit is not pushed past it.
        let mut at_limit = start;
        at_limit[1] = robot.joints[1].limits.expect("limited").0;
        assert!(
            validates_from_nearby_starts(&robot, &at_limit, &paper_task(), &lock, &opts).is_ok()
        );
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
