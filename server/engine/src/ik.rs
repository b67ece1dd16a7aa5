//! Inverse kinematics with locked joints as a first-class case.
//!
//! Two solvers share one entry point, [`solve`]:
//! - For a goal that requires the full 6-D pose, a Levenberg-Marquardt least-squares solve on the
//!   6-D pose error in the *free* joints only (a locked joint's column is removed from the
//!   Jacobian, which is exact, instead of resetting it after every step as the paper does).
//! - For a goal that requires less, a task-priority solver: the position first, the tool's
//!   approach axis second (two rows, perpendicular to the axis), the roll about it last, each in
//!   the null space of the levels above, with damping that grows near singularities. With one
//!   joint locked the arm has five degrees of freedom: exactly position plus approach axis, which
//!   is what a top-down grasp needs; the roll is then whatever the five joints leave, and reported.
//!
//! Both respect position limits (clamping each step), restart from varied seeds (deterministic,
//! from [`IkOptions::rng_seed`]) within an attempt and time budget, and return either what was
//! met and by how much, or [`Unreachable`] with a reason and the best configuration found.

use crate::pose::{approach_axis, axis_angle_between, pose_error};
use crate::rng::SplitMix64;
use crate::robot::{nearest_turn, Joints, Robot, RobotError, N_JOINTS};
use nalgebra::{Isometry3, Matrix6, SMatrix, SVector, UnitQuaternion, Vector3, Vector6};
use std::f64::consts::PI;
use std::time::{Duration, Instant};

/// Which joints are locked, and at which actuator angle (radians).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Locks(pub [Option<f64>; N_JOINTS]);

impl Locks {
    /// No joint locked.
    pub fn none() -> Self {
        Self::default()
    }

    /// Joint `joint` (1-based) locked at `angle` (radians), checked against the robot's limits.
    pub fn one(robot: &Robot, joint: usize, angle: f64) -> Result<Self, RobotError> {
        Self::none().with(robot, joint, angle)
    }

    /// These locks plus joint `joint` (1-based) locked at `angle`.
    pub fn with(mut self, robot: &Robot, joint: usize, angle: f64) -> Result<Self, RobotError> {
        if joint == 0 || joint > N_JOINTS {
            return Err(RobotError::UnknownJoint {
                joint: joint as i64,
            });
        }
        if !angle.is_finite() {
            return Err(RobotError::NotFinite {
                what: format!("joint {joint} lock angle"),
            });
        }
        let spec = &robot.joints[joint - 1];
        if let Some((lo, hi)) = spec.limits {
            if !spec.within_limits(angle, 1e-9) {
                return Err(RobotError::OutsideLimits {
                    joint,
                    angle_deg: angle.to_degrees(),
                    lower_deg: lo.to_degrees(),
                    upper_deg: hi.to_degrees(),
                });
            }
        }
        self.0[joint - 1] = Some(angle);
        Ok(self)
    }

    /// Whether joint index `i` (0-based) is locked.
    pub fn is_locked(&self, i: usize) -> bool {
        self.0[i].is_some()
    }

    /// How many joints are locked.
    pub fn count(&self) -> usize {
        self.0.iter().filter(|l| l.is_some()).count()
    }

    /// `q` with the locked joints set to their angles.
    pub fn apply(&self, mut q: Joints) -> Joints {
        for (qi, l) in q.iter_mut().zip(&self.0) {
            if let Some(a) = l {
                *qi = *a;
            }
        }
        q
    }

    /// A human description such as "joint 3 locked at 50.0 deg".
    pub fn describe(&self) -> String {
        let parts: Vec<String> = self
            .0
            .iter()
            .enumerate()
            .filter_map(|(i, l)| {
                l.map(|a| format!("joint {} locked at {:.1} deg", i + 1, a.to_degrees()))
            })
            .collect();
        parts.join(" and ")
    }
}

