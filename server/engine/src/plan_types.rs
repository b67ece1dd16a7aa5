//! The plain data of planning: what the arm is asked to do ([`Task`]), the planning settings
//! ([`PlanOptions`]), the parts of a task ([`Segment`]), the gripper ([`Gripper`]) and the timed
//! [`Waypoint`]. The planner ([`crate::plan`]) makes them and the validation
//! ([`crate::validate`]) reads them; this module imports neither, so that the two do not import
//! each other. Everything here is re-exported from [`crate::plan`], the path to use.

use crate::robot::Joints;
use nalgebra::{UnitQuaternion, Vector3};

/// What the arm is asked to do. Positions are the tool point in the base frame, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Task {
    /// Pick at one point, place at another, both approached from above.
    PickAndPlace {
        /// Where to grip.
        pick_m: Vector3<f64>,
        /// Where to release.
        place_m: Vector3<f64>,
    },
    /// Move the tool to a point, turning it to point down on the way.
    PointToPoint {
        /// Where to go.
        target_m: Vector3<f64>,
    },
}

/// Planning settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanOptions {
    /// Height above the pick and place points to approach from, m.
    pub hover_m: f64,
    /// Largest distance between Cartesian waypoints, m.
    pub step_m: f64,
    /// Fraction of the joints' velocity and acceleration limits to use.
    pub speed_scale: f64,
    /// Tool speed cap, m/s (ISO 10218 reduced speed: 0.25).
    pub max_tool_speed_m_s: f64,
    /// How far the tool may be from its path and still pass, m.
    pub position_tolerance_m: f64,
    /// How far the approach axis may tilt from vertical during a grasp, rad.
    pub axis_tolerance_rad: f64,
    /// Table height in the base frame, m.
    pub table_z_m: f64,
    /// Clearance the tool and the arm's bodies keep above the table, m.
    pub table_margin_m: f64,
    /// Time to close or open the gripper, s.
    pub gripper_secs: f64,
    /// Largest joint change between neighbouring waypoints before it counts as a branch flip.
    pub max_joint_step_rad: f64,
}

impl Default for PlanOptions {
    fn default() -> Self {
        Self {
            hover_m: 0.10,
            step_m: 0.005,
            speed_scale: 0.10,
            max_tool_speed_m_s: 0.25,
            position_tolerance_m: 1e-3,
            axis_tolerance_rad: 20f64.to_radians(),
            table_z_m: 0.0,
            table_margin_m: 0.005,
            gripper_secs: 0.5,
            max_joint_step_rad: 10f64.to_radians(),
        }
    }
}

/// The part of a task a waypoint belongs to (the interval that ends at it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Segment {
    /// The start pose.
    Start,
    /// From the start to above the pick point.
    Approach,
    /// Down to the pick point.
    DescendToPick,
    /// Closing the gripper.
    Grip,
    /// Up from the pick point.
    RiseFromPick,
    /// Over to above the place point.
    Transfer,
    /// Down to the place point.
    DescendToPlace,
    /// Opening the gripper.
    Release,
    /// Up from the place point.
    RiseFromPlace,
    /// Point-to-point motion.
    Move,
}

impl Segment {
    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            Segment::Start => "start",
            Segment::Approach => "approach",
            Segment::DescendToPick => "descend_to_pick",
            Segment::Grip => "grip",
            Segment::RiseFromPick => "rise_from_pick",
            Segment::Transfer => "transfer",
            Segment::DescendToPlace => "descend_to_place",
            Segment::Release => "release",
            Segment::RiseFromPlace => "rise_from_place",
            Segment::Move => "move",
        }
    }

    /// A verb phrase for reports: "the tool strays ... while it {label}".
    pub fn label(self) -> &'static str {
        match self {
            Segment::Start => "starts",
            Segment::Approach => "approaches the pick point",
            Segment::DescendToPick => "descends to the pick point",
            Segment::Grip => "grips",
            Segment::RiseFromPick => "rises from the pick point",
            Segment::Transfer => "carries to the place point",
            Segment::DescendToPlace => "descends to the place point",
            Segment::Release => "releases",
            Segment::RiseFromPlace => "rises from the place point",
            Segment::Move => "moves to the target",
        }
    }

    /// Where the task's accuracy matters most: the grip and the release.
    pub fn is_task_point(self) -> bool {
        matches!(self, Segment::Grip | Segment::Release)
    }
}

/// Gripper state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gripper {
    /// Open.
    Open,
    /// Closed on the part.
    Closed,
}

/// One timed waypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Time from the plan's start, s.
    pub t_secs: f64,
    /// Commanded actuator angles, rad.
    pub q: Joints,
    /// What the arm actually does: the commands, with stuck joints where they are stuck.
    pub q_actual: Joints,
    /// Where the path wants the tool point, m.
    pub target_position_m: Vector3<f64>,
    /// The intended tool orientation.
    pub target_rotation: UnitQuaternion<f64>,
    /// Whether the approach axis is required here (grasp segments).
    pub axis_required: bool,
    /// Gripper state at this waypoint.
    pub gripper: Gripper,
    /// The segment that ends here.
    pub segment: Segment,
}
