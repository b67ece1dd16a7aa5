//! The solver for goals that require the full 6-D pose: Levenberg-Marquardt least squares on the
//! pose error in the free joints only (a locked joint's Jacobian column removed).

use super::goal::{Goal, IkOptions};
use super::locks::Locks;
use super::step::{clamp_step, limit_step, zero_locked_columns};
use crate::pose::pose_error;
use crate::robot::{Joints, Robot, N_JOINTS};
use nalgebra::{UnitQuaternion, Vector6};

/// Levenberg-Marquardt on the 6-D pose error over the free joints.
pub(super) fn levenberg_marquardt(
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