/// What a goal must achieve to count as reached. Levels not required are still pursued, in the
/// null space of the required ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Require {
    /// The tool point only.
    Position,
    /// The tool point and its approach (z) axis; the roll about it is free.
    Axis,
    /// The full 6-D pose.
    Full,
}

/// An IK goal: where the tool frame should be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Goal {
    /// Tool position in the base frame, m.
    pub position: Vector3<f64>,
    /// Desired tool orientation in the base frame, if any.
    pub rotation: Option<UnitQuaternion<f64>>,
    /// What must be met.
    pub require: Require,
    /// How far the approach axis may be off and still count as met, rad (0: the solver's
    /// tolerance). A grasp from above tolerates a few degrees; a locked joint often needs them.
    pub axis_tolerance_rad: f64,
}

impl Goal {
    /// A full 6-D pose goal.
    pub fn pose(base_from_tool: &Isometry3<f64>) -> Self {
        Self {
            position: base_from_tool.translation.vector,
            rotation: Some(base_from_tool.rotation),
            require: Require::Full,
            axis_tolerance_rad: 0.0,
        }
    }

    /// A position-only goal.
    pub fn position(position: Vector3<f64>) -> Self {
        Self {
            position,
            rotation: None,
            require: Require::Position,
            axis_tolerance_rad: 0.0,
        }
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// Attempts (first from the seed, then from random seeds).
    pub max_attempts: usize,
    /// Iterations per attempt.
    pub max_iterations: usize,
    /// Wall-clock budget over all attempts.
    pub time_budget: Duration,
    /// Convergence: every position component below this, m.
    pub tolerance_m: f64,
    /// Convergence: every rotation component below this, rad.
    pub tolerance_rad: f64,
    /// Seed of the restart generator.
    pub rng_seed: u64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            max_attempts: 50,
            max_iterations: 100,
            time_budget: Duration::from_millis(20),
            tolerance_m: 1e-6,
            tolerance_rad: 1e-6,
            rng_seed: 0x5EED,
        }
    }
}

/// Which levels of a goal were met.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Met {
    /// Position within tolerance.
    pub position: bool,
    /// Approach axis within tolerance (true when the goal has no orientation).
    pub axis: bool,
    /// Full orientation within tolerance (true when the goal has no orientation).
    pub orientation: bool,
}

/// An IK answer: the joints and how well they meet the goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSolution {
    /// Actuator angles, rad (continuous joints on the turn nearest the seed).
    pub q: Joints,
    /// Distance from the goal position, m.
    pub position_error_m: f64,
    /// Angle between the tool's approach axis and the goal's, rad (None without orientation).
    pub axis_error_rad: Option<f64>,
    /// Angle of the rotation between the tool and the goal orientation, rad.
    pub orientation_error_rad: Option<f64>,
    /// What was met.
    pub met: Met,
    /// Attempts used.
    pub attempts: usize,
    /// Iterations used over all attempts.
    pub iterations: usize,
}

impl IkSolution {
    fn badness(&self, require: Require) -> f64 {
        let mut b = self.position_error_m / 1e-3;
        if require >= Require::Axis {
            b += self.axis_error_rad.unwrap_or(0.0).to_degrees();
        }
        if require >= Require::Full {
            b += self.orientation_error_rad.unwrap_or(0.0).to_degrees();
        }
        b
    }
}

/// The goal cannot be met; `best` is the closest configuration found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unreachable: {reason}")]
pub struct Unreachable {
    /// Why, in words an operator can act on.
    pub reason: String,
    /// The closest configuration found.
    pub best: Box<IkSolution>,
}

/// Errors in the request itself (as opposed to an unreachable goal).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IkError {
    /// A bad goal or seed.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// The goal requires an orientation it does not give.
    #[error("the goal requires an orientation but gives none")]
    MissingOrientation,
    /// Every joint is locked.
    #[error("every joint is locked: nothing can move")]
    NothingFree,
    /// A free joint's seed is finite but larger than [`MAX_SEED_RAD`].
    #[error(
        "seed joint {joint} is {value_rad:e} rad, beyond the {limit_rad:e} rad a seed may have"
    )]
    SeedOutOfRange {
        /// 1-based joint number.
        joint: usize,
        /// The seed given, rad.
        value_rad: f64,
        /// [`MAX_SEED_RAD`].
        limit_rad: f64,
    },
}

