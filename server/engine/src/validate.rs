//! The validation report every plan carries: limits, dynamics, table clearance, how well the
//! tool follows its path and holds its approach axis, the roll/pitch/yaw drift (the paper's
//! Fig. 9), the duration, and pass/fail with reasons an operator can read.

use crate::plan_types::{PlanOptions, Segment, Waypoint};
use crate::pose::{approach_axis, axis_angle_between, rpy_deviation};
use crate::robot::{Robot, N_JOINTS};
use crate::trajectory::joint_kinematics;
use nalgebra::Vector3;

/// What a plan was checked for and what was found. Radians and metres inside; the wire types
/// convert.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ValidationReport {
    /// True when every check passed.
    pub ok: bool,
    /// Why not, one sentence each (empty when ok).
    pub reasons: Vec<String>,
    /// Every limited joint stays within its position limits.
    pub within_joint_limits: bool,
    /// Peak commanded |velocity| / (limit * speed scale) over all joints.
    pub max_velocity_ratio: f64,
    /// Peak commanded |acceleration| / (limit * speed scale).
    pub max_acceleration_ratio: f64,
    /// Peak tool speed, m/s.
    pub max_tool_speed_m_s: f64,
    /// Smallest height above the table of the tool point or of a body sphere around joints 3-6,
    /// m (negative: below it).
    pub min_clearance_m: f64,
    /// Which part had the smallest clearance ("tool", "joint 4", ...).
    pub min_clearance_part: String,
    /// Largest distance between where the tool is and where the path wanted it, m.
    pub max_position_error_m: f64,
    /// Largest tool position error at the task's key points (grip, release, end), m.
    pub task_position_error_m: f64,
    /// Largest approach-axis error where the path requires the axis, rad.
    pub max_axis_error_rad: f64,
    /// Largest roll, pitch, yaw deviations from the intended orientation, rad.
    pub max_rpy_deviation_rad: [f64; 3],
    /// Largest single-waypoint joint step, rad (a branch flip shows here).
    pub max_joint_step_rad: f64,
    /// Total duration, s.
    pub duration_secs: f64,
    /// What the planner did that an operator should know but that does not fail the plan.
    pub notes: Vec<String>,
}

