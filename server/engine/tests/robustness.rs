//! Arbitrary numbers into the engine's entry points (issue 9): NaN, infinities, 1e308,
//! subnormals, zeros and values in the workspace, for targets, seeds, starts, locks and options.
//! Every call must return (no panic, no abort) within a generous hang guard, and what it returns
//! must be consistent with what was asked.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector2, Vector3};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::time::{Duration, Instant};
use vlink_engine::arms;
use vlink_engine::camera::Intrinsics;
use vlink_engine::handeye::{HandEye, Uncertainty};
use vlink_engine::ik::{self, Goal, IkError, IkOptions, Locks, Require};
use vlink_engine::paper_ik;
use vlink_engine::plan::{
    self, PlanError, PlanOptions, Segment, Task, MAX_WAYPOINTS_PER_SEGMENT, MIN_SPEED_SCALE,
};
use vlink_engine::recover::{self, Cell, Frame, RecoverError, Unknown};
use vlink_engine::robot::{wrap_pi, Joints, Robot, N_JOINTS};

/// A hang guard, not a timing goal: the slowest call here takes well under a second.
const HANG_GUARD: Duration = Duration::from_secs(5);

fn config(cases: u32, seed: u64) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Any f64 that can hurt, and ordinary ones: mostly in the workspace (+-1), the rest special.
fn wild() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -1.0f64..1.0,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e308),
        1 => Just(-1e308),
        1 => Just(f64::MIN_POSITIVE / 4.0), // subnormal
        1 => Just(-5e-324),
        1 => Just(0.0),
        1 => Just(-0.0),
        1 => Just(1e7),
        1 => any::<f64>(),
    ]
}

