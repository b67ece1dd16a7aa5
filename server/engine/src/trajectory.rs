//! Time parameterisation of a joint path within velocity, acceleration and tool-speed limits.
//!
//! A move is a list of joint waypoints that starts and ends at rest. Each interval k gets a rate
//! `r_k = 1 / dt_k`. Velocity limits cap every rate; the acceleration limit turns into
//! `r_k^2 <= r_(k-1)^2 + 2 A_k` (forward from rest) and the same backwards to rest, where
//! `A_k = min_i a_i / |dq_i|` bounds the path acceleration. The finite-difference accelerations
//! that [`joint_kinematics`] computes (and the validation checks) are then within limits on a
//! straight joint path; where the path bends, the rates around the offending waypoint are lowered
//! and the passes repeated until they are.

use crate::robot::{Joints, Robot, N_JOINTS};

/// Limits a move is parameterised under.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Fraction of every joint's velocity and acceleration limit to use (0, 1].
    pub speed_scale: f64,
    /// Largest tool speed, m/s.
    pub max_tool_speed_m_s: f64,
}

/// Interval durations (s) for a move through `qs` (joints) and `ps` (tool positions, m), at
/// rest at both ends. `qs.len() - 1` intervals.
pub fn parameterise(
    robot: &Robot,
    qs: &[Joints],
    tool_m: &[[f64; 3]],
    limits: &Limits,
) -> Vec<f64> {
    let m = qs.len().saturating_sub(1);
    if m == 0 {
        return Vec::new();
    }
    let v_max: [f64; N_JOINTS] =
        std::array::from_fn(|i| robot.joints[i].max_velocity * limits.speed_scale);
    let a_max: [f64; N_JOINTS] =
        std::array::from_fn(|i| robot.joints[i].max_acceleration * limits.speed_scale);
    let dq: Vec<Joints> = (0..m)
        .map(|k| std::array::from_fn(|i| qs[k + 1][i] - qs[k][i]))
        .collect();
    let ds: Vec<f64> = (0..m)
        .map(|k| {
            let (a, b) = (tool_m[k], tool_m[k + 1]);
            ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt()
        })
        .collect();
    // Velocity caps per interval.
    let mut cap: Vec<f64> = (0..m)
        .map(|k| {
            let mut r = f64::INFINITY;
            for i in 0..N_JOINTS {
                if dq[k][i].abs() > 1e-15 {
                    r = r.min(v_max[i] / dq[k][i].abs());
                }
            }
            if ds[k] > 1e-12 {
                r = r.min(limits.max_tool_speed_m_s / ds[k]);
            }
            if r.is_finite() {
                r
            } else {
                1e3 // no motion at all: a millisecond
            }
        })
        .collect();
    let path_accel = |k: usize, j: usize| -> f64 {
        // Bound on the path acceleration between intervals k and j.
        let mut a = f64::INFINITY;
        for i in 0..N_JOINTS {
            let d = dq[k][i].abs().max(dq[j][i].abs());
            if d > 1e-15 {
                a = a.min(a_max[i] / d);
            }
        }
        if a.is_finite() {
            a
        } else {
            1e6
        }
    };
    let mut rates = vec![0.0; m];
    for _round in 0..30 {
        // Forward from rest.
        let mut r_prev = 0.0f64;
        for k in 0..m {
            let r = if k == 0 {
                (path_accel(0, 0) / 2.0).sqrt()
            } else {
                (r_prev * r_prev + 2.0 * path_accel(k - 1, k)).sqrt()
            };
            rates[k] = cap[k].min(r);
            r_prev = rates[k];
        }
        // Backward to rest.
        let mut r_next = 0.0f64;
        for k in (0..m).rev() {
            let r = if k == m - 1 {
                (path_accel(m - 1, m - 1) / 2.0).sqrt()
            } else {
                (r_next * r_next + 2.0 * path_accel(k, k + 1)).sqrt()
            };
            rates[k] = rates[k].min(r);
            r_next = rates[k];
        }
        // Check the real finite differences; lower the rates where a bend breaks the limit.
        let dts: Vec<f64> = rates.iter().map(|r| 1.0 / r).collect();
        let (_, acc) = joint_kinematics(qs, &dts);
        let mut worst = 1.0f64;
        let mut fixed = false;
        for (w, a) in acc.iter().enumerate() {
            let ratio = (0..N_JOINTS)
                .map(|i| a[i].abs() / a_max[i])
                .fold(0.0, f64::max);
            if ratio > 1.0 + 1e-9 {
                fixed = true;
                worst = worst.max(ratio);
                let shrink = 1.0 / ratio.sqrt() * 0.999;
                if w > 0 {
                    cap[w - 1] = cap[w - 1].min(rates[w - 1] * shrink);
                }
                if w < m {
                    cap[w] = cap[w].min(rates[w] * shrink);
                }
            }
        }
        if !fixed {
            break;
        }
    }
    let mut dts: Vec<f64> = rates.iter().map(|r| 1.0 / r).collect();
    // Where the rounds did not settle every bend, slow the whole path down: stretching time by
    // s divides every finite-difference acceleration by s^2 (and velocity by s), so the limits
    // hold everywhere.
    let (_, acc) = joint_kinematics(qs, &dts);
    let worst = acc
        .iter()
        .map(|a| {
            (0..N_JOINTS)
                .map(|i| a[i].abs() / a_max[i])
                .fold(0.0, f64::max)
        })
        .fold(0.0, f64::max);
    if worst > 1.0 {
        let stretch = worst.sqrt() * (1.0 + 1e-6);
        for dt in &mut dts {
            *dt *= stretch;
        }
    }
    dts
}