/// The largest magnitude a free joint's seed may have, rad (about 16 000 turns of a continuous
/// joint). Doubles are spaced 1.5e-11 rad apart there, far below the solver's tolerances; at
/// 1e16 rad they are a whole radian apart and a step would be lost.
pub const MAX_SEED_RAD: f64 = 1e5;

/// Checks a seed: every free joint (not in `locks`) finite and within [`MAX_SEED_RAD`], every
/// lock finite. [`solve`] and the planner's start use it.
pub fn check_seed(seed: &Joints, locks: &Locks) -> Result<(), IkError> {
    for (i, (&s, lock)) in seed.iter().zip(&locks.0).enumerate() {
        match lock {
            Some(a) if !a.is_finite() => {
                return Err(RobotError::NotFinite {
                    what: format!("joint {} lock angle", i + 1),
                }
                .into())
            }
            Some(_) => {}
            None if !s.is_finite() => {
                return Err(RobotError::NotFinite {
                    what: format!("seed joint {}", i + 1),
                }
                .into())
            }
            None if s.abs() > MAX_SEED_RAD => {
                return Err(IkError::SeedOutOfRange {
                    joint: i + 1,
                    value_rad: s,
                    limit_rad: MAX_SEED_RAD,
                })
            }
            None => {}
        }
    }
    Ok(())
}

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

fn clamp_step(robot: &Robot, q: &Joints, dq: &Vector6<f64>, scale: f64) -> Joints {
    std::array::from_fn(|i| robot.joints[i].clamp(q[i] + scale * dq[i]))
}

fn zero_locked_columns<const R: usize>(m: &mut SMatrix<f64, R, 6>, locks: &Locks) {
    for i in 0..N_JOINTS {
        if locks.is_locked(i) {
            m.column_mut(i).fill(0.0);
        }
    }
}

/// Largest joint step per iteration, rad.
const MAX_STEP: f64 = 0.4;

fn limit_step(dq: Vector6<f64>) -> Vector6<f64> {
    let m = dq.amax();
    if m > MAX_STEP {
        dq * (MAX_STEP / m)
    } else {
        dq
    }
}

/// Levenberg-Marquardt on the 6-D pose error over the free joints.
fn levenberg_marquardt(
    robot: &Robot,
    goal: &Goal,
    locks: &Locks,
    mut q: Joints,
    opts: &IkOptions,
) -> (Joints, usize) {
    let rotation = goal.rotation.unwrap_or_else(UnitQuaternion::identity);
    let (t, mut jac) = robot.jacobian(&q);
    zero_locked_columns(&mut jac, locks);
    let mut e = Vector6::from(pose_error(&t, &goal.position, &rotation));
    let mut cost = e.norm_squared();
    let mut lambda = 1e-3;
    let mut its = 0;
    while its < opts.max_iterations {
        if e.fixed_rows::<3>(0).amax() < opts.tolerance_m
            && e.fixed_rows::<3>(3).amax() < opts.tolerance_rad
        {
            break;
        }
        its += 1;
        let jtj = jac.transpose() * jac;
        let g = jac.transpose() * e;
        let mut a = jtj;
        for i in 0..N_JOINTS {
            a[(i, i)] += lambda * jtj[(i, i)] + 1e-9;
        }
        let mut g = g;
        for i in 0..N_JOINTS {
            if locks.is_locked(i) {
                a.row_mut(i).fill(0.0);
                a.column_mut(i).fill(0.0);
                a[(i, i)] = 1.0;
                g[i] = 0.0;
            }
        }
        let Some(chol) = a.cholesky() else {
            lambda *= 10.0;
            if lambda > 1e6 {
                break;
            }
            continue;
        };
        let dq = chol.solve(&g);
        if !dq.iter().all(|v| v.is_finite()) {
            // A target near the largest double: the step overflows and cannot improve
            // anything (the backtracking would refuse it); end the attempt now.
            break;
        }
        let dq = limit_step(dq);
        let q_try = clamp_step(robot, &q, &dq, 1.0);
        let (t_try, mut jac_try) = robot.jacobian(&q_try);
        let e_try = Vector6::from(pose_error(&t_try, &goal.position, &rotation));
        let cost_try = e_try.norm_squared();
        if cost_try < cost {
            q = q_try;
            zero_locked_columns(&mut jac_try, locks);
            jac = jac_try;
            e = e_try;
            cost = cost_try;
            lambda = (lambda * 0.2).max(1e-12);
        } else {
            lambda *= 8.0;
            if lambda > 1e6 {
                break;
            }
        }
    }
    (q, its)
}