/// A point around the arms (most cases, so that planning runs), one with a wild coordinate, or
/// any three.
fn wild_point() -> impl Strategy<Value = Vector3<f64>> {
    let workspace =
        (-0.8f64..0.8, -0.8f64..0.8, -0.1f64..0.8).prop_map(|(x, y, z)| Vector3::new(x, y, z));
    prop_oneof![
        4 => workspace.clone(),
        2 => (workspace, 0usize..3, wild()).prop_map(|(mut p, i, v)| {
            p[i] = v;
            p
        }),
        1 => [wild(), wild(), wild()].prop_map(Vector3::from),
    ]
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Home, home with one joint moved a little or replaced by a wild value, or anything at all.
fn wild_joints(home: Joints) -> impl Strategy<Value = Joints> {
    prop_oneof![
        3 => Just(home),
        2 => (0usize..N_JOINTS, -0.5f64..0.5).prop_map(move |(i, v)| {
            let mut q = home;
            q[i] += v;
            q
        }),
        2 => (0usize..N_JOINTS, wild()).prop_map(move |(i, v)| {
            let mut q = home;
            q[i] = v;
            q
        }),
        1 => proptest::array::uniform6(wild()),
    ]
}

/// No lock; one joint locked within its limits; a joint number (0..8) and any angle, the
/// checked way (no lock when refused); or any angle raw through the public field.
fn wild_locks(robot: Robot) -> impl Strategy<Value = Locks> {
    let within = robot.clone();
    prop_oneof![
        3 => Just(Locks::none()),
        3 => (0usize..N_JOINTS, 0.0f64..1.0).prop_map(move |(i, u)| {
            let (lo, hi) = within.joints[i].limits.unwrap_or((-3.0, 3.0));
            Locks::one(&within, i + 1, lo + u * (hi - lo)).expect("within the limits")
        }),
        1 => (0usize..8, wild()).prop_map(move |(j, a)| {
            Locks::one(&robot, j, a).unwrap_or_else(|_| Locks::none())
        }),
        1 => (0usize..N_JOINTS, wild()).prop_map(|(j, a)| {
            let mut l = Locks::none();
            l.0[j] = Some(a);
            l
        }),
    ]
}

/// Options as a list, to replace one of them.
fn with_option(mut o: PlanOptions, i: usize, v: f64) -> PlanOptions {
    match i {
        0 => o.hover_m = v,
        1 => o.step_m = v,
        2 => o.speed_scale = v,
        3 => o.max_tool_speed_m_s = v,
        4 => o.position_tolerance_m = v,
        5 => o.axis_tolerance_rad = v,
        6 => o.table_z_m = v,
        7 => o.table_margin_m = v,
        8 => o.gripper_secs = v,
        _ => o.max_joint_step_rad = v,
    }
    o
}

/// The defaults, the defaults with one option replaced by a wild value (or by the edges of the
/// speed scale's and the step's ranges), or every option wild with probability one half.
fn wild_options() -> impl Strategy<Value = PlanOptions> {
    let d = PlanOptions::default();
    let field = |default: f64| prop_oneof![Just(default), wild()];
    let edge = prop_oneof![
        Just(MIN_SPEED_SCALE),
        Just(MIN_SPEED_SCALE * 0.999),
        Just(1.0),
        Just(plan::MIN_STEP_M),
        Just(plan::MAX_STEP_M),
        Just(1e-9),
    ];
    prop_oneof![
        3 => Just(d),
        2 => (0usize..10, prop_oneof![wild(), edge]).prop_map(move |(i, v)| with_option(d, i, v)),
        1 => (
            (field(d.hover_m), field(d.step_m), field(d.speed_scale), field(d.max_tool_speed_m_s)),
            (field(d.position_tolerance_m), field(d.axis_tolerance_rad), field(d.table_z_m)),
            (field(d.table_margin_m), field(d.gripper_secs), field(d.max_joint_step_rad)),
        )
            .prop_map(|((h, s, sc, v), (p, a, z), (m, g, j))| PlanOptions {
                hover_m: h,
                step_m: s,
                speed_scale: sc,
                max_tool_speed_m_s: v,
                position_tolerance_m: p,
                axis_tolerance_rad: a,
                table_z_m: z,
                table_margin_m: m,
                gripper_secs: g,
                max_joint_step_rad: j,
            }),
    ]
}

fn wild_task() -> impl Strategy<Value = Task> {
    prop_oneof![
        (wild_point(), wild_point())
            .prop_map(|(pick_m, place_m)| Task::PickAndPlace { pick_m, place_m }),
        wild_point().prop_map(|target_m| Task::PointToPoint { target_m }),
    ]
}

fn task_points(task: &Task) -> Vec<Vector3<f64>> {
    match *task {
        Task::PickAndPlace { pick_m, place_m } => vec![pick_m, place_m],
        Task::PointToPoint { target_m } => vec![target_m],
    }
}

/// Whether `plan` must refuse these options whatever else is asked.
fn options_out_of_range(o: &PlanOptions) -> bool {
    !(MIN_SPEED_SCALE..=1.0).contains(&o.speed_scale)
        || !(plan::MIN_STEP_M..=plan::MAX_STEP_M).contains(&o.step_m)
        || !finite(&[o.hover_m, o.max_tool_speed_m_s, o.position_tolerance_m])
        || !finite(&[o.axis_tolerance_rad, o.table_z_m, o.table_margin_m])
        || !finite(&[o.gripper_secs, o.max_joint_step_rad])
}

/// What every plan the planner returns keeps, whatever it was asked.
fn check_plan(p: &plan::Plan, task: &Task, opts: &PlanOptions) -> Result<(), TestCaseError> {
    prop_assert!(!p.waypoints.is_empty());
    prop_assert!(p.waypoints.len() <= 1 + 8 * MAX_WAYPOINTS_PER_SEGMENT);
    for w in &p.waypoints {
        prop_assert!(finite(&w.q) && finite(&w.q_actual), "{:?}", w.q);
    }
    for w in p.waypoints.windows(2) {
        prop_assert!(
            w[1].t_secs >= w[0].t_secs,
            "time runs back: {} then {}",
            w[0].t_secs,
            w[1].t_secs
        );
    }
    if p.report.ok {
        prop_assert!(p.report.reasons.is_empty());
        if let Task::PointToPoint { target_m } = *task {
            let last = p.waypoints.last().expect("waypoints");
            prop_assert_eq!(last.segment, Segment::Move);
            prop_assert!((last.target_position_m - target_m).norm() <= opts.position_tolerance_m);
        }
    } else {
        prop_assert!(!p.report.reasons.is_empty());
    }
    Ok(())
}

/// What an error or a result must be for the request asked.
fn check_request(
    result: &Result<(), PlanError>,
    start: &Joints,
    task: &Task,
    locks: &Locks,
    opts: &PlanOptions,
) -> Result<(), TestCaseError> {
    let bad_points = task_points(task).iter().any(|p| !finite(p.as_slice()));
    let bad_start = !finite(&locks.apply(*start));
    if bad_points || bad_start || options_out_of_range(opts) {
        prop_assert!(
            result.is_err(),
            "accepted: {start:?} {task:?} {locks:?} {opts:?}"
        );
    }
    if let Err(PlanError::TooManyWaypoints {
        needed,
        limit,
        length_m,
        ..
    }) = result
    {
        // More than the limit, or not a number; and so is the move's length.
        prop_assert!(
            *needed > *limit as f64 || needed.is_nan(),
            "{needed} <= {limit}"
        );
        let shortest_refused_m = opts.step_m * *limit as f64 * (1.0 - 1e-9);
        prop_assert!(
            *length_m >= shortest_refused_m || length_m.is_nan(),
            "refused a move of {length_m} m"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(config(96, 0x9A))]

    #[test]
    fn plan_returns_for_any_numbers(
        start in wild_joints(arms::jaco2().home),
        task in wild_task(),
        locks in wild_locks(arms::jaco2()),
        opts in wild_options(),
    ) {
        let robot = arms::jaco2();
        let t = Instant::now();
        let r = plan::plan(&robot, &start, &task, &locks, &opts);
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?} for {task:?} {opts:?}", t.elapsed());
        if let Ok(p) = &r {
            check_plan(p, &task, &opts)?;
        }
        check_request(&r.map(|_| ()), &start, &task, &locks, &opts)?;
    }
}

proptest! {
    #![proptest_config(config(32, 0x9B))]

    #[test]
    fn compare_returns_for_any_numbers(
        start in wild_joints(arms::jaco2().home),
        task in wild_task(),
        fault in wild_locks(arms::jaco2()),
        opts in wild_options(),
    ) {
        let robot = arms::jaco2();
        let t = Instant::now();
        let r = plan::compare(&robot, &start, &task, &fault, &opts);
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?} for {task:?} {opts:?}", t.elapsed());
        if let Ok(c) = &r {
            check_plan(&c.healthy, &task, &opts)?;
            check_plan(&c.adapted, &task, &opts)?;
            prop_assert_eq!(c.unadapted.waypoints.len(), c.healthy.waypoints.len());
        }
        check_request(&r.map(|_| ()), &start, &task, &fault, &opts)?;
    }
}

