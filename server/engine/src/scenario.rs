//! The paper's experiment geometry and its Table II sweep.

use crate::ik::Locks;
use crate::plan::{plan, PlanOptions, Task};
use crate::robot::Robot;
use nalgebra::Vector3;

/// Point A of the paper's Fig. 5 (base frame, m).
pub const POINT_A: Vector3<f64> = Vector3::new(0.16, -0.25, 0.02);
/// Point B.
pub const POINT_B: Vector3<f64> = Vector3::new(-0.16, -0.25, 0.02);
/// Point C.
pub const POINT_C: Vector3<f64> = Vector3::new(-0.16, -0.50, 0.03);
/// The end of the point-to-point experiment of Figs. 7-8.
pub const P2P_END: Vector3<f64> = Vector3::new(0.20, -0.45, 0.02);
/// The start printed in the paper (it does not match Kinova's home; a target, not a pose).
pub const PRINTED_START: Vector3<f64> = Vector3::new(-0.32, -0.16, 0.51);
/// The angles of Table II, actuator degrees.
pub const TABLE2_ANGLES_DEG: [f64; 7] = [30.0, 50.0, 70.0, 90.0, 110.0, 130.0, 150.0];
/// Table II as printed, joints 3, 4, 5 by angle (true = SUCCESS).
pub const TABLE2_PAPER: [(usize, [bool; 7]); 3] = [
    (3, [false, true, true, false, false, false, false]),
    (4, [true, true, true, true, true, true, true]),
    (5, [true, true, true, true, false, false, false]),
];

/// One cell of the sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepCell {
    /// 1-based joint.
    pub joint: usize,
    /// Locked actuator angle, rad.
    pub angle: f64,
    /// Whether the adapted pick-and-place passes validation.
    pub success: bool,
    /// The first reason it fails, or "ok".
    pub reason: String,
    /// The adapted plan's largest grip/release position error, m (NaN when not planned).
    pub task_position_error_m: f64,
    /// The adapted plan's largest approach-axis error during grasps, rad.
    pub max_axis_error_rad: f64,
    /// The plan's duration, s.
    pub duration_secs: f64,
}

/// The Table II sweep: for each joint and angle, the arm starts at home with that joint stuck at
/// that angle and plans the pick at A and place at C. Angles outside a joint's limits fail with
/// that reason without planning.
pub fn sweep(
    robot: &Robot,
    joints: &[usize],
    angles: &[f64],
    opts: &PlanOptions,
) -> Vec<SweepCell> {
    let task = Task::PickAndPlace {
        pick_m: POINT_A,
        place_m: POINT_C,
    };
    let mut cells = Vec::new();
    for &joint in joints {
        for &angle in angles {
            let failed = |reason: String| SweepCell {
                joint,
                angle,
                success: false,
                reason,
                task_position_error_m: f64::NAN,
                max_axis_error_rad: f64::NAN,
                duration_secs: 0.0,
            };
            let planned = Locks::one(robot, joint, angle)
                .map_err(|e| e.to_string())
                .and_then(|locks| {
                    plan(robot, &robot.home, &task, &locks, opts).map_err(|e| e.to_string())
                });
            let cell = match planned {
                Err(reason) => failed(reason),
                Ok(p) => SweepCell {
                    joint,
                    angle,
                    success: p.report.ok,
                    reason: p
                        .report
                        .reasons
                        .first()
                        .cloned()
                        .unwrap_or_else(|| "ok".into()),
                    task_position_error_m: p.report.task_position_error_m,
                    max_axis_error_rad: p.report.max_axis_error_rad,
                    duration_secs: p.report.duration_secs,
                },
            };
            cells.push(cell);
        }
    }
    cells
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;

    #[test]
    fn sweep_cells_are_consistent_with_planning() {
        let robot = arms::jaco2();
        let angles: Vec<f64> = [30.0, 50.0].map(f64::to_radians).to_vec();
        let cells = sweep(&robot, &[2, 3, 6], &angles, &PlanOptions::default());
        assert_eq!(cells.len(), 6);
        // Joint 2's limits start at 47 deg: 30 deg is refused with that reason.
        assert!(
            !cells[0].success && cells[0].reason.contains("outside its limits"),
            "{:?}",
            cells[0]
        );
        // Joint 3 at 50 deg: the place point leaves the reach (see plan.rs).
        assert!(
            !cells[3].success && cells[3].reason.contains("place point"),
            "{:?}",
            cells[3]
        );
        // Joint 6 only turns the tool about its axis: the task survives it.
        for c in &cells[4..] {
            assert!(c.success, "{c:?}");
            assert!(c.task_position_error_m < 1e-3);
        }
    }
}
