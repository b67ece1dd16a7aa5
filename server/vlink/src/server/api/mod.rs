//! The HTTP API, one module per resource. A handler checks the role, parses the body into a
//! typed request, calls the engine off the async runtime when it computes, calls one method of
//! the workflow (which owns every phase change), stores and audits, and answers.

pub mod answers;
pub mod calibration;
pub mod calibration_run;
mod common;
pub mod estop;
pub mod events;
pub mod faults;
pub mod look;
pub mod plans;
pub mod recordings;
pub mod recovery;
pub mod session;
pub mod system;
pub mod users;
pub mod verify;

pub use self::{
    calibration::*, estop::*, events::*, faults::*, plans::*, recordings::*, recovery::*,
    session::*, system::*, users::*,
};
