//! What the solver is asked and what it answers: the [`Goal`] and how much of it is [`Require`]d,
//! the solver's settings ([`IkOptions`]), the answer ([`IkSolution`] and what it [`Met`]) or why
//! there is none ([`Unreachable`]), and the errors in a request ([`IkError`], [`check_seed`]).

use super::locks::Locks;
use crate::robot::{Joints, RobotError};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use std::time::Duration;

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
    pub(super) fn badness(&self, require: Require) -> f64 {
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
/// lock finite. [`solve`](super::solve) and the planner's start use it.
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
