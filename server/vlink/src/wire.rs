//! The JSON the command line (and later the server) speaks: degrees, millimetres and seconds
//! where people read them, metres for positions. Field names are fixed; see docs/CLI.md.

use serde::Serialize;
use vlink_engine::ik::IkSolution;
use vlink_engine::plan::{Gripper, NearbyTask, Plan, PlanComparison, Task, Waypoint};
use vlink_engine::pose::to_rpy;
use vlink_engine::scenario::SweepCell;
use vlink_engine::{Robot, ValidationReport};

fn deg6(q: &[f64; 6]) -> [f64; 6] {
    q.map(f64::to_degrees)
}

fn finite_or_none(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// `vlink fk`.
#[derive(Debug, Serialize)]
pub struct Fk {
    /// Tool position in the base frame, m.
    pub position_m: [f64; 3],
    /// base_from_tool rotation, rows.
    pub rotation: [[f64; 3]; 3],
    /// Roll, pitch, yaw (URDF convention), deg.
    pub rpy_deg: [f64; 3],
}

impl Fk {
    /// From the robot and joints.
    pub fn new(robot: &Robot, q: &[f64; 6]) -> Self {
        let t = robot.fk(q);
        let r = t.rotation.to_rotation_matrix().into_inner();
        Self {
            position_m: t.translation.vector.into(),
            rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
            rpy_deg: to_rpy(&t.rotation).map(f64::to_degrees),
        }
    }
}

/// `vlink ik`.
#[derive(Debug, Serialize)]
pub struct Ik {
    /// "ok" or "unreachable".
    pub status: &'static str,
    /// The solution (or the closest found), deg.
    pub q_deg: [f64; 6],
    /// mm.
    pub position_error_mm: f64,
    /// deg; null without a target orientation.
    pub axis_error_deg: Option<f64>,
    /// deg; null without a target orientation.
    pub orientation_error_deg: Option<f64>,
    /// What was required: "position", "axis" or "full".
    pub required: &'static str,
    /// Why unreachable; null when ok.
    pub reason: Option<String>,
    /// Restarts used.
    pub attempts: usize,
    /// Iterations over all attempts.
    pub iterations: usize,
}

impl Ik {
    /// From a solver answer.
    pub fn new(s: &IkSolution, required: &'static str, reason: Option<String>) -> Self {
        Self {
            status: if reason.is_none() {
                "ok"
            } else {
                "unreachable"
            },
            q_deg: deg6(&s.q),
            position_error_mm: s.position_error_m * 1e3,
            axis_error_deg: s.axis_error_rad.map(f64::to_degrees),
            orientation_error_deg: s.orientation_error_rad.map(f64::to_degrees),
            required,
            reason,
            attempts: s.attempts,
            iterations: s.iterations,
        }
    }
}

/// One waypoint.
#[derive(Debug, Serialize)]
pub struct WaypointOut {
    /// s from the plan's start.
    pub t_secs: f64,
    /// Commanded actuator angles, deg.
    pub q_deg: [f64; 6],
    /// What the arm does (stuck joints stay), deg.
    pub q_actual_deg: [f64; 6],
    /// Where the tool is, m.
    pub tool_position_m: [f64; 3],
    /// Where the path wanted it, m.
    pub target_position_m: [f64; 3],
    /// Tool roll, pitch, yaw, deg.
    pub tool_rpy_deg: [f64; 3],
    /// "open" or "closed".
    pub gripper: &'static str,
    /// The segment that ends here.
    pub segment: &'static str,
}

impl WaypointOut {
    fn new(robot: &Robot, w: &Waypoint) -> Self {
        let t = robot.fk(&w.q_actual);
        Self {
            t_secs: w.t_secs,
            q_deg: deg6(&w.q),
            q_actual_deg: deg6(&w.q_actual),
            tool_position_m: t.translation.vector.into(),
            target_position_m: w.target_position_m.into(),
            tool_rpy_deg: to_rpy(&t.rotation).map(f64::to_degrees),
            gripper: match w.gripper {
                Gripper::Open => "open",
                Gripper::Closed => "closed",
            },
            segment: w.segment.name(),
        }
    }
}

/// A validation report.
#[derive(Debug, Serialize)]
pub struct ReportOut {
    /// Every check passed.
    pub ok: bool,
    /// Why not.
    pub reasons: Vec<String>,
    /// What the planner did that does not fail the plan.
    pub notes: Vec<String>,
    /// Every limited joint within its limits.
    pub within_joint_limits: bool,
    /// Peak velocity as a percentage of the scaled limit.
    pub max_velocity_pct: f64,
    /// Peak acceleration as a percentage of the scaled limit.
    pub max_acceleration_pct: f64,
    /// Peak tool speed, mm/s.
    pub max_tool_speed_mm_s: f64,
    /// Smallest clearance above the table, mm.
    pub min_clearance_mm: Option<f64>,
    /// Which part.
    pub min_clearance_part: String,
    /// Largest distance from the path, mm.
    pub max_position_error_mm: f64,
    /// Largest error at the grip and release points (or the target), mm.
    pub task_position_error_mm: f64,
    /// Largest approach-axis error where required, deg.
    pub max_axis_error_deg: f64,
    /// Largest roll, pitch, yaw deviations from the intended orientation, deg.
    pub max_rpy_deviation_deg: [f64; 3],
    /// Largest joint change between neighbouring waypoints, deg.
    pub max_joint_step_deg: f64,
    /// s.
    pub duration_secs: f64,
}

impl From<&ValidationReport> for ReportOut {
    fn from(r: &ValidationReport) -> Self {
        Self {
            ok: r.ok,
            reasons: r.reasons.clone(),
            notes: r.notes.clone(),
            within_joint_limits: r.within_joint_limits,
            max_velocity_pct: r.max_velocity_ratio * 100.0,
            max_acceleration_pct: r.max_acceleration_ratio * 100.0,
            max_tool_speed_mm_s: r.max_tool_speed_m_s * 1e3,
            min_clearance_mm: finite_or_none(r.min_clearance_m * 1e3),
            min_clearance_part: r.min_clearance_part.clone(),
            max_position_error_mm: r.max_position_error_m * 1e3,
            task_position_error_mm: r.task_position_error_m * 1e3,
            max_axis_error_deg: r.max_axis_error_rad.to_degrees(),
            max_rpy_deviation_deg: r.max_rpy_deviation_rad.map(f64::to_degrees),
            max_joint_step_deg: r.max_joint_step_rad.to_degrees(),
            duration_secs: r.duration_secs,
        }
    }
}

/// One plan.
#[derive(Debug, Serialize)]
pub struct PlanOut {
    /// Same as report.ok.
    pub ok: bool,
    /// Joints the controller planned as locked: [{"joint", "angle_deg"}].
    pub planned_locks: Vec<LockOut>,
    /// Joints stuck on the arm when it runs.
    pub arm_locks: Vec<LockOut>,
    /// The timed waypoints.
    pub waypoints: Vec<WaypointOut>,
    /// The validation report.
    pub report: ReportOut,
}

/// A locked joint.
#[derive(Debug, Serialize)]
pub struct LockOut {
    /// 1-based.
    pub joint: usize,
    /// Actuator angle, deg.
    pub angle_deg: f64,
}

fn locks_out(l: &vlink_engine::Locks) -> Vec<LockOut> {
    l.0.iter()
        .enumerate()
        .filter_map(|(i, a)| {
            a.map(|a| LockOut {
                joint: i + 1,
                angle_deg: a.to_degrees(),
            })
        })
        .collect()
}

impl PlanOut {
    /// A motion of the healthy arm (a calibration run): no locks.
    pub fn motion(robot: &Robot, waypoints: &[Waypoint], report: &ValidationReport) -> Self {
        Self {
            ok: report.ok,
            planned_locks: Vec::new(),
            arm_locks: Vec::new(),
            waypoints: waypoints
                .iter()
                .map(|w| WaypointOut::new(robot, w))
                .collect(),
            report: report.into(),
        }
    }

    /// From a plan.
    pub fn new(robot: &Robot, p: &Plan) -> Self {
        Self {
            ok: p.report.ok,
            planned_locks: locks_out(&p.planned_locks),
            arm_locks: locks_out(&p.arm_locks),
            waypoints: p
                .waypoints
                .iter()
                .map(|w| WaypointOut::new(robot, w))
                .collect(),
            report: (&p.report).into(),
        }
    }
}

/// `vlink plan`: the paper's Fig. 6.
#[derive(Debug, Serialize)]
pub struct Comparison {
    /// The arm without the fault.
    pub healthy: PlanOut,
    /// The healthy plan on the faulty arm.
    pub unadapted: PlanOut,
    /// The plan for the locked arm.
    pub adapted: PlanOut,
    /// When the adapted plan fails: the nearest task found that validates, to plan and approve
    /// if the technician judges it fit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offer: Option<Offer>,
    /// The task as it was asked, in the shape `POST /api/plans` takes: every viewer reads what
    /// was planned from the plan itself.
    pub request: Request,
}

/// A plan request, as `POST /api/plans` takes it.
#[derive(Debug, Serialize)]
pub struct Request {
    /// "pick_and_place" or "point_to_point".
    pub task: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pick_m: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub place_m: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_m: Option<[f64; 3]>,
    /// The fraction of the joint limits' speeds, (0, 1].
    pub speed_scale: f64,
}

impl Request {
    pub fn new(task: &Task, speed_scale: f64) -> Self {
        match *task {
            Task::PickAndPlace { pick_m, place_m } => Self {
                task: "pick_and_place",
                pick_m: Some(pick_m.into()),
                place_m: Some(place_m.into()),
                target_m: None,
                speed_scale,
            },
            Task::PointToPoint { target_m } => Self {
                task: "point_to_point",
                pick_m: None,
                place_m: None,
                target_m: Some(target_m.into()),
                speed_scale,
            },
        }
    }
}

impl Comparison {
    /// From the engine's comparison of `task` and, when the adapted plan failed, the nearby
    /// task found.
    pub fn new(
        robot: &Robot,
        task: &Task,
        c: &PlanComparison,
        offer: Option<&NearbyTask>,
        speed_scale: f64,
    ) -> Self {
        Self {
            request: Request::new(task, speed_scale),
            healthy: PlanOut::new(robot, &c.healthy),
            unadapted: PlanOut::new(robot, &c.unadapted),
            adapted: PlanOut::new(robot, &c.adapted),
            offer: offer.map(|n| Offer::new(n, speed_scale)),
        }
    }
}

/// A task near the asked one that validates (its last point moved at the same height): a
/// request in the shape `POST /api/plans` takes (the pick unchanged, the place or the target
/// moved, the refused plan's speed scale), and how far and which way it moved.
#[derive(Debug, Serialize)]
pub struct Offer {
    #[serde(flatten)]
    pub request: Request,
    /// How far the point moved, mm.
    pub moved_mm: f64,
    /// "toward_base" or "away_from_base".
    pub direction: &'static str,
    /// In plain words.
    pub detail: String,
}

impl Offer {
    /// From the engine's nearby task.
    pub fn new(n: &NearbyTask, speed_scale: f64) -> Self {
        let p = n.point_m;
        let what = match n.task {
            Task::PickAndPlace { .. } => "place",
            Task::PointToPoint { .. } => "target",
        };
        let toward = if n.toward_base {
            "toward the arm's base"
        } else {
            "away from the arm's base"
        };
        Self {
            request: Request::new(&n.task, speed_scale),
            moved_mm: n.moved_m * 1e3,
            direction: if n.toward_base {
                "toward_base"
            } else {
                "away_from_base"
            },
            detail: format!(
                "the nearest {what} that validates is ({:.4}, {:.4}, {:.4}) m, {:.1} mm {toward} at the same height; plan it there only if the part and the cell allow it",
                p.x,
                p.y,
                p.z,
                n.moved_m * 1e3
            ),
        }
    }
}

/// A sweep cell.
#[derive(Debug, Serialize)]
pub struct CellOut {
    /// 1-based joint.
    pub joint: usize,
    /// Locked angle, deg.
    pub angle_deg: f64,
    /// The adapted pick-and-place passes validation.
    pub success: bool,
    /// The first reason it fails, or "ok".
    pub reason: String,
    /// The paper's Table II verdict for this cell, where it has one.
    pub paper_success: Option<bool>,
    /// mm (null when nothing was planned).
    pub task_position_error_mm: Option<f64>,
    /// deg (null when nothing was planned).
    pub max_axis_error_deg: Option<f64>,
    /// s.
    pub duration_secs: f64,
}

impl From<&SweepCell> for CellOut {
    fn from(c: &SweepCell) -> Self {
        let angle_deg = c.angle.to_degrees();
        let paper_success = vlink_engine::scenario::TABLE2_PAPER
            .iter()
            .find(|(j, _)| *j == c.joint)
            .and_then(|(_, row)| {
                vlink_engine::scenario::TABLE2_ANGLES_DEG
                    .iter()
                    .position(|a| (a - angle_deg).abs() < 1e-9)
                    .map(|k| row[k])
            });
        Self {
            joint: c.joint,
            angle_deg,
            success: c.success,
            reason: c.reason.clone(),
            paper_success,
            task_position_error_mm: finite_or_none(c.task_position_error_m * 1e3),
            max_axis_error_deg: finite_or_none(c.max_axis_error_rad.to_degrees()),
            duration_secs: c.duration_secs,
        }
    }
}

/// `vlink sweep`.
#[derive(Debug, Serialize)]
pub struct Sweep {
    /// One per joint and angle.
    pub cells: Vec<CellOut>,
}