proptest! {
    #![proptest_config(config(24, 0x9C))]

    #[test]
    fn compare_with_offer_returns_for_any_numbers(
        start in wild_joints(arms::jaco2().home),
        task in wild_task(),
        fault in wild_locks(arms::jaco2()),
        opts in wild_options(),
    ) {
        let robot = arms::jaco2();
        let t = Instant::now();
        let r = plan::compare_with_offer(&robot, &start, &task, &fault, &opts);
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?} for {task:?} {opts:?}", t.elapsed());
        if let Ok((c, offer)) = &r {
            check_plan(&c.adapted, &task, &opts)?;
            if let Some(o) = offer {
                prop_assert!(!c.adapted.report.ok, "an offer for a plan that passed");
                prop_assert!(o.plan.report.ok);
                prop_assert!(o.moved_m <= plan::OFFER_MAX_MOVE_M + 0.01, "{}", o.moved_m);
            }
        }
        check_request(&r.map(|_| ()), &start, &task, &fault, &opts)?;
    }
}

proptest! {
    #![proptest_config(config(16, 0x9E))]

    #[test]
    fn the_offer_search_returns_for_any_numbers(
        start in wild_joints(arms::jaco2().home),
        task in wild_task(),
        locks in wild_locks(arms::jaco2()),
        opts in wild_options(),
        max_move_m in prop_oneof![2 => 0.0f64..0.06, 1 => Just(plan::OFFER_SEARCH_LIMIT_M), 2 => wild()],
    ) {
        let robot = arms::jaco2();
        let t = Instant::now();
        let r = plan::nearest_valid_task(&robot, &start, &task, &locks, &opts, max_move_m);
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?} for {task:?} {opts:?}", t.elapsed());
        if !(max_move_m > 0.0 && max_move_m <= plan::OFFER_SEARCH_LIMIT_M) {
            prop_assert!(r.is_err(), "searched {max_move_m} m");
        }
        if let Ok(Some(o)) = &r {
            prop_assert!(o.plan.report.ok);
            let margin = f64::from(plan::OFFER_MARGIN_MM + 1) * 1e-3;
            prop_assert!(o.moved_m <= max_move_m + margin, "{} > {max_move_m}", o.moved_m);
        }
        check_request(&r.map(|_| ()), &start, &task, &locks, &opts)?;
    }
}

