//! [`Locks`]: which joints are stuck, and at which actuator angle; checked against the robot's
//! limits when made, applied to joint vectors, and described in words.

use crate::robot::{Joints, Robot, RobotError, N_JOINTS};

/// Which joints are locked, and at which actuator angle (radians).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Locks(pub [Option<f64>; N_JOINTS]);

impl Locks {
    /// No joint locked.
    pub fn none() -> Self {
        Self::default()
    }

    /// Joint `joint` (1-based) locked at `angle` (radians), checked against the robot's limits.
    pub fn one(robot: &Robot, joint: usize, angle: f64) -> Result<Self, RobotError> {
        Self::none().with(robot, joint, angle)
    }

    /// These locks plus joint `joint` (1-based) locked at `angle`.
    pub fn with(mut self, robot: &Robot, joint: usize, angle: f64) -> Result<Self, RobotError> {
        if joint == 0 || joint > N_JOINTS {
            return Err(RobotError::UnknownJoint {
                joint: joint as i64,
            });
        }
        if !angle.is_finite() {
            return Err(RobotError::NotFinite {
                what: format!("joint {joint} lock angle"),
            });
        }
        let spec = &robot.joints[joint - 1];
        if let Some((lo, hi)) = spec.limits {
            if !spec.within_limits(angle, 1e-9) {
                return Err(RobotError::OutsideLimits {
                    joint,
                    angle_deg: angle.to_degrees(),
                    lower_deg: lo.to_degrees(),
                    upper_deg: hi.to_degrees(),
                });
            }
        }
        self.0[joint - 1] = Some(angle);
        Ok(self)
    }

    /// Whether joint index `i` (0-based) is locked.
    pub fn is_locked(&self, i: usize) -> bool {
        self.0[i].is_some()
    }

    /// How many joints are locked.
    pub fn count(&self) -> usize {
        self.0.iter().filter(|l| l.is_some()).count()
    }

    /// `q` with the locked joints set to their angles.
    pub fn apply(&self, mut q: Joints) -> Joints {
        for (qi, l) in q.iter_mut().zip(&self.0) {
            if let Some(a) = l {
                *qi = *a;
            }
        }
        q
    }

    /// A human description such as "joint 3 locked at 50.0 deg".
    pub fn describe(&self) -> String {
        let parts: Vec<String> = self
            .0
            .iter()
            .enumerate()
            .filter_map(|(i, l)| {
                l.map(|a| format!("joint {} locked at {:.1} deg", i + 1, a.to_degrees()))
            })
            .collect();
        parts.join(" and ")
    }
}
