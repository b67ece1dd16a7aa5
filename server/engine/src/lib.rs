//! vlink's math core: robot models, kinematics, locked-joint inverse kinematics, Cartesian
//! planning, time parameterisation and plan validation.
//!
//! This crate knows nothing of the web, async runtimes, OpenCV or databases: it takes numbers and
//! gives numbers. Everything inside is SI and radians; conversion to the degrees and millimetres
//! people read happens at the edges (the `vlink` binary).
//!
//! # Conventions
//! - Transforms are named target-from-source: `base_from_tool * p_in_tool = p_in_base`.
//! - Joint values are *actuator angles* `q` (what the arm's encoders report), in radians. A model
//!   maps them to its kinematic joint variables internally (the DH `theta = sign * q + offset` of
//!   the Jaco2 is folded into each joint's fixed origin and axis).
//! - Roll, pitch, yaw are the URDF convention: `R = Rz(yaw) * Ry(pitch) * Rx(roll)`.
//! - The tool's approach axis is its z axis; a top-down grasp has it pointing along -z of the base.

#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod arms;
pub mod calibration_run;
pub mod camera;
pub mod dh;
pub mod handeye;
pub mod ik;
pub mod look;
pub mod paper_ik;
pub mod plan;
mod plan_types;
pub mod pose;
pub mod recover;
pub mod rng;
pub mod robot;
pub mod scenario;
pub mod trajectory;
pub mod urdf;
pub mod validate;

pub use ik::{Goal, IkOptions, IkSolution, Locks, Require, Unreachable};
pub use plan::{Plan, PlanComparison, PlanOptions, Task};
pub use robot::{JointSpec, Robot, RobotError, N_JOINTS};
pub use validate::ValidationReport;