/// Mostly finite angles (any size), sometimes wild ones.
fn wild_rotation() -> impl Strategy<Value = UnitQuaternion<f64>> {
    let angle = prop_oneof![4 => -4.0f64..4.0, 1 => wild()];
    (angle.clone(), angle.clone(), angle)
        .prop_map(|(r, p, y)| UnitQuaternion::from_euler_angles(r, p, y))
}

/// A position goal, an axis or full-pose goal with its rotation, or (rarely) one that requires
/// a rotation it does not give.
fn wild_goal() -> impl Strategy<Value = Goal> {
    let require = prop_oneof![
        Just(Require::Position),
        Just(Require::Axis),
        Just(Require::Full)
    ];
    let tolerance = prop_oneof![3 => 0.0f64..0.5, 1 => wild()];
    prop_oneof![
        12 => (wild_point(), wild_rotation(), require.clone(), tolerance).prop_map(
            |(position, r, require, axis_tolerance_rad)| Goal {
                position,
                rotation: (require > Require::Position || axis_tolerance_rad > 0.25).then_some(r),
                require,
                axis_tolerance_rad,
            }
        ),
        // Requires a rotation it does not give (refused).
        1 => (wild_point(), require).prop_map(|(position, require)| Goal {
            require,
            ..Goal::position(position)
        }),
    ]
}

