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
//!
//! The parts, by concept (every public item is re-exported here, so `crate::ik::X` stays the
//! path to use):
//! - `locks`: [`Locks`].
//! - `goal`: the request and the answer: [`Goal`], [`Require`], [`IkOptions`], [`IkSolution`],
//!   [`Met`], [`Unreachable`], [`IkError`], [`check_seed`].
//! - `solver`: [`solve`] and [`evaluate`]: the request's checks, the restarts, the explanation.
//! - `lm`: the full-pose solver; `task_priority`: the prioritised one; `step`: the joint-step
//!   helpers they share.

mod goal;
mod lm;
mod locks;
mod solver;
mod step;
mod task_priority;

pub use goal::{
    check_seed, Goal, IkError, IkOptions, IkSolution, Met, Require, Unreachable, MAX_SEED_RAD,
};
pub use locks::Locks;
pub use solver::{evaluate, solve};
