//! The comparison of the paper's Fig. 6 for one task and one fault ([`compare`]): the plan for
//! the healthy arm, the same commands run on the faulty arm by a controller that does not know
//! ([`Plan::run_on`]), and the plan adapted to the lock.

use super::segments::{plan, Plan, PlanError};
use crate::ik::Locks;
use crate::plan_types::{PlanOptions, Task, Waypoint};
use crate::robot::{Joints, Robot};
use crate::validate::validate;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::plan::segments::tests::paper_task;
    use crate::scenario;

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
}