proptest! {
    #![proptest_config(config(256, 0x9D))]

    #[test]
    fn ik_returns_for_any_numbers(
        goal in wild_goal(),
        seed in wild_joints(arms::jaco2().home),
        locks in wild_locks(arms::jaco2()),
        ur5e in any::<bool>(),
    ) {
        let robot = if ur5e { arms::ur5e() } else { arms::jaco2() };
        let Goal { position, rotation, require, .. } = goal;
        let opts = IkOptions::default();
        let t = Instant::now();
        let r = ik::solve(&robot, &goal, &locks, &seed, &opts);
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?} for {goal:?} {seed:?}", t.elapsed());
        let bad_goal = !finite(position.as_slice())
            || rotation.is_some_and(|q| !finite(q.coords.as_slice()))
            || (require > Require::Position && rotation.is_none());
        let bad_seed = (0..N_JOINTS).any(|i| match locks.0[i] {
            Some(a) => !a.is_finite(),
            None => !seed[i].is_finite() || seed[i].abs() > ik::MAX_SEED_RAD,
        });
        if bad_goal || bad_seed {
            prop_assert!(r.is_err(), "accepted {goal:?} {seed:?} {locks:?}");
        }
        // The shoulder turns with joint 1 about the base's z axis: beyond the reach from every
        // place it can be.
        let shoulder = robot.shoulder_in_base().coords;
        let far = (position - shoulder).norm()
            > robot.reach_bound_m() + 2.0 * shoulder.xy().norm() + 1e-3;
        match r {
            Ok(Ok(s)) => {
                prop_assert!(!far, "reached a point beyond the reach: {position:?}");
                prop_assert!(finite(&s.q));
                let e = ik::evaluate(&robot, &goal, &s.q, &opts);
                prop_assert!(e.met.position && e.position_error_m < 1e-5);
                for (i, l) in locks.0.iter().enumerate() {
                    if let Some(a) = l {
                        prop_assert_eq!(s.q[i], *a);
                    }
                }
            }
            Ok(Err(u)) => {
                prop_assert!(finite(&u.best.q), "best {:?}", u.best.q);
                prop_assert!(!u.reason.is_empty());
                if far {
                    prop_assert!(u.reason.contains("beyond the arm's reach"), "{}", u.reason);
                }
            }
            Err(_) => prop_assert!(bad_goal || bad_seed || locks.count() == N_JOINTS),
        }
    }

    #[test]
    fn the_paper_solver_returns_for_any_numbers(
        position in wild_point(),
        rotation in wild_rotation(),
        seed in wild_joints(arms::jaco2().home),
        locks in wild_locks(arms::jaco2()),
    ) {
        let robot = arms::jaco2();
        let aim = Isometry3::from_parts(Translation3::from(position), rotation);
        let t = Instant::now();
        let r = paper_ik::solve(&robot, &aim, &locks, &seed, 100, Duration::from_millis(50));
        prop_assert!(t.elapsed() < HANG_GUARD, "{:?}", t.elapsed());
        prop_assert!(r.iterations <= 100);
        let q0 = locks.apply(seed);
        let bad = !finite(&q0) || !finite(position.as_slice())
            || !finite(aim.rotation.coords.as_slice());
        if bad {
            prop_assert!(!r.converged && r.iterations == 0);
        }
        if r.converged {
            prop_assert!(finite(&r.q));
        }
    }

    #[test]
    fn kinematics_never_panic_and_stay_within_reach(q in proptest::array::uniform6(wild())) {
        for robot in [arms::jaco2(), arms::ur5e()] {
            let t = robot.fk(&q);
            let frames = robot.frames(&q);
            let (tj, jac) = robot.jacobian(&q);
            let p = t.translation.vector;
            if finite(&q) {
                // Every link is a rigid offset: the tool is never farther than their sum.
                let chain: f64 = robot
                    .joints
                    .iter()
                    .map(|j| j.parent_from_joint.translation.vector.norm())
                    .sum::<f64>()
                    + robot.flange_from_tool.translation.vector.norm();
                prop_assert!(finite(p.as_slice()) && p.norm() <= chain + 1e-9, "{p:?}");
                prop_assert!((frames.tool.translation.vector - p).norm() < 1e-9);
                prop_assert!((tj.translation.vector - p).norm() < 1e-9);
                prop_assert!(jac.iter().all(|v| v.is_finite()));
            }
        }
    }
}

