//! Accuracy of the whole chain on the simulated cell, measured against the truth the pipeline
//! never sees: calibrate from simulated samples, then recover locked joints across their range.

use crate::detect::TagDetector;
use crate::error::VisionError;
use crate::handeye::{calibrate, Calibration};
use crate::pipeline::{self, default_prior, FaultKind, Tracker};
use crate::sim::SimCell;
use crate::simulate::{calibration_frames, recovery_frames_in, SimFault};
use std::time::Instant;
use vlink_engine::recover::Cell;
use vlink_engine::robot::wrap_pi;

/// How far a calibration is from the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEyeAccuracy {
    /// Camera position error, m.
    pub camera_m: f64,
    /// Camera rotation error, rad.
    pub camera_rad: f64,
    /// Tag position error, m.
    pub tag_m: f64,
    /// Tag rotation error, rad.
    pub tag_rad: f64,
}

/// Calibrates the cell from `poses` simulated samples and measures it against the truth.
pub fn calibrate_cell(
    cell: &SimCell,
    detector: &TagDetector,
    poses: usize,
    seed: u64,
    refine_intrinsics: bool,
) -> Result<(Calibration, HandEyeAccuracy), VisionError> {
    let k = cell.nominal.intrinsics;
    let frames = calibration_frames(cell, poses, seed);
    let observed: Vec<_> = frames
        .iter()
        .map(|f| {
            Tracker::new(
                detector,
                k,
                cell.config.tag_id,
                cell.config.tag_size_m,
                None,
            )
            .observe(&f.image, &f.q_reading, f.t_secs)
        })
        .collect::<Result<_, _>>()?;
    let samples = pipeline::samples(&observed);
    let prior = default_prior(&k);
    let cal = calibrate(
        &cell.robot,
        &samples,
        &k,
        cell.config.tag_size_m,
        refine_intrinsics.then_some(&prior),
        &[],
    )?;
    let t = cell.truth().hand_eye;
    let acc = HandEyeAccuracy {
        camera_m: (cal.hand_eye.base_from_camera.translation.vector
            - t.base_from_camera.translation.vector)
            .norm(),
        camera_rad: cal
            .hand_eye
            .base_from_camera
            .rotation
            .angle_to(&t.base_from_camera.rotation),
        tag_m: (cal.hand_eye.tool_from_tag.translation.vector - t.tool_from_tag.translation.vector)
            .norm(),
        tag_rad: cal
            .hand_eye
            .tool_from_tag
            .rotation
            .angle_to(&t.tool_from_tag.rotation),
    };
    Ok((cal, acc))
}

/// One recovery trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// 0-based joint.
    pub joint: usize,
    /// True locked angle, rad.
    pub true_angle: f64,
    /// Estimate, rad (NaN when none).
    pub estimate: f64,
    /// Half-width of the 95 % interval, rad.
    pub ci95: f64,
    /// Frames used.
    pub frames_used: usize,
    /// Whether the ranking put the true joint first.
    pub ranked_first: bool,
    /// The paper's per-frame eq. 6 averaged, rad (NaN when none).
    pub virtual_link_mean: f64,
    /// Time from the frames to the answer, s.
    pub secs: f64,
    /// Why there is no estimate.
    pub failure: Option<String>,
}

impl Trial {
    /// |estimate - truth|, rad (wrapped).
    pub fn error(&self) -> f64 {
        wrap_pi(self.estimate - self.true_angle).abs()
    }
}

/// Recovers `joint` locked at `angle` with `frames` frames spread over `configs` configurations
/// of the arm (see [`recovery_frames_in`]).
pub fn trial(
    cell: &SimCell,
    detector: &TagDetector,
    cal: &Calibration,
    (joint, angle): (usize, f64),
    (frames, configs): (usize, usize),
    seed: u64,
) -> Result<Trial, VisionError> {
    let pc = Cell {
        hand_eye: cal.hand_eye,
        intrinsics: cal.intrinsics,
        tag_size_m: cell.config.tag_size_m,
        uncertainty: cal.uncertainty.clone(),
        layout: cell.layout().to_vec(),
        view_error_px: cal.residuals.rms_px,
    };
    let sim = recovery_frames_in(
        cell,
        &SimFault::Locked(vec![(joint, angle)]),
        (frames, configs),
        seed,
        detector,
        Some(&pc),
    )?;
    let start = Instant::now();
    let mut tracker = Tracker::new(
        detector,
        cal.intrinsics,
        cell.config.tag_id,
        cell.config.tag_size_m,
        None,
    )
    .with_cube(cell.cube_ids());
    let observed: Vec<_> = sim
        .iter()
        .map(|f| tracker.observe(&f.image, &f.q_reading, f.t_secs))
        .collect::<Result<_, _>>()?;
    let mut t = Trial {
        joint,
        true_angle: angle,
        estimate: f64::NAN,
        ci95: f64::NAN,
        frames_used: 0,
        ranked_first: false,
        virtual_link_mean: f64::NAN,
        secs: 0.0,
        failure: None,
    };
    match pipeline::recover(
        &cell.robot,
        &pc,
        &observed,
        &[joint],
        FaultKind::Locked,
        0.05f64.to_radians(),
    ) {
        Ok(r) => {
            t.estimate = r.fit.params[0];
            t.ci95 = r.fit.ci95[0];
            t.frames_used = r.fit.frames_used;
            t.ranked_first = r.ranking.first().is_some_and(|h| h.joint == joint);
            if !r.virtual_link.is_empty() {
                let (s, c) = r
                    .virtual_link
                    .iter()
                    .fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
                t.virtual_link_mean = f64::atan2(s, c);
            }
        }
        Err(e) => t.failure = Some(e.to_string()),
    }
    t.secs = start.elapsed().as_secs_f64();
    Ok(t)
}

/// The angles a benchmark tries for a joint: 7 across home +- 45 deg (joints 1-3) or +- 90 deg
/// (the wrist), within the limits.
pub fn trial_angles(cell: &SimCell, joint: usize, count: usize) -> Vec<f64> {
    let home = cell.robot.home[joint];
    let half = if joint < 3 { 45f64 } else { 90.0 }.to_radians();
    let (lo, hi) = cell.robot.joints[joint]
        .limits
        .unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
    (0..count)
        .map(|k| {
            let a = home - half + 2.0 * half * k as f64 / (count.max(2) - 1) as f64;
            a.clamp(lo + 0.01, hi - 0.01)
        })
        .collect()
}
