//! vlink's ROS 1 client layer: a Kinova Jaco2 (or any FollowJointTrajectory arm) and a camera
//! through their ROS 1 drivers, spoken natively (XML-RPC + TCPROS through roslibrust, no ROS
//! installation), as a plain async API. See README.md for the interfaces and where kinova-ros
//! confirms each.

pub mod msgs;

mod actionlib;
mod actions;
mod camera;
mod error;
mod goal;
mod image;
mod joint_state;
mod link;
mod session;
mod stamp;
mod trajectory;

pub use actionlib::{ActionClient, ActionSettings, ActionSpec};
pub use actions::{
    FingerPositions, FollowJointTrajectory, SetFingersPosition, TrajectoryFeedback,
    TrajectoryResult,
};
pub use camera::{CameraConfig, RosCamera};
pub use error::LinkError;
pub use goal::{GoalHandle, GoalState, StatusCode};
pub use image::{to_gray, CameraIntrinsics, CompressedFrame, GrayFrame, ImageError};
pub use joint_state::{JointSample, JointStateProblem};
pub use link::{FingerGoal, KinovaLink, LinkConfig, ServiceOutcome, StopReport, TrajectoryGoal};
pub use session::{Connection, LinkState};
pub use trajectory::{velocities_rad_s, TrajectoryError, VelocityConvention};