#[test]
fn issue_9_targets_are_refused_by_the_entry_points_the_server_calls() {
    // The request of issue 9 and its 1e308 sibling, through compare_with_offer as the server
    // calls it: refused by count (the test finishing without an abort is the proof that no
    // 336 GB vector was asked for).
    let robot = arms::jaco2();
    let opts = PlanOptions::default();
    for target_m in [Vector3::new(1e7, 0.0, 0.3), Vector3::new(1e308, 0.0, 0.3)] {
        let task = Task::PointToPoint { target_m };
        let t = Instant::now();
        let r = plan::compare_with_offer(&robot, &robot.home, &task, &Locks::none(), &opts);
        assert!(t.elapsed() < HANG_GUARD);
        match r {
            Err(PlanError::TooManyWaypoints { segment, .. }) => assert_eq!(segment, Segment::Move),
            other => panic!("{other:?}"),
        }
        // The IK alone says why in words, quickly.
        let u = ik::solve(
            &robot,
            &Goal::position(target_m),
            &Locks::none(),
            &robot.home,
            &IkOptions::default(),
        )
        .expect("a valid request")
        .expect_err("unreachable");
        assert!(u.reason.contains("beyond the arm's reach"), "{}", u.reason);
        assert!(finite(&u.best.q));
    }
    // Targets at the edge of the doubles, where a solver's step overflows: every goal kind
    // fails with a finite best configuration.
    for position in [
        Vector3::new(f64::MAX, f64::MAX, f64::MAX),
        Vector3::new(-f64::MAX, 1e308, f64::MAX),
    ] {
        for require in [Require::Position, Require::Axis, Require::Full] {
            let goal = Goal {
                position,
                rotation: Some(UnitQuaternion::identity()),
                require,
                axis_tolerance_rad: 0.1,
            };
            let t = Instant::now();
            let u = ik::solve(
                &robot,
                &goal,
                &Locks::none(),
                &robot.home,
                &IkOptions::default(),
            )
            .expect("a valid request")
            .expect_err("unreachable");
            assert!(t.elapsed() < HANG_GUARD);
            assert!(finite(&u.best.q), "{require:?}: {:?}", u.best.q);
        }
    }
    // A speed scale of 1e-9 (a 3.6e9 s plan) is refused, naming the bound.
    let slow = PlanOptions {
        speed_scale: 1e-9,
        ..opts
    };
    let task = Task::PointToPoint {
        target_m: vlink_engine::scenario::P2P_END,
    };
    let err = plan::plan(&robot, &robot.home, &task, &Locks::none(), &slow).expect_err("refused");
    assert!(err.to_string().contains("0.01"), "{err}");
}

#[test]
fn ik_refuses_seeds_beyond_the_range_and_non_finite_locks() {
    let robot = arms::jaco2();
    let goal = Goal::position(vlink_engine::scenario::P2P_END);
    let mut seed = robot.home;
    seed[0] = 1e308;
    assert_eq!(
        ik::solve(&robot, &goal, &Locks::none(), &seed, &IkOptions::default()),
        Err(IkError::SeedOutOfRange {
            joint: 1,
            value_rad: 1e308,
            limit_rad: ik::MAX_SEED_RAD
        })
    );
    // Locked, the seed's value does not matter; a lock that is not a number does.
    let mut locks = Locks::none();
    locks.0[0] = Some(0.3);
    assert!(ik::solve(&robot, &goal, &locks, &seed, &IkOptions::default()).is_ok());
    locks.0[0] = Some(f64::NAN);
    assert!(matches!(
        ik::solve(&robot, &goal, &locks, &robot.home, &IkOptions::default()),
        Err(IkError::Robot(_))
    ));
}

fn test_cell() -> Cell {
    let robot = arms::jaco2();
    let tag = Isometry3::from_parts(
        Translation3::new(0.0, 0.045, -0.10),
        UnitQuaternion::identity(),
    );
    let r = robot.fk(&robot.home) * tag;
    let eye = r.translation.vector + r.rotation * -Vector3::z() * 0.8;
    let camera = Isometry3::face_towards(&eye.into(), &r.translation.vector.into(), &Vector3::z());
    Cell {
        hand_eye: HandEye {
            base_from_camera: camera,
            tool_from_tag: tag,
        },
        intrinsics: Intrinsics::pinhole(640, 480, 600.0, 600.0, 320.0, 240.0),
        tag_size_m: 0.04,
        uncertainty: None,
        layout: Vec::new(),
        view_error_px: 0.0,
    }
}

