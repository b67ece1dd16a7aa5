//! Joint trajectories for FollowJointTrajectory: checks, per-point velocities, the message.
//!
//! Two drivers read a point's `velocities` differently, so the velocities computed for a plan
//! that gives none depend on who executes it:
//!
//! * Kinova's `JointTrajectoryController` (kinova_driver/src/kinova_joint_trajectory_controller.cpp
//!   :162-171 and :196-225) drives joint *velocities* open loop: every 10 ms it sends point `i`'s
//!   velocities (converted to deg/s) until `time_from_start[i]` has passed, then moves on to point
//!   `i + 1`. Point `i`'s velocity is therefore held over the segment that *ends* at point `i`, and
//!   the arm reaches `q[i]` only if it is `(q[i] - q[i-1]) / (t[i] - t[i-1])`:
//!   [`VelocityConvention::SegmentVelocity`]. It reads the velocities by index (`velocities[0]`
//!   is joint 1 whatever `joint_names` says) and indexes an empty `velocities` out of bounds, so
//!   the points are always sent with velocities, in the driver's joint order.
//! * ros_control's joint_trajectory_controller (a UR, most other arms) reads them as the
//!   instantaneous velocity *at* the waypoint and interpolates splines between waypoints:
//!   [`VelocityConvention::Waypoint`], zero at both ends, the mean of the neighbouring segment
//!   slopes inside (zero where they change sign, so the spline does not overshoot a turn).

use crate::msgs::{std_msgs, trajectory_msgs};
use crate::stamp::ros_duration;

/// How a driver reads a trajectory point's `velocities` (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VelocityConvention {
    /// Kinova's controller: point `i`'s velocity is held from `t[i-1]` to `t[i]`.
    SegmentVelocity,
    /// ros_control: the instantaneous velocity at the waypoint, splines in between.
    Waypoint,
}

/// What is wrong with a trajectory handed to `execute`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("the trajectory has no points")]
    Empty,
    #[error("{times} times_s but {positions} position rows")]
    PositionRows { times: usize, positions: usize },
    #[error("{times} times_s but {velocities} velocity rows")]
    VelocityRows { times: usize, velocities: usize },
    #[error("point {point} has {got} {what}, the arm has {joints} joints")]
    JointCount {
        point: usize,
        what: &'static str,
        got: usize,
        joints: usize,
    },
    #[error("point {point}: {what} is not finite")]
    NotFinite { point: usize, what: &'static str },
    #[error("times_s[0] = {0} s is negative")]
    NegativeStart(f64),
    #[error("times_s must increase strictly: times_s[{point}] = {time_s} s after {previous_s} s")]
    NotIncreasing {
        point: usize,
        time_s: f64,
        previous_s: f64,
    },
    #[error(
        "the first point is at {0} s, not 0 s: its segment velocity needs the arm's current \
         position and no joint state has arrived"
    )]
    NoStartPosition(f64),
}

/// Checks the shape and numbers of a trajectory of `joints` joints.
pub fn check(
    joints: usize,
    times_s: &[f64],
    positions_rad: &[Vec<f64>],
    velocities_rad_s: Option<&[Vec<f64>]>,
) -> Result<(), TrajectoryError> {
    if times_s.is_empty() {
        return Err(TrajectoryError::Empty);
    }
    if positions_rad.len() != times_s.len() {
        return Err(TrajectoryError::PositionRows {
            times: times_s.len(),
            positions: positions_rad.len(),
        });
    }
    if let Some(v) = velocities_rad_s {
        if v.len() != times_s.len() {
            return Err(TrajectoryError::VelocityRows {
                times: times_s.len(),
                velocities: v.len(),
            });
        }
    }
    for (i, &t) in times_s.iter().enumerate() {
        if !t.is_finite() {
            return Err(TrajectoryError::NotFinite {
                point: i,
                what: "times_s",
            });
        }
        if i == 0 && t < 0.0 {
            return Err(TrajectoryError::NegativeStart(t));
        }
        if i > 0 && t <= times_s[i - 1] {
            return Err(TrajectoryError::NotIncreasing {
                point: i,
                time_s: t,
                previous_s: times_s[i - 1],
            });
        }
    }
    let rows = [
        ("positions_rad", Some(positions_rad)),
        ("velocities_rad_s", velocities_rad_s),
    ];
    for (what, rows) in rows {
        for (i, row) in rows.into_iter().flatten().enumerate() {
            if row.len() != joints {
                return Err(TrajectoryError::JointCount {
                    point: i,
                    what,
                    got: row.len(),
                    joints,
                });
            }
            if row.iter().any(|x| !x.is_finite()) {
                return Err(TrajectoryError::NotFinite { point: i, what });
            }
        }
    }
    Ok(())
}

