//! The nearby-task offer made when the adapted plan fails: the least horizontal move of the
//! task's last point after which the task validates ([`nearest_valid_task`]), and the planning
//! call the CLI and the server make, the comparison with that offer ([`compare_with_offer`]).

use super::comparison::{compare, PlanComparison};
use super::segments::{check_point, plan, Plan, PlanError};
use crate::ik::Locks;
use crate::plan_types::{PlanOptions, Task};
use crate::robot::{Joints, Robot};
use nalgebra::Vector3;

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
    use crate::plan::segments::tests::{paper_task, point_to};
    use crate::plan::segments::MAX_WAYPOINTS_PER_SEGMENT;
    use crate::plan_types::Segment;
    use crate::scenario;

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
}