/// Frames the cell really sees with joint 3 (index 2) at `angle`, the other joints moving.
fn seen_frames(cell: &Cell, angle: f64) -> Vec<Frame> {
    let robot = arms::jaco2();
    (0..8)
        .map(|k| {
            let mut q = robot.home;
            q[0] += 0.02 * k as f64;
            q[4] -= 0.03 * k as f64;
            q[2] = angle;
            let ct = cell.hand_eye.camera_from_tag(&robot, &q);
            let px = vlink_engine::camera::project_tag(&cell.intrinsics, &ct, cell.tag_size_m)
                .expect("in front of the camera");
            Frame::single(q, Some(px))
        })
        .collect()
}

#[test]
fn recovery_refuses_what_it_cannot_use_instead_of_panicking() {
    let robot = arms::jaco2();
    let cell = test_cell();
    let truth = robot.home[2] + 0.1;
    let frames = seen_frames(&cell, truth);
    // The frames are good: the fit finds the angle.
    let f = recover::fit(&robot, &cell, &frames, Unknown::Locked(2)).expect("fits");
    assert!((f.params[0] - truth).abs() < 1e-6, "{:?}", f.params);
    // No frames, frames without a detection: too few.
    for none in [Vec::new(), vec![Frame::single(robot.home, None); 5]] {
        assert!(matches!(
            recover::fit(&robot, &cell, &none, Unknown::Locked(2)),
            Err(RecoverError::TooFewFrames { detected: 0, .. })
        ));
        let ranking = recover::rank_joints(&robot, &cell, &none);
        assert_eq!(ranking.len(), N_JOINTS);
        assert!(ranking.iter().all(|h| h.rms_px == f64::INFINITY));
    }
    // A NaN reading of the locked joint is ignored (its encoder is what broke) ...
    let mut broken = frames.clone();
    broken[3].q_reading[2] = f64::NAN;
    let f = recover::fit(&robot, &cell, &broken, Unknown::Locked(2)).expect("fits");
    assert!((f.params[0] - truth).abs() < 1e-6);
    // ... one of a joint the fit uses is refused, naming the frame (it used to give an angle
    // of 0 with a NaN interval).
    broken[5].q_reading[1] = f64::NAN;
    assert_eq!(
        recover::fit(&robot, &cell, &broken, Unknown::Locked(2)),
        Err(RecoverError::NotFinite {
            frame: 5,
            what: "the reading of joint 2".into()
        })
    );
    assert!(recover::fit(&robot, &cell, &broken, Unknown::Offset(2)).is_err());
    let ranking = recover::rank_joints(&robot, &cell, &broken);
    assert_eq!(ranking.len(), N_JOINTS);
    // A corner that is not a number.
    let mut bad_corner = frames.clone();
    bad_corner[0].tags[0].1[2] = Vector2::new(f64::INFINITY, 1.0);
    assert!(matches!(
        recover::fit(&robot, &cell, &bad_corner, Unknown::Locked(2)),
        Err(RecoverError::NotFinite { frame: 0, .. })
    ));
    // A covariance of the wrong size (it used to index past its end).
    let mut short = test_cell();
    short.uncertainty = Some(Uncertainty {
        covariance: vec![1e-6; 3],
    });
    assert_eq!(
        recover::fit(&robot, &short, &frames, Unknown::Locked(2)),
        Err(RecoverError::BadCovariance {
            entries: 3,
            expected: 324
        })
    );
    // Joint numbers that do not exist (they used to index past the six joints).
    assert!(recover::fit(&robot, &cell, &frames, Unknown::Locked(N_JOINTS)).is_err());
    assert!(recover::propose_view(&robot, &cell, &robot.home, N_JOINTS, (0.0, 1.0), 1).is_none());
    let ct = cell.hand_eye.camera_from_tag(&robot, &robot.home);
    assert!(
        recover::virtual_link_angle(&robot, &cell.hand_eye, &robot.home, &ct, N_JOINTS).is_nan()
    );
    let a = recover::virtual_link_angle(&robot, &cell.hand_eye, &robot.home, &ct, 2);
    assert!(wrap_pi(a - robot.home[2]).abs() < 1e-9, "{a}");
}