/// Velocities for every point of a checked trajectory, by `convention`.
///
/// `start_rad` (the arm's current position) is needed only for
/// [`VelocityConvention::SegmentVelocity`] when the first point is later than 0 s; a first point
/// at 0 s (the usual start-where-you-are point) gets zero velocity.
pub fn velocities_rad_s(
    convention: VelocityConvention,
    times_s: &[f64],
    positions_rad: &[Vec<f64>],
    start_rad: Option<&[f64]>,
) -> Result<Vec<Vec<f64>>, TrajectoryError> {
    let n = times_s.len();
    let joints = positions_rad.first().map_or(0, Vec::len);
    let slope = |a: &[f64], b: &[f64], dt: f64| -> Vec<f64> {
        a.iter().zip(b).map(|(qa, qb)| (qb - qa) / dt).collect()
    };
    match convention {
        VelocityConvention::SegmentVelocity => {
            let mut out = Vec::with_capacity(n);
            if times_s[0] > 0.0 {
                let start = start_rad.ok_or(TrajectoryError::NoStartPosition(times_s[0]))?;
                out.push(slope(start, &positions_rad[0], times_s[0]));
            } else {
                out.push(vec![0.0; joints]);
            }
            for i in 1..n {
                out.push(slope(
                    &positions_rad[i - 1],
                    &positions_rad[i],
                    times_s[i] - times_s[i - 1],
                ));
            }
            Ok(out)
        }
        VelocityConvention::Waypoint => {
            let mut out = vec![vec![0.0; joints]; n];
            for i in 1..n.saturating_sub(1) {
                let before = slope(
                    &positions_rad[i - 1],
                    &positions_rad[i],
                    times_s[i] - times_s[i - 1],
                );
                let after = slope(
                    &positions_rad[i],
                    &positions_rad[i + 1],
                    times_s[i + 1] - times_s[i],
                );
                for j in 0..joints {
                    out[i][j] = if before[j] * after[j] > 0.0 {
                        0.5 * (before[j] + after[j])
                    } else {
                        0.0
                    };
                }
            }
            Ok(out)
        }
    }
}

