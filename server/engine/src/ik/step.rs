//! The joint-step helpers both solvers share: a locked joint's Jacobian column removed, a step
//! limited to [`MAX_STEP`] and clamped to the joints' position limits.

use super::locks::Locks;
use crate::robot::{Joints, Robot, N_JOINTS};
use nalgebra::{SMatrix, Vector6};

pub(super) fn clamp_step(robot: &Robot, q: &Joints, dq: &Vector6<f64>, scale: f64) -> Joints {
    std::array::from_fn(|i| robot.joints[i].clamp(q[i] + scale * dq[i]))
}

pub(super) fn zero_locked_columns<const R: usize>(m: &mut SMatrix<f64, R, 6>, locks: &Locks) {
    for i in 0..N_JOINTS {
        if locks.is_locked(i) {
            m.column_mut(i).fill(0.0);
        }
    }
}

/// Largest joint step per iteration, rad.
const MAX_STEP: f64 = 0.4;

pub(super) fn limit_step(dq: Vector6<f64>) -> Vector6<f64> {
    let m = dq.amax();
    if m > MAX_STEP {
        dq * (MAX_STEP / m)
    } else {
        dq
    }
}
