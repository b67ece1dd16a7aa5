//! The two actions vlink uses, as [`ActionSpec`]s with plain results and feedback:
//! control_msgs/FollowJointTrajectory (ROS 1's definition) and kinova_msgs/SetFingersPosition.

use crate::actionlib::ActionSpec;
use crate::msgs::{actionlib_msgs, control_msgs, kinova_msgs, std_msgs};
use crate::stamp::system_time;
use std::time::SystemTime;

/// A FollowJointTrajectory result.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryResult {
    /// control_msgs' code: 0 SUCCESSFUL, -1 INVALID_GOAL, -2 INVALID_JOINTS,
    /// -3 OLD_HEADER_TIMESTAMP, -4 PATH_TOLERANCE_VIOLATED, -5 GOAL_TOLERANCE_VIOLATED.
    /// Kinova's server never fills the result: it is 0 even on abort.
    pub error_code: i32,
    pub error_string: String,
}

impl TrajectoryResult {
    /// The name of `error_code` as control_msgs defines it (`UNKNOWN` for others).
    pub fn error_name(&self) -> &'static str {
        use control_msgs::FollowJointTrajectoryResult as R;
        match self.error_code {
            R::SUCCESSFUL => "SUCCESSFUL",
            R::INVALID_GOAL => "INVALID_GOAL",
            R::INVALID_JOINTS => "INVALID_JOINTS",
            R::OLD_HEADER_TIMESTAMP => "OLD_HEADER_TIMESTAMP",
            R::PATH_TOLERANCE_VIOLATED => "PATH_TOLERANCE_VIOLATED",
            R::GOAL_TOLERANCE_VIOLATED => "GOAL_TOLERANCE_VIOLATED",
            _ => "UNKNOWN",
        }
    }
}

/// A FollowJointTrajectory feedback: where the joints should be and are (Kinova's server sends
/// none; ros_control's sends it at its state rate).
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryFeedback {
    pub stamp: SystemTime,
    pub joint_names: Vec<String>,
    pub desired_rad: Vec<f64>,
    pub actual_rad: Vec<f64>,
    pub error_rad: Vec<f64>,
}

/// control_msgs/FollowJointTrajectory.
pub struct FollowJointTrajectory;

impl ActionSpec for FollowJointTrajectory {
    type ActionGoal = control_msgs::FollowJointTrajectoryActionGoal;
    type ActionResult = control_msgs::FollowJointTrajectoryActionResult;
    type ActionFeedback = control_msgs::FollowJointTrajectoryActionFeedback;
    type Goal = control_msgs::FollowJointTrajectoryGoal;
    type Result = TrajectoryResult;
    type Feedback = TrajectoryFeedback;

    fn goal_message(
        header: std_msgs::Header,
        goal_id: actionlib_msgs::GoalID,
        goal: Self::Goal,
    ) -> Self::ActionGoal {
        control_msgs::FollowJointTrajectoryActionGoal {
            header,
            goal_id,
            goal,
        }
    }

    fn result_parts(msg: Self::ActionResult) -> (actionlib_msgs::GoalStatus, Self::Result) {
        (
            msg.status,
            TrajectoryResult {
                error_code: msg.result.error_code,
                error_string: msg.result.error_string,
            },
        )
    }

    fn feedback_parts(msg: Self::ActionFeedback) -> (actionlib_msgs::GoalStatus, Self::Feedback) {
        let f = msg.feedback;
        (
            msg.status,
            TrajectoryFeedback {
                stamp: system_time(&f.header.stamp),
                joint_names: f.joint_names,
                desired_rad: f.desired.positions,
                actual_rad: f.actual.positions,
                error_rad: f.error.positions,
            },
        )
    }
}

/// Finger positions in the Kinova API's units (0 open; about 6800 closed on a Jaco2's fingers,
/// the driver's `finger_max_turn`, kinova_arm.cpp:510). The joint state reports the same
/// positions in radians: `units * 80 / 6800 * pi / 180` (kinova_arm.cpp:148, :620).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FingerPositions {
    pub finger_units: [f32; 3],
}

impl From<kinova_msgs::FingerPosition> for FingerPositions {
    fn from(f: kinova_msgs::FingerPosition) -> Self {
        Self {
            finger_units: [f.finger1, f.finger2, f.finger3],
        }
    }
}

/// kinova_msgs/SetFingersPosition.
pub struct SetFingersPosition;

impl ActionSpec for SetFingersPosition {
    type ActionGoal = kinova_msgs::SetFingersPositionActionGoal;
    type ActionResult = kinova_msgs::SetFingersPositionActionResult;
    type ActionFeedback = kinova_msgs::SetFingersPositionActionFeedback;
    type Goal = FingerPositions;
    type Result = FingerPositions;
    type Feedback = FingerPositions;

    fn goal_message(
        header: std_msgs::Header,
        goal_id: actionlib_msgs::GoalID,
        goal: Self::Goal,
    ) -> Self::ActionGoal {
        let [finger1, finger2, finger3] = goal.finger_units;
        kinova_msgs::SetFingersPositionActionGoal {
            header,
            goal_id,
            goal: kinova_msgs::SetFingersPositionGoal {
                fingers: kinova_msgs::FingerPosition {
                    finger1,
                    finger2,
                    finger3,
                },
            },
        }
    }

    fn result_parts(msg: Self::ActionResult) -> (actionlib_msgs::GoalStatus, Self::Result) {
        (msg.status, msg.result.fingers.into())
    }

    fn feedback_parts(msg: Self::ActionFeedback) -> (actionlib_msgs::GoalStatus, Self::Feedback) {
        (msg.status, msg.feedback.fingers.into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_codes_are_named() {
        let r = |error_code| TrajectoryResult {
            error_code,
            error_string: String::new(),
        };
        assert_eq!(r(0).error_name(), "SUCCESSFUL");
        assert_eq!(r(-4).error_name(), "PATH_TOLERANCE_VIOLATED");
        assert_eq!(r(-5).error_name(), "GOAL_TOLERANCE_VIOLATED");
        assert_eq!(r(7).error_name(), "UNKNOWN");
    }
}
