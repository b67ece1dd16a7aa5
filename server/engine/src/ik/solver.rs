//! The entry point both solvers share: [`solve`] checks the request, runs the full-pose or the
//! task-priority solver from the seed and then from varied seeds within the attempt and time
//! budget, keeps the best, and explains in words why a goal is out of reach; [`evaluate`]
//! measures how well joints meet a goal.

use super::goal::{check_seed, Goal, IkError, IkOptions, IkSolution, Met, Require, Unreachable};
use super::lm::levenberg_marquardt;
use super::locks::Locks;
use super::task_priority::task_priority;
use crate::pose::{approach_axis, axis_angle_between};
use crate::rng::SplitMix64;
use crate::robot::{nearest_turn, Joints, Robot, RobotError, N_JOINTS};
use nalgebra::{Isometry3, Vector3};
use std::f64::consts::PI;
use std::time::Instant;

/// Measures how well `q` meets `goal`.
pub fn evaluate(robot: &Robot, goal: &Goal, q: &Joints, opts: &IkOptions) -> IkSolution {
    let t = robot.fk(q);
    measure(&t, goal, q, opts)
}

fn measure(t: &Isometry3<f64>, goal: &Goal, q: &Joints, opts: &IkOptions) -> IkSolution {
    let dp = goal.position - t.translation.vector;
    let position_ok = dp.amax() < opts.tolerance_m;
    let (axis_error_rad, orientation_error_rad, axis_ok, orientation_ok) = match goal.rotation {
        None => (None, None, true, true),
        Some(r) => {
            let axis = axis_angle_between(&approach_axis(t), &(r * Vector3::z()));
            let rv = (r * t.rotation.inverse()).scaled_axis();
            (
                Some(axis),
                Some(rv.norm()),
                axis < opts.tolerance_rad.max(goal.axis_tolerance_rad),
                rv.amax() < opts.tolerance_rad,
            )
        }
    };
    IkSolution {
        q: *q,
        position_error_m: dp.norm(),
        axis_error_rad,
        orientation_error_rad,
        met: Met {
            position: position_ok,
            axis: axis_ok,
            orientation: orientation_ok,
        },
        attempts: 0,
        iterations: 0,
    }
}

fn required_met(s: &IkSolution, require: Require) -> bool {
    s.met.position
        && (require < Require::Axis || s.met.axis)
        && (require < Require::Full || s.met.orientation)
}

/// Solves `goal` with `locks`, starting from `seed` (locked joints are taken from `locks`).
pub fn solve(
    robot: &Robot,
    goal: &Goal,
    locks: &Locks,
    seed: &Joints,
    opts: &IkOptions,
) -> Result<Result<IkSolution, Unreachable>, IkError> {
    validate(goal, locks, seed)?;
    let start = Instant::now();
    let mut rng = SplitMix64::new(opts.rng_seed);
    let seed = locks.apply(*seed);
    let mut best: Option<IkSolution> = None;
    let mut iterations = 0;
    let mut attempts = 0;
    while attempts < opts.max_attempts.max(1) {
        let q0 = if attempts == 0 {
            seed
        } else {
            random_restart(robot, locks, &seed, &mut rng)
        };
        attempts += 1;
        let (q, its) = if goal.require == Require::Full {
            levenberg_marquardt(robot, goal, locks, q0, opts)
        } else {
            task_priority(robot, goal, locks, q0, opts)
        };
        iterations += its;
        let q = unwind(robot, locks, q, &seed);
        let mut s = evaluate(robot, goal, &q, opts);
        s.attempts = attempts;
        s.iterations = iterations;
        if required_met(&s, goal.require) {
            return Ok(Ok(s));
        }
        if best.is_none_or(|b| s.badness(goal.require) < b.badness(goal.require)) {
            best = Some(s);
        }
        if start.elapsed() >= opts.time_budget {
            break;
        }
    }
    let mut best = best.unwrap_or_else(|| evaluate(robot, goal, &seed, opts));
    best.attempts = attempts;
    best.iterations = iterations;
    Ok(Err(Unreachable {
        reason: explain(robot, goal, locks, &best),
        best: Box::new(best),
    }))
}

