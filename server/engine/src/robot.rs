//! A serial six-joint arm: fixed joint origins, revolute axes, limits, and its kinematics.
//!
//! Frames: the chain is `base_from_tool(q) = O1 R(a1, q1) O2 R(a2, q2) ... O6 R(a6, q6) T`, where
//! `Oi` is joint i's origin in its parent's frame (at q = 0), `R(a, q)` a rotation by the actuator
//! angle `q` about the unit axis `a` (in the joint's frame) and `T` the tool frame in the last
//! link's frame. This is exactly URDF's model, so a URDF chain and a DH table both map onto it.

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use std::f64::consts::PI;

/// The number of joints every model in vlink has.
pub const N_JOINTS: usize = 6;

/// Joint values, one per joint, in radians (actuator angles).
pub type Joints = [f64; N_JOINTS];

/// Errors building or using a robot model.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum RobotError {
    /// The joint number is not 1..=6.
    #[error("unknown joint {joint}: joints are numbered 1 to {N_JOINTS}")]
    UnknownJoint {
        /// The joint number given (1-based).
        joint: i64,
    },
    /// A value is NaN or infinite.
    #[error("{what} is not a finite number")]
    NotFinite {
        /// What the value was.
        what: String,
    },
    /// An angle lies outside the joint's position limits.
    #[error("joint {joint} angle {angle_deg:.3} deg is outside its limits {lower_deg:.1}..{upper_deg:.1} deg")]
    OutsideLimits {
        /// 1-based joint number.
        joint: usize,
        /// The angle given.
        angle_deg: f64,
        /// Lower limit.
        lower_deg: f64,
        /// Upper limit.
        upper_deg: f64,
    },
    /// A robot description cannot be used as a six-joint serial chain.
    #[error("robot description: {detail}")]
    Description {
        /// What is wrong with it.
        detail: String,
    },
}

/// One revolute joint.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Its name (URDF joint name).
    pub name: String,
    /// The joint frame in its parent link's frame at q = 0.
    pub parent_from_joint: Isometry3<f64>,
    /// The rotation axis, in the joint frame; positive q turns right-handed about it.
    pub axis: Unit<Vector3<f64>>,
    /// Position limits `(lower, upper)` in radians; `None` for a continuous joint.
    pub limits: Option<(f64, f64)>,
    /// Velocity limit, rad/s.
    pub max_velocity: f64,
    /// Acceleration limit, rad/s^2.
    pub max_acceleration: f64,
}

impl JointSpec {
    /// Whether the joint turns without end.
    pub fn is_continuous(&self) -> bool {
        self.limits.is_none()
    }

    /// The middle of the limits (0 for a continuous joint).
    pub fn mid(&self) -> f64 {
        self.limits.map_or(0.0, |(lo, hi)| 0.5 * (lo + hi))
    }

    /// Whether `q` is within the limits (after normalising continuous joints, always true).
    pub fn within_limits(&self, q: f64, tolerance: f64) -> bool {
        match self.limits {
            None => q.is_finite(),
            Some((lo, hi)) => q >= lo - tolerance && q <= hi + tolerance,
        }
    }

    /// `q` clamped to the limits.
    pub fn clamp(&self, q: f64) -> f64 {
        match self.limits {
            None => q,
            Some((lo, hi)) => q.clamp(lo, hi),
        }
    }
}

/// A serial six-joint arm.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// Model name, such as `jaco2`.
    pub name: String,
    /// The six joints, base first.
    pub joints: [JointSpec; N_JOINTS],
    /// The tool frame in the last link's frame.
    pub flange_from_tool: Isometry3<f64>,
    /// The arm's home pose (actuator angles, radians).
    pub home: Joints,
    /// Radius of the wrist and elbow bodies around their joint origins, m (for table clearance).
    pub body_radius_m: f64,
}

/// Every joint frame (after its rotation) and the tool frame, in the base frame.
#[derive(Debug, Clone, Copy)]
pub struct Frames {
    /// `base_from_joint_i` after joint i's rotation, i = 0..6.
    pub joints: [Isometry3<f64>; N_JOINTS],
    /// `base_from_tool`.
    pub tool: Isometry3<f64>,
}