/// The `trajectory_msgs/JointTrajectory` of a checked trajectory, joints in `joint_names`' order.
/// The header stamp is zero: "start now" for ros_control; Kinova's server ignores it.
pub fn message(
    joint_names: &[String],
    times_s: &[f64],
    positions_rad: &[Vec<f64>],
    velocities_rad_s: &[Vec<f64>],
) -> trajectory_msgs::JointTrajectory {
    trajectory_msgs::JointTrajectory {
        header: std_msgs::Header::default(),
        joint_names: joint_names.to_vec(),
        points: times_s
            .iter()
            .zip(positions_rad)
            .zip(velocities_rad_s)
            .map(|((&t, q), v)| trajectory_msgs::JointTrajectoryPoint {
                positions: q.clone(),
                velocities: v.clone(),
                accelerations: Vec::new(),
                effort: Vec::new(),
                time_from_start: ros_duration(t),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(r: &[&[f64]]) -> Vec<Vec<f64>> {
        r.iter().map(|x| x.to_vec()).collect()
    }

    #[test]
    fn segment_velocities_integrate_back_to_every_point() {
        // Kinova's controller holds v[i] from t[i-1] to t[i]: integrating it must land on q[i].
        let t = [0.0, 0.5, 1.25, 2.0];
        let q = rows(&[&[0.1, -0.2], &[0.3, -0.2], &[0.15, 0.4], &[0.15, 0.4]]);
        let v = velocities_rad_s(VelocityConvention::SegmentVelocity, &t, &q, None).unwrap();
        assert_eq!(v[0], vec![0.0, 0.0]);
        let mut x = q[0].clone();
        for i in 1..t.len() {
            for j in 0..2 {
                x[j] += v[i][j] * (t[i] - t[i - 1]);
                assert!((x[j] - q[i][j]).abs() < 1e-12, "point {i} joint {j}");
            }
        }
        assert!((v[1][0] - 0.4).abs() < 1e-12);
        assert!((v[2][1] - 0.8).abs() < 1e-12);
        assert_eq!(v[3], vec![0.0, 0.0]);
    }

    #[test]
    fn a_late_first_point_needs_the_start_position() {
        let t = [0.5, 1.0];
        let q = rows(&[&[1.0], &[2.0]]);
        assert_eq!(
            velocities_rad_s(VelocityConvention::SegmentVelocity, &t, &q, None),
            Err(TrajectoryError::NoStartPosition(0.5))
        );
        let v =
            velocities_rad_s(VelocityConvention::SegmentVelocity, &t, &q, Some(&[0.75])).unwrap();
        assert!((v[0][0] - 0.5).abs() < 1e-12, "{v:?}");
        assert!((v[1][0] - 2.0).abs() < 1e-12, "{v:?}");
    }

    #[test]
    fn waypoint_velocities_are_zero_at_the_ends_and_at_turns() {
        let t = [0.0, 1.0, 2.0, 3.0, 4.0];
        let q = rows(&[&[0.0], &[1.0], &[3.0], &[2.0], &[2.0]]);
        let v = velocities_rad_s(VelocityConvention::Waypoint, &t, &q, None).unwrap();
        let v: Vec<f64> = v.into_iter().map(|r| r[0]).collect();
        assert_eq!(v, vec![0.0, 1.5, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn checks_name_the_problem() {
        let q = rows(&[&[0.0; 6], &[0.0; 6]]);
        assert_eq!(check(6, &[], &[], None), Err(TrajectoryError::Empty));
        assert_eq!(
            check(6, &[0.0, 0.0], &q, None),
            Err(TrajectoryError::NotIncreasing {
                point: 1,
                time_s: 0.0,
                previous_s: 0.0
            })
        );
        assert_eq!(
            check(7, &[0.0, 1.0], &q, None),
            Err(TrajectoryError::JointCount {
                point: 0,
                what: "positions_rad",
                got: 6,
                joints: 7
            })
        );
        let bad = rows(&[&[0.0; 6], &[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]]);
        assert_eq!(
            check(6, &[0.0, 1.0], &bad, None),
            Err(TrajectoryError::NotFinite {
                point: 1,
                what: "positions_rad"
            })
        );
        assert_eq!(
            check(6, &[-0.1, 1.0], &q, None),
            Err(TrajectoryError::NegativeStart(-0.1))
        );
        assert!(check(6, &[0.0, 1.0], &q, Some(&q)).is_ok());
        let e = check(6, &[0.0, 1.0], &q, Some(&q[..1])).unwrap_err();
        assert_eq!(e.to_string(), "2 times_s but 1 velocity rows");
    }

    #[test]
    fn the_message_keeps_the_given_joint_order_and_times() {
        let names: Vec<String> = (1..=2).map(|i| format!("j2n6s300_joint_{i}")).collect();
        let m = message(
            &names,
            &[0.0, 1.5],
            &rows(&[&[0.1, 0.2], &[0.3, 0.4]]),
            &rows(&[&[0.0, 0.0], &[0.1, 0.2]]),
        );
        assert_eq!(m.joint_names, names);
        assert_eq!(m.points[1].positions, vec![0.3, 0.4]);
        assert_eq!(m.points[1].velocities, vec![0.1, 0.2]);
        assert_eq!(
            (
                m.points[1].time_from_start.sec,
                m.points[1].time_from_start.nsec
            ),
            (1, 500_000_000)
        );
    }
}