/// `n - V V^T` for the eigenvectors V of `j^T j` with non-negligible eigenvalues (`j`'s row space):
/// the projector onto the part of `n`'s range that `j` does not see (`j`'s rows lie in it).
fn null_projector<const K: usize>(n: &Matrix6<f64>, j: &SMatrix<f64, K, 6>) -> Matrix6<f64> {
    // P = n - J^T (J J^T)^+ J, with the pseudo-inverse from the eigenpairs of the small K x K
    // matrix J J^T (K <= 3, padded to 3 x 3): rank-deficient rows drop out exactly.
    let jjt = j * j.transpose();
    if let Some(inv) = jjt.try_inverse() {
        // Well conditioned (condition number below 1e4): the closed form.
        if inv.norm() * jjt.trace() < 1e8 {
            return n - j.transpose() * inv * j;
        }
    }
    let padded = nalgebra::Matrix3::from_fn(|r, c| if r < K && c < K { jjt[(r, c)] } else { 0.0 });
    let eig = nalgebra::linalg::SymmetricEigen::new(padded);
    let largest = eig.eigenvalues.amax();
    let mut p = *n;
    for (k, &ev) in eig.eigenvalues.iter().enumerate() {
        if ev > 1e-12 * largest.max(1e-300) && ev > 1e-18 {
            let u = eig.eigenvectors.column(k);
            let mut w = Vector6::zeros();
            for r in 0..K {
                w += j.row(r).transpose() * u[r];
            }
            p -= w * w.transpose() / ev;
        }
    }
    p
}

fn clip(dq: Vector6<f64>, max: f64) -> Vector6<f64> {
    let m = dq.amax();
    if m > max {
        dq * (max / m)
    } else {
        dq
    }
}

/// Damped pseudo-inverse `J^T (J J^T + lambda^2 I)^-1` of a K x 6 matrix.
fn damped_pinv<const K: usize>(j: &SMatrix<f64, K, 6>, lambda2: f64) -> SMatrix<f64, 6, K> {
    let mut jjt = j * j.transpose();
    for i in 0..K {
        jjt[(i, i)] += lambda2;
    }
    match jjt.try_inverse() {
        Some(inv) => j.transpose() * inv,
        None => SMatrix::<f64, 6, K>::zeros(),
    }
}

/// The manipulability `w = sqrt(det(J J^T))` of a K x 6 matrix, K <= 3.
fn manipulability<const K: usize>(j: &SMatrix<f64, K, 6>) -> f64 {
    let g = j * j.transpose();
    let det = match K {
        1 => g[(0, 0)],
        2 => g[(0, 0)] * g[(1, 1)] - g[(0, 1)] * g[(1, 0)],
        _ => {
            let m = nalgebra::Matrix3::from_fn(|r, c| g[(r, c)]);
            m.determinant()
        }
    };
    det.max(0.0).sqrt()
}

/// Damping that grows as the manipulability falls below `w0` (Nakamura and Hanafusa).
fn adaptive_damping<const K: usize>(j: &SMatrix<f64, K, 6>, w0: f64, lambda_max: f64) -> f64 {
    let w = manipulability(j);
    let base = 1e-10;
    if w < w0 {
        base + lambda_max * lambda_max * (1.0 - (w / w0).powi(2))
    } else {
        base
    }
}

