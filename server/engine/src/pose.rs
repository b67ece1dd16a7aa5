//! Poses, roll-pitch-yaw and the error measures the IK and the validation share.
//!
//! Roll, pitch, yaw follow URDF: `R = Rz(yaw) Ry(pitch) Rx(roll)` about the base's fixed axes.
//! The tool's approach axis is its z axis.

use nalgebra::{Isometry3, Rotation3, Unit, UnitQuaternion, Vector3};

/// A rotation from roll, pitch, yaw (radians).
pub fn from_rpy(roll: f64, pitch: f64, yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(roll, pitch, yaw)
}

/// Roll, pitch, yaw (radians) of a rotation.
pub fn to_rpy(r: &UnitQuaternion<f64>) -> [f64; 3] {
    let (roll, pitch, yaw) = r.euler_angles();
    [roll, pitch, yaw]
}

/// The tool's approach axis (its z axis) in the base frame.
pub fn approach_axis(base_from_tool: &Isometry3<f64>) -> Unit<Vector3<f64>> {
    Unit::new_unchecked(base_from_tool.rotation * Vector3::z())
}

/// Angle between two unit axes, radians, robust near 0 and pi.
pub fn axis_angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

/// The 6-D pose error `[p_target - p; rotation vector of R_target R^T]` (m and rad, base frame).
pub fn pose_error(
    base_from_tool: &Isometry3<f64>,
    position: &Vector3<f64>,
    rotation: &UnitQuaternion<f64>,
) -> [f64; 6] {
    let dp = position - base_from_tool.translation.vector;
    let dr = (rotation * base_from_tool.rotation.inverse()).scaled_axis();
    [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]
}

/// A top-down orientation (tool z along base -z) whose tool x axis points along `x_hint`
/// projected on the horizontal plane (base x if the hint is vertical).
pub fn top_down(x_hint: &Vector3<f64>) -> UnitQuaternion<f64> {
    let z = -Vector3::z();
    let mut x = x_hint - z * z.dot(x_hint);
    if x.norm() < 1e-6 {
        x = Vector3::x();
    }
    let x = x.normalize();
    let y = z.cross(&x);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_basis_unchecked(&[x, y, z]))
}

/// Differences of roll, pitch, yaw, each wrapped to (-pi, pi].
pub fn rpy_deviation(actual: &UnitQuaternion<f64>, intended: &UnitQuaternion<f64>) -> [f64; 3] {
    let a = to_rpy(actual);
    let b = to_rpy(intended);
    std::array::from_fn(|i| crate::robot::wrap_pi(a[i] - b[i]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn rpy_round_trip_and_convention() {
        let r = from_rpy(0.3, -0.2, 1.1);
        let [a, b, c] = to_rpy(&r);
        assert!((a - 0.3).abs() < 1e-12 && (b + 0.2).abs() < 1e-12 && (c - 1.1).abs() < 1e-12);
        // Yaw alone turns x towards y.
        let v = from_rpy(0.0, 0.0, PI / 2.0) * Vector3::x();
        assert!((v - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn top_down_points_down_and_keeps_heading() {
        let r = top_down(&Vector3::new(1.0, 1.0, 0.5));
        assert!((r * Vector3::z() + Vector3::z()).norm() < 1e-12);
        let x = r * Vector3::x();
        assert!((x - Vector3::new(1.0, 1.0, 0.0).normalize()).norm() < 1e-12);
        let rpy = to_rpy(&from_rpy(PI, 0.0, 0.0));
        assert!((rpy[0].abs() - PI).abs() < 1e-9);
    }

    #[test]
    fn axis_angles() {
        assert!((axis_angle_between(&Vector3::x(), &Vector3::y()) - PI / 2.0).abs() < 1e-12);
        assert!((axis_angle_between(&Vector3::x(), &-Vector3::x()) - PI).abs() < 1e-12);
    }
}
