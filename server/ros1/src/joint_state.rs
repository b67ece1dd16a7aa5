//! sensor_msgs/JointState picked by joint name.
//!
//! kinova-ros publishes `out/joint_state` with the arm joints `<robot>_joint_1..6`, then
//! `<robot>_joint_finger_1..3` and `<robot>_joint_finger_tip_1..3` (always 0): 12 names for a
//! j2n6s300 (kinova_driver/src/kinova_arm.cpp:151-163, :588-627). Positions are radians
//! (degrees * pi / 180, :594-606), fingers radians too (:620-622). Nothing here relies on that
//! order: every joint is found by its name.

use crate::msgs::sensor_msgs;
use crate::stamp::system_time;
use std::time::{Instant, SystemTime};

/// One joint state accepted from the driver.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSample {
    /// Our count of accepted samples since `connect` (1 for the first), across reconnections.
    pub seq: u64,
    /// The connection epoch in which the sample arrived.
    pub epoch: u64,
    /// The message's `header.seq` (publisher-side; roscpp fills it).
    pub header_seq: u32,
    /// The message's `header.stamp`, on the driver's wall clock.
    pub stamp: SystemTime,
    /// When this process received it.
    pub received_at: Instant,
    /// The arm joints in the configured order, radians as the driver gives them (actuator
    /// angles, multi-turn for continuous joints).
    pub positions_rad: Vec<f64>,
    /// The arm joints' velocities, when the message has them for every arm joint.
    pub velocities_rad_s: Option<Vec<f64>>,
    /// The arm joints' efforts (N m for revolute joints), when the message has them.
    pub efforts_nm: Option<Vec<f64>>,
    /// The configured finger joints, radians, when the message has them all.
    pub fingers_rad: Option<Vec<f64>>,
}

/// Why a joint state message was not accepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JointStateProblem {
    #[error("joint state lacks joint {missing:?} (it names {present:?})")]
    MissingJoint {
        missing: String,
        present: Vec<String>,
    },
    #[error("joint state names {names} joints but has {positions} positions")]
    ShortPositions { names: usize, positions: usize },
    #[error("joint state position of {joint:?} is not finite ({value})")]
    NotFinite { joint: String, value: f64 },
}

/// The values at `index` (each wanted joint's place in the message) of `values`, if every one
/// is there and finite.
fn at(values: &[f64], index: &[usize]) -> Option<Vec<f64>> {
    index
        .iter()
        .map(|&i| values.get(i).copied().filter(|v| v.is_finite()))
        .collect()
}

/// Names listed in a refusal at most (a hostile message may carry any number).
const NAMES_SHOWN: usize = 12;