/// Axis error (2), axis Jacobian (2 x 6), roll error, roll Jacobian (1 x 6).
type Oriented = (SVector<f64, 2>, SMatrix<f64, 2, 6>, f64, SMatrix<f64, 1, 6>);

struct Levels {
    e1: Vector3<f64>,
    j1: SMatrix<f64, 3, 6>,
    /// Approach axis (2 rows perpendicular to the current axis) and roll, when oriented.
    oriented: Option<Oriented>,
}

fn levels(robot: &Robot, goal: &Goal, locks: &Locks, q: &Joints) -> Levels {
    let (t, mut jac) = robot.jacobian(q);
    zero_locked_columns(&mut jac, locks);
    let e1 = goal.position - t.translation.vector;
    let j1: SMatrix<f64, 3, 6> = jac.fixed_rows::<3>(0).into_owned();
    let oriented = goal.rotation.map(|r| {
        let jw: SMatrix<f64, 3, 6> = jac.fixed_rows::<3>(3).into_owned();
        let a = approach_axis(&t).into_inner();
        let target = r * Vector3::z();
        // Orthonormal basis (u, v) perpendicular to the current axis.
        let helper = if a.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let u = a.cross(&helper).normalize();
        let v = a.cross(&u);
        let c = a.cross(&target);
        let s = c.norm();
        let angle = s.atan2(a.dot(&target));
        let w = if s > 1e-12 {
            c * (angle / s)
        } else if angle > 1.0 {
            u * angle // anti-parallel: turn about any perpendicular axis
        } else {
            Vector3::zeros()
        };
        let e2 = SVector::<f64, 2>::new(u.dot(&w), v.dot(&w));
        let j2 = SMatrix::<f64, 2, 6>::from_rows(&[u.transpose() * jw, v.transpose() * jw]);
        let rv = (r * t.rotation.inverse()).scaled_axis();
        let e3 = a.dot(&rv);
        let j3 = a.transpose() * jw;
        (e2, j2, e3, j3)
    });
    Levels { e1, j1, oriented }
}

fn merit(l: &Levels) -> f64 {
    // Position in metres; the axis weighted as if 0.1 m away.
    l.e1.norm_squared()
        + l.oriented
            .as_ref()
            .map_or(0.0, |o| 0.01 * o.0.norm_squared())
}

