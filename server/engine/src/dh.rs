//! Classic (standard) Denavit-Hartenberg tables.
//!
//! `base_from_tool = T1 T2 ... T6`, `Ti = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`, with the joint
//! variable `theta_i = sign_i * q_i + offset_i` of the actuator angle `q_i` the arm reports.

use crate::robot::{JointSpec, Joints, Robot, N_JOINTS};
use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

/// One row of a classic DH table, plus the actuator mapping and limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhRow {
    /// Link twist, rad.
    pub alpha: f64,
    /// Link length, m.
    pub a: f64,
    /// Link offset, m.
    pub d: f64,
    /// `theta = sign * q + offset`: +1 or -1.
    pub sign: f64,
    /// `theta = sign * q + offset`, rad.
    pub offset: f64,
    /// Actuator position limits, rad; `None` for continuous.
    pub limits: Option<(f64, f64)>,
    /// Velocity limit, rad/s.
    pub max_velocity: f64,
    /// Acceleration limit, rad/s^2.
    pub max_acceleration: f64,
}

impl DhRow {
    /// `Tz(d) Tx(a) Rx(alpha)`: the fixed part of the row.
    pub fn fixed(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.0, 0.0, self.d),
            UnitQuaternion::identity(),
        ) * Isometry3::from_parts(
            Translation3::new(self.a, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.alpha),
        )
    }

    /// The row's full transform for actuator angle `q`.
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        let theta = self.sign * q + self.offset;
        Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta),
        ) * self.fixed()
    }
}

/// A six-row DH table.
#[derive(Debug, Clone, PartialEq)]
pub struct DhTable {
    /// The rows, base first.
    pub rows: [DhRow; N_JOINTS],
}

impl DhTable {
    /// `base_from_tool` straight from the DH product (an independent check of [`Robot::fk`]).
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        self.rows
            .iter()
            .zip(q)
            .fold(Isometry3::identity(), |t, (row, &qi)| t * row.transform(qi))
    }

    /// The same arm as a [`Robot`] chain: joint i's origin is the previous row's fixed part
    /// times `Rz(offset_i)`, its axis `sign_i * z`, and the last row's fixed part the tool.
    pub fn to_robot(&self, name: &str, home: Joints, body_radius_m: f64) -> Robot {
        let joints: [JointSpec; N_JOINTS] = std::array::from_fn(|i| {
            let row = &self.rows[i];
            let previous = if i == 0 {
                Isometry3::identity()
            } else {
                self.rows[i - 1].fixed()
            };
            let axis = if row.sign < 0.0 {
                -Vector3::z_axis()
            } else {
                Vector3::z_axis()
            };
            JointSpec {
                name: format!("joint_{}", i + 1),
                parent_from_joint: previous
                    * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), row.offset),
                axis: Unit::new_normalize(axis.into_inner()),
                limits: row.limits,
                max_velocity: row.max_velocity,
                max_acceleration: row.max_acceleration,
            }
        });
        Robot {
            name: name.to_string(),
            joints,
            flange_from_tool: self.rows[N_JOINTS - 1].fixed(),
            home,
            body_radius_m,
        }
    }
}