fn validate(goal: &Goal, locks: &Locks, seed: &Joints) -> Result<(), IkError> {
    let finite = goal.position.iter().all(|v| v.is_finite())
        && goal
            .rotation
            .is_none_or(|r| r.coords.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(RobotError::NotFinite {
            what: "the IK target".into(),
        }
        .into());
    }
    if goal.require > Require::Position && goal.rotation.is_none() {
        return Err(IkError::MissingOrientation);
    }
    if locks.count() == N_JOINTS {
        return Err(IkError::NothingFree);
    }
    check_seed(seed, locks)
}

fn random_restart(robot: &Robot, locks: &Locks, seed: &Joints, rng: &mut SplitMix64) -> Joints {
    std::array::from_fn(|i| {
        if let Some(a) = locks.0[i] {
            return a;
        }
        match robot.joints[i].limits {
            Some((lo, hi)) => rng.range(lo, hi),
            None => seed[i] + rng.range(-PI, PI),
        }
    })
}

/// Continuous joints onto the turn nearest the seed; locked joints exactly at their angle.
fn unwind(robot: &Robot, locks: &Locks, mut q: Joints, seed: &Joints) -> Joints {
    for i in 0..N_JOINTS {
        if robot.joints[i].is_continuous() && !locks.is_locked(i) {
            q[i] = nearest_turn(q[i], seed[i]);
        }
    }
    locks.apply(q)
}

