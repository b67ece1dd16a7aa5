//! The built-in arms: the paper's Kinova Jaco2 (j2n6s300) and a Universal Robots UR5e.

use crate::dh::{DhRow, DhTable};
use crate::robot::Robot;
use std::f64::consts::PI;

/// The Jaco2 6-DOF curved-wrist arm's DH table (Kinova j2n6s300, classic DH).
///
/// Lengths from Kinova's documentation and driver: D1 = 0.2755, D2 = 0.41, D3 = 0.2073,
/// D4 = D5 = 0.0741, D6 = 0.16, e2 = 0.0098 (m); wrist angle 30 deg gives
/// d4b = D3 + k D4, d5b = k (D4 + D5), d6b = k D5 + D6 with k = sin(30)/sin(60).
///
/// Known discrepancy: the paper's Table I prints d3 = +0.0098. Kinova's own driver and Corke's
/// model use d3 = -e2 = -0.0098; with the paper's sign the tool lands up to 19.6 mm from Kinova's
/// URDF tool frame. We use -0.0098. The paper also omits the actuator mapping (sign, offset),
/// which is Kinova's.
///
/// Acceleration limits are not published; vlink assumes twice the velocity limit per second.
pub fn jaco2_dh() -> DhTable {
    let (d1, d2, d3, d4, d5, d6, e2) = (0.2755, 0.41, 0.2073, 0.0741, 0.0741, 0.16, 0.0098);
    let aa = PI / 6.0;
    let k = aa.sin() / (2.0 * aa).sin();
    let d4b = d3 + k * d4;
    let d5b = k * (d4 + d5);
    let d6b = k * d5 + d6;
    let slow = 36f64.to_radians();
    let fast = 48f64.to_radians();
    let row =
        |alpha: f64, a: f64, d: f64, sign: f64, offset: f64, limits: Option<(f64, f64)>, v: f64| {
            DhRow {
                alpha,
                a,
                d,
                sign,
                offset,
                limits: limits.map(|(lo, hi): (f64, f64)| (lo.to_radians(), hi.to_radians())),
                max_velocity: v,
                max_acceleration: 2.0 * v,
            }
        };
    DhTable {
        rows: [
            row(PI / 2.0, 0.0, d1, -1.0, 0.0, None, slow),
            row(PI, d2, 0.0, 1.0, -PI / 2.0, Some((47.0, 313.0)), slow),
            row(PI / 2.0, 0.0, -e2, 1.0, PI / 2.0, Some((19.0, 341.0)), slow),
            row(PI / 3.0, 0.0, -d4b, 1.0, 0.0, None, fast),
            row(PI / 3.0, 0.0, -d5b, 1.0, -PI, None, fast),
            row(PI, 0.0, -d6b, 1.0, PI / 2.0, None, fast),
        ],
    }
}

/// Kinova's "Home" pose of the Jaco2 (from its MoveIt configuration), actuator degrees.
pub const JACO2_HOME_DEG: [f64; 6] = [275.29, 167.58, 57.41, 240.82, 82.84, 75.82];

/// The Jaco2 as a chain, with Kinova's home pose.
pub fn jaco2() -> Robot {
    jaco2_dh().to_robot("jaco2", JACO2_HOME_DEG.map(f64::to_radians), 0.045)
}

/// Universal Robots UR5e from its published classic DH parameters. Joint ranges are +-360 deg;
/// the elbow is limited to +-180 deg by its own cabling, as UR recommends. Velocities 180 deg/s.
pub fn ur5e_dh() -> DhTable {
    let v = PI;
    let full = Some((-2.0 * PI, 2.0 * PI));
    let row = |alpha: f64, a: f64, d: f64, limits: Option<(f64, f64)>| DhRow {
        alpha,
        a,
        d,
        sign: 1.0,
        offset: 0.0,
        limits,
        max_velocity: v,
        max_acceleration: 2.0 * v,
    };
    DhTable {
        rows: [
            row(PI / 2.0, 0.0, 0.1625, full),
            row(0.0, -0.425, 0.0, full),
            row(0.0, -0.3922, 0.0, Some((-PI, PI))),
            row(PI / 2.0, 0.0, 0.1333, full),
            row(-PI / 2.0, 0.0, 0.0997, full),
            row(0.0, 0.0, 0.0996, full),
        ],
    }
}

/// UR5e home: the "upright bent" pose UR ships in its examples, actuator degrees.
pub const UR5E_HOME_DEG: [f64; 6] = [0.0, -90.0, 90.0, -90.0, -90.0, 0.0];

/// The UR5e as a chain.
pub fn ur5e() -> Robot {
    ur5e_dh().to_robot("ur5e", UR5E_HOME_DEG.map(f64::to_radians), 0.045)
}

/// A built-in arm by name.
pub fn by_name(name: &str) -> Option<Robot> {
    match name {
        "jaco2" => Some(jaco2()),
        "ur5e" => Some(ur5e()),
        _ => None,
    }
}

/// Names of the built-in arms.
pub const NAMES: [&str; 2] = ["jaco2", "ur5e"];

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    #[test]
    fn jaco2_home_matches_kinova() {
        // Check values from Kinova's robot description (jaco2.md): position about
        // (0.2128, -0.2567, 0.5069) m, rotation rows as below, all to the printed 4 digits.
        let robot = jaco2();
        let t = robot.fk(&robot.home);
        let p = t.translation.vector;
        let expected = [0.2128, -0.2567, 0.5069];
        for i in 0..3 {
            assert!((p[i] - expected[i]).abs() < 1.5e-3, "p[{i}] = {}", p[i]);
        }
        let r = t.rotation.to_rotation_matrix().into_inner();
        let r_expected = Matrix3::new(
            0.4357, -0.0529, 0.8985, 0.8792, -0.1889, -0.4375, 0.1928, 0.9806, -0.0358,
        );
        assert!((r - r_expected).abs().max() < 3e-3, "{r}");
    }

    #[test]
    fn chain_equals_dh_product() {
        for (table, robot) in [(jaco2_dh(), jaco2()), (ur5e_dh(), ur5e())] {
            for k in 0..50 {
                let q: [f64; 6] =
                    std::array::from_fn(|i| (k as f64 * 0.37 + i as f64 * 1.1).sin() * 3.0);
                let a = table.fk(&q);
                let b = robot.fk(&q);
                assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
                assert!(a.rotation.angle_to(&b.rotation) < 1e-12);
            }
        }
    }

    #[test]
    fn paper_sign_of_d3_would_move_the_tool() {
        // The documented discrepancy: flipping d3 to the paper's +0.0098 moves the tool by 2*e2
        // at most; our model keeps Kinova's sign.
        let ours = jaco2_dh();
        let mut paper = ours.clone();
        paper.rows[2].d = 0.0098;
        let q = JACO2_HOME_DEG.map(f64::to_radians);
        let dp = (ours.fk(&q).translation.vector - paper.fk(&q).translation.vector).norm();
        assert!(dp > 1e-3 && dp <= 0.0196 + 1e-9, "{dp}");
    }
}