/// Task-priority iterations: position, then approach axis, then roll.
fn task_priority(
    robot: &Robot,
    goal: &Goal,
    locks: &Locks,
    mut q: Joints,
    opts: &IkOptions,
) -> (Joints, usize) {
    let free_joints = N_JOINTS - locks.count();
    let mut selection = Matrix6::<f64>::identity();
    for i in 0..N_JOINTS {
        if locks.is_locked(i) {
            selection[(i, i)] = 0.0;
        }
    }
    let mut l = levels(robot, goal, locks, &q);
    let mut m = merit(&l);
    let mut its = 0;
    let mut since_required = 0;
    let mut previous_lower = f64::INFINITY;
    let mut stalled = 0;
    while its < opts.max_iterations {
        let pos_ok = l.e1.amax() < opts.tolerance_m;
        let (axis_ok, roll_ok) = match &l.oriented {
            None => (true, true),
            Some((e2, _, e3, _)) => (
                e2.amax() < opts.tolerance_rad,
                e3.abs() < opts.tolerance_rad,
            ),
        };
        let axis_within = l
            .oriented
            .as_ref()
            .is_none_or(|o| o.0.norm() < opts.tolerance_rad.max(goal.axis_tolerance_rad));
        let required_ok = pos_ok && (goal.require < Require::Axis || axis_within);
        if required_ok && axis_ok && roll_ok {
            break;
        }
        if required_ok {
            // What is required is met: keep improving the lower levels while they still move.
            let lower = l.oriented.as_ref().map_or(0.0, |o| o.0.norm() + o.2.abs());
            since_required += 1;
            if since_required > 60 || previous_lower - lower < 1e-6 {
                break;
            }
            previous_lower = lower;
        }
        its += 1;
        let lambda1 = adaptive_damping(&l.j1, 0.005, 0.05);
        let p1 = damped_pinv(&l.j1, lambda1);
        let mut dq = p1 * l.e1;
        if let Some((e2, j2, e3, j3)) = &l.oriented {
            // Exact null-space projectors, so that lower levels cannot leak into higher ones;
            // the damped inverses only shape the steps.
            let n1 = null_projector(&selection, &l.j1);
            let j2n = j2 * n1;
            let p2 = damped_pinv(&j2n, adaptive_damping(&j2n, 0.05, 0.1) + 1e-6);
            dq += clip(p2 * (e2 - j2 * dq), 0.2);
            // With five free joints or fewer and the axis rows of full rank, position and axis
            // use every degree of freedom: the roll has no room, skip its level.
            let roll_has_room = free_joints > 5 || manipulability(&j2n) < 1e-4;
            if roll_has_room {
                let n2 = null_projector(&n1, &j2n);
                let j3n = j3 * n2;
                let p3 = damped_pinv(&j3n, adaptive_damping(&j3n, 0.1, 0.1) + 1e-6);
                dq += clip(p3 * (SVector::<f64, 1>::new(*e3) - j3 * dq), 0.2);
            }
        }
        if !dq.iter().all(|v| v.is_finite()) {
            // A target near the largest double: the step overflows and cannot improve
            // anything (the backtracking would refuse it); end the attempt now.
            break;
        }
        let dq = limit_step(dq);
        // Backtrack while the weighted position-and-axis error grows; progress on the position
        // alone also counts (the axis may sit at a non-zero constrained minimum).
        let mut scale = 1.0;
        let mut accepted = false;
        let e1 = l.e1.norm();
        for _ in 0..5 {
            let q_try = clamp_step(robot, &q, &dq, scale);
            let l_try = levels(robot, goal, locks, &q_try);
            let m_try = merit(&l_try);
            let e1_try = l_try.e1.norm();
            if m_try <= m * (1.0 + 1e-9) || e1_try < e1 * 0.999 || required_ok {
                let improved = m_try < m * 0.999 || e1_try < e1 * 0.999;
                q = q_try;
                l = l_try;
                m = m_try;
                accepted = true;
                stalled = if improved || required_ok {
                    0
                } else {
                    stalled + 1
                };
                break;
            }
            scale *= 0.5;
        }
        if !accepted {
            stalled += 1;
        }
        if stalled > 10 || dq.amax() * scale < 1e-12 {
            break;
        }
    }
    // Polish: the lower levels' second-order pull can leave the position a hair short of the
    // tolerance. A few steps on the position alone (the axis held in its null space when it is
    // required) finish it.
    for _ in 0..10 {
        if l.e1.amax() < opts.tolerance_m || l.e1.norm() > 1e-3 {
            break;
        }
        its += 1;
        let p1 = damped_pinv(&l.j1, 1e-12);
        let mut dq = p1 * l.e1;
        if let (Require::Axis | Require::Full, Some((e2, j2, _, _))) = (goal.require, &l.oriented) {
            let n1 = null_projector(&selection, &l.j1);
            let j2n = j2 * n1;
            let p2 = damped_pinv(&j2n, adaptive_damping(&j2n, 0.05, 0.1) + 1e-6);
            dq += clip(p2 * (e2 - j2 * dq), 0.05);
        }
        let q_try = clamp_step(robot, &q, &limit_step(dq), 1.0);
        let l_try = levels(robot, goal, locks, &q_try);
        if l_try.e1.norm() >= l.e1.norm() {
            break;
        }
        q = q_try;
        l = l_try;
    }
    (q, its)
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
    use proptest::prelude::*;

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
