//! Joint numbers and the believed joints: the two rules every part of the server shares.

use serde::Serialize;
use vlink_engine::robot::{Joints, N_JOINTS};

/// A joint as people, the API and the workflow number it: 1 to 6. The engine's arrays are
/// 0-based: [`JointNo::index`] is the one conversion, made where a value enters the engine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(transparent)]
pub struct JointNo(usize);

impl JointNo {
    /// Joint `n` (1-based), if the arm has it.
    pub fn new(n: i64) -> Option<Self> {
        (1..=N_JOINTS as i64)
            .contains(&n)
            .then_some(Self(n as usize))
    }

    /// The joint at the engine's 0-based `index`.
    pub fn from_index(index: usize) -> Option<Self> {
        (index < N_JOINTS).then_some(Self(index + 1))
    }

    /// Its number, 1-based.
    pub fn get(self) -> usize {
        self.0
    }

    /// Its index in the engine's arrays, 0-based.
    pub fn index(self) -> usize {
        self.0 - 1
    }
}

/// The joints as the pipeline believes them: the encoder readings (rad), and the locked joint at
/// its recovered angle (rad) in place of its dead encoder's reading. The one rule for it (the
/// planner's start, the execution's start check, the verification, the overlay's prediction).
pub fn believed(reading_rad: &Joints, lock: Option<(JointNo, f64)>) -> Joints {
    let mut q = *reading_rad;
    if let Some((joint, angle_rad)) = lock {
        q[joint.index()] = angle_rad;
    }
    q
}

impl std::fmt::Display for JointNo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.0)
    }
}
