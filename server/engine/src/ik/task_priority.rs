//! The solver for goals that require less than the full pose: task priority, the position first,
//! the approach axis second, the roll about it last, each in the exact null space of the levels
//! above, with damping that grows near singularities (and the linear algebra it needs).

use super::goal::{Goal, IkOptions, Require};
use super::locks::Locks;
use super::step::{clamp_step, limit_step, zero_locked_columns};
use crate::pose::approach_axis;
use crate::robot::{Joints, Robot, N_JOINTS};
use nalgebra::{Matrix6, SMatrix, SVector, Vector3, Vector6};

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
pub(super) fn task_priority(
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