/// Checks a timed plan. Dynamics use the commanded joints; geometry uses what the arm does
/// (`q_actual`, where a stuck joint stays put).
pub fn validate(robot: &Robot, wps: &[Waypoint], opts: &PlanOptions) -> ValidationReport {
    let mut r = ValidationReport {
        within_joint_limits: true,
        min_clearance_m: f64::INFINITY,
        ..Default::default()
    };
    if wps.is_empty() {
        r.reasons.push("the plan has no waypoints".into());
        return r;
    }
    let mut first_limit: Option<String> = None;
    let mut worst_axis: Option<(f64, &'static str)> = None;
    let mut worst_position: Option<(f64, &'static str)> = None;
    let last = wps.len() - 1;
    for (index, w) in wps.iter().enumerate() {
        for (i, j) in robot.joints.iter().enumerate() {
            if !j.within_limits(w.q[i], 1e-9) || !j.within_limits(w.q_actual[i], 1e-9) {
                r.within_joint_limits = false;
                first_limit.get_or_insert_with(|| {
                    format!("joint {} leaves its limits at t = {:.2} s", i + 1, w.t_secs)
                });
            }
        }
        let frames = robot.frames(&w.q_actual);
        let tool = frames.tool;
        let p = tool.translation.vector;
        let clearance = p.z - opts.table_z_m;
        if clearance < r.min_clearance_m {
            r.min_clearance_m = clearance;
            r.min_clearance_part = "tool".into();
        }
        for i in 2..N_JOINTS {
            let c = frames.joints[i].translation.vector.z - robot.body_radius_m - opts.table_z_m;
            if c < r.min_clearance_m {
                r.min_clearance_m = c;
                r.min_clearance_part = format!("joint {}", i + 1);
            }
        }
        let e = (p - w.target_position_m).norm();
        if e > r.max_position_error_m {
            r.max_position_error_m = e;
            worst_position = Some((e, w.segment.label()));
        }
        if w.segment.is_task_point() || (index == last && w.segment == Segment::Move) {
            r.task_position_error_m = r.task_position_error_m.max(e);
        }
        let axis = axis_angle_between(&approach_axis(&tool), &(w.target_rotation * Vector3::z()));
        if w.axis_required && axis > r.max_axis_error_rad {
            r.max_axis_error_rad = axis;
            worst_axis = Some((axis, w.segment.label()));
        }
        let d = rpy_deviation(&tool.rotation, &w.target_rotation);
        for (m, dk) in r.max_rpy_deviation_rad.iter_mut().zip(d) {
            *m = m.max(dk.abs());
        }
    }
    // Dynamics, move by move: a move is the run of waypoints of one segment plus the waypoint
    // before it, and starts and ends at rest.
    let mut k = 1;
    while k < wps.len() {
        let segment = wps[k].segment;
        let (s, mut e) = (k - 1, k);
        while e + 1 < wps.len() && wps[e + 1].segment == segment {
            e += 1;
        }
        let run = &wps[s..=e];
        let qs: Vec<_> = run.iter().map(|w| w.q).collect();
        let dts: Vec<f64> = run.windows(2).map(|p| p[1].t_secs - p[0].t_secs).collect();
        if dts.iter().all(|&d| d > 0.0) {
            let (vel, acc) = joint_kinematics(&qs, &dts);
            for v in &vel {
                for (vi, j) in v.iter().zip(&robot.joints) {
                    let lim = j.max_velocity * opts.speed_scale;
                    r.max_velocity_ratio = r.max_velocity_ratio.max(vi.abs() / lim);
                }
            }
            for a in &acc {
                for (ai, j) in a.iter().zip(&robot.joints) {
                    let lim = j.max_acceleration * opts.speed_scale;
                    r.max_acceleration_ratio = r.max_acceleration_ratio.max(ai.abs() / lim);
                }
            }
            for (pair, dt) in run.windows(2).zip(&dts) {
                let a = robot.fk(&pair[0].q_actual).translation.vector;
                let b = robot.fk(&pair[1].q_actual).translation.vector;
                r.max_tool_speed_m_s = r.max_tool_speed_m_s.max((b - a).norm() / dt);
            }
        } else {
            r.reasons.push(format!(
                "time does not advance while the arm {}",
                segment.label()
            ));
        }
        for pair in run.windows(2) {
            for i in 0..N_JOINTS {
                r.max_joint_step_rad = r
                    .max_joint_step_rad
                    .max((pair[1].q[i] - pair[0].q[i]).abs());
            }
        }
        k = e + 1;
    }
    r.duration_secs = wps.last().map_or(0.0, |w| w.t_secs) - wps[0].t_secs;

    if let Some(m) = first_limit {
        r.reasons.push(m);
    }
    if r.max_velocity_ratio > 1.0 + 1e-6 {
        r.reasons.push(format!(
            "a joint moves at {:.0} % of its velocity limit at speed scale {:.0} %",
            r.max_velocity_ratio * 100.0,
            opts.speed_scale * 100.0
        ));
    }
    if r.max_acceleration_ratio > 1.0 + 1e-6 {
        r.reasons.push(format!(
            "a joint accelerates at {:.0} % of its limit",
            r.max_acceleration_ratio * 100.0
        ));
    }
    if r.max_tool_speed_m_s > opts.max_tool_speed_m_s * (1.0 + 1e-6) {
        r.reasons.push(format!(
            "the tool moves at {:.0} mm/s, above the {:.0} mm/s cap",
            r.max_tool_speed_m_s * 1e3,
            opts.max_tool_speed_m_s * 1e3
        ));
    }
    if r.min_clearance_m < opts.table_margin_m {
        r.reasons.push(format!(
            "the {} comes within {:.1} mm of the table (margin {:.0} mm)",
            r.min_clearance_part,
            r.min_clearance_m * 1e3,
            opts.table_margin_m * 1e3
        ));
    }
    if r.task_position_error_m > opts.position_tolerance_m {
        let what = if wps[last].segment == Segment::Move {
            "its target"
        } else {
            "its grip or release point"
        };
        r.reasons.push(format!(
            "the tool misses {what} by {:.1} mm (tolerance {:.1} mm)",
            r.task_position_error_m * 1e3,
            opts.position_tolerance_m * 1e3
        ));
    } else if let Some((e, seg)) = worst_position.filter(|w| w.0 > opts.position_tolerance_m) {
        r.reasons.push(format!(
            "the tool strays {:.1} mm from its path while it {seg} (tolerance {:.1} mm)",
            e * 1e3,
            opts.position_tolerance_m * 1e3
        ));
    }
    if let Some((a, seg)) = worst_axis.filter(|w| w.0 > opts.axis_tolerance_rad) {
        r.reasons.push(format!(
            "the approach axis is {:.1} deg off vertical while it {seg} (tolerance {:.1} deg)",
            a.to_degrees(),
            opts.axis_tolerance_rad.to_degrees()
        ));
    }
    if r.max_joint_step_rad > opts.max_joint_step_rad {
        r.reasons.push(format!(
            "a joint jumps {:.1} deg between waypoints 5 mm apart: a branch flip",
            r.max_joint_step_rad.to_degrees()
        ));
    }
    r.ok = r.reasons.is_empty();
    r
}