impl Robot {
    /// `base_from_tool` at actuator angles `q`.
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for (j, &qi) in self.joints.iter().zip(q) {
            t = t * j.parent_from_joint * UnitQuaternion::from_axis_angle(&j.axis, qi);
        }
        t * self.flange_from_tool
    }

    /// All joint frames and the tool frame.
    pub fn frames(&self, q: &Joints) -> Frames {
        let mut t = Isometry3::identity();
        let mut joints = [Isometry3::identity(); N_JOINTS];
        for (i, (j, &qi)) in self.joints.iter().zip(q).enumerate() {
            t = t * j.parent_from_joint * UnitQuaternion::from_axis_angle(&j.axis, qi);
            joints[i] = t;
        }
        Frames {
            joints,
            tool: t * self.flange_from_tool,
        }
    }

    /// `base_from_tool` and the geometric Jacobian at `q`: rows 0..3 the tool point's linear
    /// velocity, rows 3..6 the angular velocity, both in the base frame, per unit actuator rate.
    pub fn jacobian(&self, q: &Joints) -> (Isometry3<f64>, Matrix6<f64>) {
        let frames = self.frames(q);
        let p_tool = frames.tool.translation.vector;
        let mut jac = Matrix6::zeros();
        for (i, (f, j)) in frames.joints.iter().zip(&self.joints).enumerate() {
            // The axis is the same before and after the joint's own rotation.
            let z = f.rotation * j.axis.into_inner();
            let p = f.translation.vector;
            let v = z.cross(&(p_tool - p));
            jac.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        (frames.tool, jac)
    }

    /// `(base_from_joint_j_before, joint_j_after_from_tool)` for 0-based joint `j`: the chain
    /// up to joint j's origin and the chain after its rotation, so that
    /// `fk(q) = before * R(axis_j, q_j) * after`.
    pub fn split(&self, q: &Joints, j: usize) -> (Isometry3<f64>, Isometry3<f64>) {
        let rotated = |acc: Isometry3<f64>, (spec, &qi): (&JointSpec, &f64)| {
            acc * spec.parent_from_joint * UnitQuaternion::from_axis_angle(&spec.axis, qi)
        };
        let before = self.joints[..j]
            .iter()
            .zip(&q[..j])
            .fold(Isometry3::identity(), rotated)
            * self.joints[j].parent_from_joint;
        let after = self.joints[j + 1..]
            .iter()
            .zip(&q[j + 1..])
            .fold(Isometry3::identity(), rotated);
        (before, after * self.flange_from_tool)
    }

    /// Joint origins in the base frame (the points the table clearance check watches).
    pub fn joint_points(&self, q: &Joints) -> [Point3<f64>; N_JOINTS] {
        let f = self.frames(q);
        f.joints.map(|t| Point3::from(t.translation.vector))
    }

    /// The middle of every joint's limits (0 for continuous joints): TRAC-IK's seed.
    pub fn mid_limits(&self) -> Joints {
        std::array::from_fn(|i| self.joints[i].mid())
    }

    /// Checks that every value is finite and within limits, naming the first that is not.
    pub fn check_joints(&self, q: &Joints) -> Result<(), RobotError> {
        for (i, (&qi, j)) in q.iter().zip(&self.joints).enumerate() {
            if !qi.is_finite() {
                return Err(RobotError::NotFinite {
                    what: format!("joint {} angle", i + 1),
                });
            }
            if let Some((lo, hi)) = j.limits {
                if !j.within_limits(qi, 1e-9) {
                    return Err(RobotError::OutsideLimits {
                        joint: i + 1,
                        angle_deg: qi.to_degrees(),
                        lower_deg: lo.to_degrees(),
                        upper_deg: hi.to_degrees(),
                    });
                }
            }
        }
        Ok(())
    }

    /// The distance from joint 2's origin to the tool at full stretch, an upper bound on reach.
    pub fn reach_bound_m(&self) -> f64 {
        let mut sum = 0.0;
        for j in &self.joints[2..] {
            sum += j.parent_from_joint.translation.vector.norm();
        }
        sum + self.flange_from_tool.translation.vector.norm()
    }

    /// Joint 2's origin at home, where reach is measured from (it moves only with joint 1 about
    /// the base axis, so its height and distance from that axis are constant).
    pub fn shoulder_in_base(&self) -> Point3<f64> {
        let t = self.joints[0].parent_from_joint
            * UnitQuaternion::from_axis_angle(&self.joints[0].axis, 0.0)
            * self.joints[1].parent_from_joint;
        Point3::from(t.translation.vector)
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(2.0 * PI) - PI;
    if w <= -PI {
        w + 2.0 * PI
    } else {
        w
    }
}

/// For a continuous joint: the value equivalent to `q` (mod 2 pi) nearest `reference`.
pub fn nearest_turn(q: f64, reference: f64) -> f64 {
    reference + wrap_pi(q - reference)
}

/// Builds an isometry from a translation and roll-pitch-yaw (URDF convention).
pub fn isometry_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use proptest::prelude::*;

    fn random_q(robot: &Robot, u: [f64; 6]) -> Joints {
        std::array::from_fn(|i| match robot.joints[i].limits {
            Some((lo, hi)) => lo + u[i] * (hi - lo),
            None => -PI + u[i] * 2.0 * PI,
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig {
            rng_seed: proptest::test_runner::RngSeed::Fixed(0x2D),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]
        #[test]
        fn jacobian_matches_finite_differences(u in proptest::array::uniform6(0.0f64..1.0)) {
            for robot in [arms::jaco2(), arms::ur5e()] {
                let q = random_q(&robot, u);
                let (t0, jac) = robot.jacobian(&q);
                let h = 1e-7;
                for i in 0..6 {
                    let mut qp = q;
                    qp[i] += h;
                    let t1 = robot.fk(&qp);
                    let v = (t1.translation.vector - t0.translation.vector) / h;
                    let w = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
                    for r in 0..3 {
                        prop_assert!((v[r] - jac[(r, i)]).abs() < 1e-5, "linear {} {}", r, i);
                        prop_assert!((w[r] - jac[(r + 3, i)]).abs() < 1e-5, "angular {} {}", r, i);
                    }
                }
            }
        }

        #[test]
        fn frames_end_at_fk(u in proptest::array::uniform6(0.0f64..1.0)) {
            let robot = arms::jaco2();
            let q = random_q(&robot, u);
            let a = robot.frames(&q).tool;
            let b = robot.fk(&q);
            prop_assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
        }
    }

    #[test]
    fn wrapping() {
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(0.5) - 0.5).abs() < 1e-12);
        assert!((nearest_turn(0.1, 2.0 * PI) - (2.0 * PI + 0.1)).abs() < 1e-12);
        assert!((nearest_turn(-0.1 + 4.0 * PI, 0.0) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn limits_are_checked_and_named() {
        let robot = arms::jaco2();
        let mut q = robot.home;
        assert!(robot.check_joints(&q).is_ok());
        q[1] = 20f64.to_radians();
        let err = robot.check_joints(&q).unwrap_err();
        assert!(err.to_string().contains("joint 2"), "{err}");
        q[1] = f64::NAN;
        assert!(matches!(
            robot.check_joints(&q),
            Err(RobotError::NotFinite { .. })
        ));
    }
}
