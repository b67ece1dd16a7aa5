//! vlink's eyes: camera sources (simulated, a V4L2 device, a replayed folder or video),
//! AprilTag detection on its own thread, tag pose through OpenCV's PnP, OpenCV's hand-eye
//! solvers, the simulated cell and the bundle format. OpenCV and AprilTag types stay inside this
//! crate; what leaves it is vlink's own types and the engine's.
//!
//! # Conventions
//! - Images are 8-bit grey, row-major, top-left first ([`image::GrayImage`]).
//! - Pixel coordinates: OpenCV's (centre of the top-left pixel at (0, 0)) everywhere except in
//!   [`detect::Detection::corners_px`], which keeps AprilTag's own convention (+0.5) because the
//!   bundle and the `vlink detect` output are defined in it. [`detect::Detection::corners_opencv`]
//!   converts.
//! - Camera frame: OpenCV's optical frame (x right, y down, z forward). Tag frame: AprilTag's
//!   (x right, y down as printed, z into the face); see `vlink_engine::camera`.

#![deny(unsafe_code)]
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod bundle;
pub mod camera_info;
pub mod detect;
pub mod error;
pub mod evaluate;
pub mod handeye;
pub mod image;
pub mod pipeline;
pub mod pose;
pub mod recording;
pub mod sim;
pub mod simulate;
pub mod source;
pub mod tag;

pub use error::VisionError;