/// Per-interval joint velocities and per-waypoint accelerations (finite differences), for a
/// move at rest at both ends: `acc[0]` is the start from rest, `acc[m]` the stop.
pub fn joint_kinematics(qs: &[Joints], dts: &[f64]) -> (Vec<Joints>, Vec<Joints>) {
    let m = dts.len();
    let vel: Vec<Joints> = (0..m)
        .map(|k| std::array::from_fn(|i| (qs[k + 1][i] - qs[k][i]) / dts[k]))
        .collect();
    let mut acc = Vec::with_capacity(m + 1);
    for w in 0..=m {
        let (v0, t0) = if w == 0 {
            ([0.0; N_JOINTS], 0.0)
        } else {
            (vel[w - 1], dts[w - 1])
        };
        let (v1, t1) = if w == m {
            ([0.0; N_JOINTS], 0.0)
        } else {
            (vel[w], dts[w])
        };
        let span = 0.5 * (t0 + t1);
        acc.push(std::array::from_fn(|i| {
            if span > 0.0 {
                (v1[i] - v0[i]) / span
            } else {
                0.0
            }
        }));
    }
    (vel, acc)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;

    #[test]
    fn a_straight_joint_move_respects_every_limit_and_is_near_time_optimal() {
        let robot = arms::jaco2();
        let n = 101;
        let qs: Vec<Joints> = (0..n)
            .map(|k| {
                let s = k as f64 / (n - 1) as f64;
                std::array::from_fn(|i| robot.home[i] + s * 0.5 * (i as f64 + 1.0) / 6.0)
            })
            .collect();
        let tool: Vec<[f64; 3]> = qs
            .iter()
            .map(|q| robot.fk(q).translation.vector.into())
            .collect();
        let limits = Limits {
            speed_scale: 0.5,
            max_tool_speed_m_s: 10.0,
        };
        let dts = parameterise(&robot, &qs, &tool, &limits);
        let (vel, acc) = joint_kinematics(&qs, &dts);
        #[allow(clippy::needless_range_loop)]
        for v in &vel {
            for i in 0..6 {
                assert!(v[i].abs() <= robot.joints[i].max_velocity * 0.5 * (1.0 + 1e-9));
            }
        }
        #[allow(clippy::needless_range_loop)]
        for a in &acc {
            for i in 0..6 {
                assert!(
                    a[i].abs() <= robot.joints[i].max_acceleration * 0.5 * (1.0 + 1e-6),
                    "{a:?}"
                );
            }
        }
        // Joint 6 moves 0.5 rad at 24 deg/s and 48 deg/s^2: a trapezoid takes d/v + v/a.
        let v6 = robot.joints[5].max_velocity * 0.5;
        let a6 = robot.joints[5].max_acceleration * 0.5;
        let ideal = 0.5 / v6 + v6 / a6;
        let total: f64 = dts.iter().sum();
        assert!(
            total >= ideal * 0.98 && total <= ideal * 1.10,
            "{total} vs {ideal}"
        );
    }
}