/// Picks the arm joints (all required) and the fingers (optional) out of `msg` by name.
pub fn pick(
    msg: &sensor_msgs::JointState,
    arm_joints: &[String],
    finger_joints: &[String],
    seq: u64,
    epoch: u64,
    received_at: Instant,
) -> Result<JointSample, JointStateProblem> {
    if msg.position.len() < msg.name.len() {
        return Err(JointStateProblem::ShortPositions {
            names: msg.name.len(),
            positions: msg.position.len(),
        });
    }
    // Each wanted joint's place in the message, found once (the first of a repeated name).
    let place = |joint: &String| msg.name.iter().position(|n| n == joint);
    let mut arm = Vec::with_capacity(arm_joints.len());
    let mut positions_rad = Vec::with_capacity(arm_joints.len());
    for joint in arm_joints {
        let Some(i) = place(joint) else {
            return Err(JointStateProblem::MissingJoint {
                missing: joint.clone(),
                present: msg.name.iter().take(NAMES_SHOWN).cloned().collect(),
            });
        };
        let value = msg.position[i];
        if !value.is_finite() {
            return Err(JointStateProblem::NotFinite {
                joint: joint.clone(),
                value,
            });
        }
        arm.push(i);
        positions_rad.push(value);
    }
    let fingers: Option<Vec<usize>> = (!finger_joints.is_empty())
        .then(|| finger_joints.iter().map(place).collect())
        .flatten();
    Ok(JointSample {
        seq,
        epoch,
        header_seq: msg.header.seq,
        stamp: system_time(&msg.header.stamp),
        received_at,
        positions_rad,
        velocities_rad_s: at(&msg.velocity, &arm),
        efforts_nm: at(&msg.effort, &arm),
        fingers_rad: fingers.and_then(|f| at(&msg.position, &f)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn joints_are_picked_by_name_not_position() {
        let msg = sensor_msgs::JointState {
            name: names(&["f1", "b", "tip", "a"]),
            position: vec![0.5, 2.0, 0.0, 1.0],
            velocity: vec![0.0, 0.2, 0.0, 0.1],
            effort: vec![],
            ..Default::default()
        };
        let s = pick(
            &msg,
            &names(&["a", "b"]),
            &names(&["f1"]),
            7,
            2,
            Instant::now(),
        )
        .unwrap();
        assert_eq!(s.positions_rad, vec![1.0, 2.0]);
        assert_eq!(s.velocities_rad_s, Some(vec![0.1, 0.2]));
        assert_eq!(s.efforts_nm, None, "an empty effort array is no effort");
        assert_eq!(s.fingers_rad, Some(vec![0.5]));
        assert_eq!((s.seq, s.epoch), (7, 2));
    }

    #[test]
    fn a_missing_arm_joint_is_refused_with_its_name() {
        let msg = sensor_msgs::JointState {
            name: names(&["a"]),
            position: vec![1.0],
            ..Default::default()
        };
        let e = pick(&msg, &names(&["a", "b"]), &[], 1, 1, Instant::now()).unwrap_err();
        assert_eq!(
            e.to_string(),
            "joint state lacks joint \"b\" (it names [\"a\"])"
        );
        // Missing fingers are not an error: fingers_rad is None.
        let s = pick(&msg, &names(&["a"]), &names(&["f1"]), 1, 1, Instant::now()).unwrap();
        assert_eq!(s.fingers_rad, None);
    }

    #[test]
    fn short_or_non_finite_positions_are_refused() {
        let msg = sensor_msgs::JointState {
            name: names(&["a", "b"]),
            position: vec![1.0],
            ..Default::default()
        };
        assert_eq!(
            pick(&msg, &names(&["a"]), &[], 1, 1, Instant::now()),
            Err(JointStateProblem::ShortPositions {
                names: 2,
                positions: 1
            })
        );
        let msg = sensor_msgs::JointState {
            name: names(&["a"]),
            position: vec![f64::NAN],
            ..Default::default()
        };
        assert!(matches!(
            pick(&msg, &names(&["a"]), &[], 1, 1, Instant::now()),
            Err(JointStateProblem::NotFinite { .. })
        ));
    }

    #[test]
    fn hostile_values_and_names_do_not_pass_as_readings() {
        // Velocities with a NaN, efforts too short, a joint named twice, a flood of names.
        let mut name = names(&["a", "b", "a"]);
        name.extend((0..10_000).map(|i| format!("junk{i}")));
        let mut position = vec![1.0, 2.0, 9.0];
        position.resize(name.len(), 0.0);
        let msg = sensor_msgs::JointState {
            name,
            position,
            velocity: vec![0.1, f64::NAN, 0.0],
            effort: vec![1.0],
            ..Default::default()
        };
        let s = pick(&msg, &names(&["a", "b"]), &[], 1, 1, Instant::now()).expect("a sample");
        // The first of a repeated name; no velocity or effort that is not a number or missing.
        assert_eq!(s.positions_rad, vec![1.0, 2.0]);
        assert_eq!(s.velocities_rad_s, None);
        assert_eq!(s.efforts_nm, None);
        assert_eq!(s.fingers_rad, None);
        // A refusal names a few of the names, not ten thousand.
        let e = pick(&msg, &names(&["c"]), &[], 1, 1, Instant::now()).expect_err("refused");
        match &e {
            JointStateProblem::MissingJoint { present, .. } => {
                assert_eq!(present.len(), NAMES_SHOWN)
            }
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().len() < 400, "{e}");
    }
}