fn explain(robot: &Robot, goal: &Goal, locks: &Locks, best: &IkSolution) -> String {
    let context = if locks.count() > 0 {
        format!("with {}, ", locks.describe())
    } else {
        String::new()
    };
    let at_limits: Vec<String> = (0..N_JOINTS)
        .filter(|&i| !locks.is_locked(i))
        .filter_map(|i| {
            let (lo, hi) = robot.joints[i].limits?;
            let qi = best.q[i];
            ((qi - lo).abs() < 1e-6 || (qi - hi).abs() < 1e-6).then(|| format!("joint {}", i + 1))
        })
        .collect();
    let limits = if at_limits.is_empty() {
        String::new()
    } else {
        let verb = if at_limits.len() == 1 {
            "at its limit"
        } else {
            "at their limits"
        };
        format!(" ({} {verb})", at_limits.join(" and "))
    };
    let axis_missed = goal.require >= Require::Axis && !best.met.axis;
    // A position within a tenth of a millimetre that the solver did not polish further is not
    // the story when the axis is far off: tell the axis.
    let only_unpolished = axis_missed && best.position_error_m < 1e-4;
    if !best.met.position && !only_unpolished {
        let d = (goal.position - robot.shoulder_in_base().coords).norm();
        let reach = robot.reach_bound_m();
        if d > reach {
            let distance = if d < 1e6 {
                format!("{:.0} mm", d * 1e3)
            } else {
                format!("{d:.1e} m")
            };
            return format!(
                "the target is {distance} from the shoulder, beyond the arm's reach of {:.0} mm",
                reach * 1e3
            );
        }
        return format!(
            "{context}the tool gets no closer than {:.2} mm to the target position{limits}",
            best.position_error_m * 1e3
        );
    }
    let axis = best.axis_error_rad.unwrap_or(0.0).to_degrees();
    if axis_missed {
        return format!(
            "{context}the position is reachable but the approach axis is not: best {axis:.2} deg off{limits}"
        );
    }
    format!(
        "{context}position and approach axis are reachable but the full orientation is not: best {:.2} deg off{limits}",
        best.orientation_error_rad.unwrap_or(0.0).to_degrees()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::ik::step::zero_locked_columns;
    use crate::pose::pose_error;
    use nalgebra::SMatrix;
    use proptest::prelude::*;
    use std::time::Duration;

    fn sample(robot: &Robot, rng: &mut SplitMix64) -> Joints {
        std::array::from_fn(|i| match robot.joints[i].limits {
            Some((lo, hi)) => rng.range(lo, hi),
            None => rng.range(-PI, PI),
        })
    }

    fn check_pose(robot: &Robot, q: &Joints, target: &Isometry3<f64>) {
        let e = pose_error(&robot.fk(q), &target.translation.vector, &target.rotation);
        assert!(e.iter().all(|c| c.abs() < 1e-5), "{e:?}");
        robot.check_joints(q).expect("within limits");
    }

    #[test]
    fn healthy_round_trips_from_mid_limits() {
        for robot in [arms::jaco2(), arms::ur5e()] {
            let mut rng = SplitMix64::new(11);
            let mut solved = 0;
            let n = 300;
            for _ in 0..n {
                let q = sample(&robot, &mut rng);
                let target = robot.fk(&q);
                let seed = robot.mid_limits();
                let opts = IkOptions {
                    time_budget: Duration::from_secs(1),
                    ..Default::default()
                };
                if let Ok(Ok(s)) = solve(&robot, &Goal::pose(&target), &Locks::none(), &seed, &opts)
                {
                    check_pose(&robot, &s.q, &target);
                    solved += 1;
                }
            }
            assert!(solved >= n - 1, "{}: {solved}/{n}", robot.name);
        }
    }

    #[test]
    fn locked_joint_round_trips_keep_the_lock() {
        let robot = arms::jaco2();
        let mut rng = SplitMix64::new(5);
        for joint in 1..=6 {
            let mut solved = 0;
            let n = 60;
            for _ in 0..n {
                let q = sample(&robot, &mut rng);
                let target = robot.fk(&q);
                let locks = Locks::one(&robot, joint, q[joint - 1]).expect("valid lock");
                let opts = IkOptions {
                    time_budget: Duration::from_secs(1),
                    ..Default::default()
                };
                let r = solve(
                    &robot,
                    &Goal::pose(&target),
                    &locks,
                    &robot.mid_limits(),
                    &opts,
                )
                .expect("valid request");
                if let Ok(s) = r {
                    check_pose(&robot, &s.q, &target);
                    assert_eq!(s.q[joint - 1], q[joint - 1], "the locked joint never moves");
                    solved += 1;
                }
            }
            assert!(solved >= n - 2, "joint {joint}: {solved}/{n}");
        }
    }

    #[test]
    fn two_locked_joints_and_another_arm() {
        // Two locks (the paper's future work): position goals from configurations that hold
        // both joints, on the Jaco2 and on the UR5e.
        for robot in [arms::jaco2(), arms::ur5e()] {
            let mut rng = SplitMix64::new(21);
            let mut solved = 0;
            let mut total = 0;
            let n = 100;
            for _ in 0..n {
                let q = sample(&robot, &mut rng);
                let locks = Locks::one(&robot, 3, q[2])
                    .and_then(|l| l.with(&robot, 5, q[4]))
                    .expect("locks");
                let goal = Goal::position(robot.fk(&q).translation.vector);
                let opts = IkOptions {
                    time_budget: Duration::from_secs(1),
                    ..Default::default()
                };
                // A target where the four free joints are singular for the position (joint 3
                // straight, say) sits on the workspace's boundary; damped steps approach it only
                // slowly, so those are left out of the count.
                let (_, mut jac) = robot.jacobian(&q);
                zero_locked_columns(&mut jac, &locks);
                let jp: SMatrix<f64, 3, 6> = jac.fixed_rows::<3>(0).into_owned();
                let smallest = nalgebra::linalg::SymmetricEigen::new(jp * jp.transpose())
                    .eigenvalues
                    .min();
                if smallest.max(0.0).sqrt() < 0.02 {
                    continue;
                }
                total += 1;
                let r = solve(&robot, &goal, &locks, &robot.mid_limits(), &opts).expect("valid");
                if let Ok(s) = r {
                    assert!(s.position_error_m < 2e-6, "{}", s.position_error_m);
                    assert_eq!((s.q[2], s.q[4]), (q[2], q[4]));
                    robot.check_joints(&s.q).expect("within limits");
                    solved += 1;
                }
            }
            assert!(
                total > 60 && solved == total,
                "{}: {solved}/{total}",
                robot.name
            );
            // And full poses with one lock on this arm too.
            let mut solved = 0;
            for _ in 0..n {
                let q = sample(&robot, &mut rng);
                let target = robot.fk(&q);
                let locks = Locks::one(&robot, 2, q[1]).expect("lock");
                let opts = IkOptions {
                    time_budget: Duration::from_secs(1),
                    ..Default::default()
                };
                if let Ok(s) = solve(
                    &robot,
                    &Goal::pose(&target),
                    &locks,
                    &robot.mid_limits(),
                    &opts,
                )
                .expect("valid")
                {
                    check_pose(&robot, &s.q, &target);
                    solved += 1;
                }
            }
            assert!(solved >= n - 2, "{} locked 2: {solved}/{n}", robot.name);
        }
    }

    #[test]
    fn locked_axis_goal_meets_position_and_axis() {
        // Joint 3 locked at 50 deg (the paper's Fig. 6): reach above point A pointing down.
        let robot = arms::jaco2();
        let locks = Locks::one(&robot, 3, 50f64.to_radians()).expect("lock");
        // Exactly vertical is out of reach there (the best over 50 restarts is about 2.4 deg off);
        // within a 5 deg grasp tolerance it is met.
        let mut goal = Goal {
            position: Vector3::new(0.16, -0.25, 0.12),
            rotation: Some(crate::pose::top_down(&Vector3::x())),
            require: Require::Axis,
            axis_tolerance_rad: 0.0,
        };
        let exact = solve(
            &robot,
            &goal,
            &locks,
            &locks.apply(robot.home),
            &IkOptions::default(),
        )
        .expect("valid")
        .expect_err("exactly vertical is out of reach");
        assert!(exact.reason.contains("approach axis"), "{}", exact.reason);
        let best_deg = exact.best.axis_error_rad.expect("oriented").to_degrees();
        assert!((1.0..4.0).contains(&best_deg), "{best_deg}");
        goal.axis_tolerance_rad = 5f64.to_radians();
        let s = solve(
            &robot,
            &goal,
            &locks,
            &locks.apply(robot.home),
            &IkOptions::default(),
        )
        .expect("valid")
        .expect("reachable within 5 deg");
        assert!(s.position_error_m < 1e-5);
        let tilt_deg = s.axis_error_rad.expect("oriented").to_degrees();
        // A local minimum near home: within the tolerance and no better than the global best.
        assert!(
            tilt_deg < 5.0 && tilt_deg > best_deg - 0.01,
            "{tilt_deg} vs best {best_deg}"
        );
        assert!((s.q[2] - 50f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn far_targets_are_unreachable_with_a_reason() {
        let robot = arms::jaco2();
        let goal = Goal::position(Vector3::new(2.0, 0.0, 0.5));
        let opts = IkOptions {
            max_attempts: 5,
            ..Default::default()
        };
        let err = solve(&robot, &goal, &Locks::none(), &robot.home, &opts)
            .expect("valid")
            .expect_err("unreachable");
        assert!(
            err.reason.contains("beyond the arm's reach"),
            "{}",
            err.reason
        );
        assert!(err.best.position_error_m > 1.0);
    }

    #[test]
    fn bad_requests_are_errors() {
        let robot = arms::jaco2();
        let nan = Goal::position(Vector3::new(f64::NAN, 0.0, 0.0));
        assert!(solve(
            &robot,
            &nan,
            &Locks::none(),
            &robot.home,
            &IkOptions::default()
        )
        .is_err());
        let missing = Goal {
            require: Require::Axis,
            ..Goal::position(Vector3::zeros())
        };
        assert_eq!(
            solve(
                &robot,
                &missing,
                &Locks::none(),
                &robot.home,
                &IkOptions::default()
            ),
            Err(IkError::MissingOrientation)
        );
        assert!(Locks::one(&robot, 7, 0.0).is_err());
        assert!(Locks::one(&robot, 2, 10f64.to_radians()).is_err());
    }

    proptest! {
        // A fixed seed: the same cases on every machine; no regression files in the tree.
        #![proptest_config(ProptestConfig {
            cases: 64,
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x1C),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]
        #[test]
        fn solution_from_a_nearby_seed_stays_close(u in proptest::array::uniform6(0.1f64..0.9), d in proptest::array::uniform6(-0.02f64..0.02)) {
            let robot = arms::jaco2();
            let q: Joints = std::array::from_fn(|i| match robot.joints[i].limits {
                Some((lo, hi)) => lo + u[i] * (hi - lo),
                None => -PI + u[i] * 2.0 * PI,
            });
            // Away from singularities, where "nearby" means something.
            let (_, jac) = robot.jacobian(&q);
            prop_assume!(jac.svd(false, false).singular_values.min() > 0.02);
            let target = robot.fk(&q);
            let seed: Joints = std::array::from_fn(|i| q[i] + d[i]);
            let s = solve(&robot, &Goal::pose(&target), &Locks::none(), &seed, &IkOptions::default())
                .expect("valid").expect("reachable from nearby");
            let far = (0..6).map(|i| (s.q[i] - q[i]).abs()).fold(0.0, f64::max);
            prop_assert!(far < 0.1, "solution moved {far} rad from the truth");
        }
    }
}
