//! Cartesian planning: point-to-point and pick-and-place as straight tool segments with
//! waypoints at most `step_m` apart, IK seeded along the path, timed within the limits, and
//! validated. A fault gives three plans side by side (the paper's Fig. 6): the healthy arm, the
//! arm with the joint stuck but the controller unaware, and the plan adapted to the lock.
//!
//! Pick-and-place: from the start to above the pick point (hover height), down, grip, up, over
//! to above the place point, down, release, up. The grasp is top-down: the tool's approach axis
//! points along base -z within `axis_tolerance_rad` while it descends, grips, rises and releases;
//! in transit the axis is pursued but not required.
//!
//! The planner is split by concept; every public item is re-exported here, so `crate::plan::X`
//! stays the path to use:
//! - `segments`: [`plan`] itself (the request's checks and bounds, the straight Cartesian
//!   segments, the joint-space transit, the timing) and the [`Plan`] and [`PlanError`] it returns.
//! - `comparison`: [`compare`], the paper's three plans, and [`Plan::run_on`].
//! - `offer`: [`nearest_valid_task`] and [`compare_with_offer`], the nearby task offered when the
//!   adapted plan fails.
//! - The plain data ([`Task`], [`PlanOptions`], [`Segment`], [`Gripper`], [`Waypoint`]) lives in
//!   `crate::plan_types`, which [`crate::validate`] reads without importing the planner.

mod comparison;
mod offer;
mod segments;

pub use crate::plan_types::{Gripper, PlanOptions, Segment, Task, Waypoint};
pub use comparison::{compare, PlanComparison};
pub use offer::{
    compare_with_offer, nearest_valid_task, NearbyTask, OFFER_MARGIN_MM, OFFER_MAX_MOVE_M,
    OFFER_SEARCH_LIMIT_M,
};
pub use segments::{
    plan, Plan, PlanError, MAX_STEP_M, MAX_WAYPOINTS_PER_SEGMENT, MIN_SPEED_SCALE, MIN_STEP_M,
};
