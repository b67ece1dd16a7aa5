//! The paper's solver, faithfully (section II.E): Newton-Raphson on the twelve entries of the
//! upper 3x4 of `T(theta) - T_aim`, the 12x6 Jacobian of those entries, the left pseudo-inverse
//! `(J^T J)^-1 J^T`, the locked joint reset to its calibrated angle after every iteration, stop
//! when the step is below 1e-6. It is vlink's baseline, not what vlink plans with.

use crate::ik::Locks;
use crate::robot::{Joints, Robot, N_JOINTS};
use nalgebra::{Isometry3, SMatrix, SVector};
use std::time::{Duration, Instant};

/// The result of the paper's iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperResult {
    /// Final joints.
    pub q: Joints,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the step fell below the threshold (the paper's stop test).
    pub converged: bool,
}

fn residual(t: &Isometry3<f64>, aim: &Isometry3<f64>) -> SVector<f64, 12> {
    let a = t.to_homogeneous();
    let b = aim.to_homogeneous();
    SVector::<f64, 12>::from_fn(|k, _| {
        let (r, c) = (k / 4, k % 4);
        a[(r, c)] - b[(r, c)]
    })
}

/// Runs the paper's Newton-Raphson from `seed` with the locked joints reset every iteration.
/// A target or start that is not finite does not converge, without iterating.
pub fn solve(
    robot: &Robot,
    aim: &Isometry3<f64>,
    locks: &Locks,
    seed: &Joints,
    max_iterations: usize,
    time_budget: Duration,
) -> PaperResult {
    let start = Instant::now();
    let mut q = locks.apply(*seed);
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    if !(finite(&q)
        && finite(aim.translation.vector.as_slice())
        && finite(aim.rotation.coords.as_slice()))
    {
        return PaperResult {
            q,
            iterations: 0,
            converged: false,
        };
    }
    for it in 1..=max_iterations {
        let (t, jac) = robot.jacobian(&q);
        let f = residual(&t, aim);
        // d(upper 3x4)/dq_i: rotation columns turn with omega_i x r_k; translation with v_i.
        let r = t.rotation.to_rotation_matrix().into_inner();
        let mut j12 = SMatrix::<f64, 12, 6>::zeros();
        for i in 0..N_JOINTS {
            let w = jac.fixed_view::<3, 1>(3, i).into_owned();
            let v = jac.fixed_view::<3, 1>(0, i).into_owned();
            for c in 0..3 {
                let d = w.cross(&r.column(c).into_owned());
                for row in 0..3 {
                    j12[(row * 4 + c, i)] = d[row];
                }
            }
            for row in 0..3 {
                j12[(row * 4 + 3, i)] = v[row];
            }
        }
        let Some(inv) = (j12.transpose() * j12).try_inverse() else {
            return PaperResult {
                q,
                iterations: it,
                converged: false,
            };
        };
        let step = inv * j12.transpose() * f;
        for i in 0..N_JOINTS {
            q[i] -= step[i];
        }
        q = locks.apply(q);
        if !step.iter().all(|s| s.is_finite()) {
            return PaperResult {
                q,
                iterations: it,
                converged: false,
            };
        }
        if step.norm() < 1e-6 {
            return PaperResult {
                q,
                iterations: it,
                converged: true,
            };
        }
        if start.elapsed() > time_budget {
            return PaperResult {
                q,
                iterations: it,
                converged: false,
            };
        }
    }
    PaperResult {
        q,
        iterations: max_iterations,
        converged: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::pose::pose_error;

    #[test]
    fn converges_from_a_nearby_seed() {
        let robot = arms::jaco2();
        let q = robot.home;
        let aim = robot.fk(&q);
        let seed: Joints = std::array::from_fn(|i| q[i] + 0.05 * (i as f64 - 2.5));
        let r = solve(
            &robot,
            &aim,
            &Locks::none(),
            &seed,
            100,
            Duration::from_secs(1),
        );
        assert!(r.converged);
        let e = pose_error(&robot.fk(&r.q), &aim.translation.vector, &aim.rotation);
        assert!(e.iter().all(|c| c.abs() < 1e-6), "{e:?}");
    }

    #[test]
    fn keeps_the_locked_joint_at_its_calibrated_angle() {
        let robot = arms::jaco2();
        let mut q = robot.home;
        q[2] = 70f64.to_radians();
        let aim = robot.fk(&q);
        let locks = Locks::one(&robot, 3, q[2]).expect("lock");
        let r = solve(
            &robot,
            &aim,
            &locks,
            &robot.home,
            100,
            Duration::from_secs(1),
        );
        assert_eq!(r.q[2], q[2]);
    }
}
