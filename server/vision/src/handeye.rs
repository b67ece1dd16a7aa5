//! Eye-to-hand calibration with OpenCV's solvers side by side, each refined on the pixels by the
//! engine, and the one that explains the samples best chosen.
//!
//! Mappings (camera fixed near the base, tag on the tool):
//! - `calibrateHandEye` (Tsai, Park, Horaud, Andreff, Daniilidis) solves AX = XB for an eye on the
//!   hand. Fed the *inverted* robot poses (`tool_from_base`) and `camera_from_tag`, its
//!   "cam2gripper" is `base_from_camera`; `tool_from_tag` then follows from the samples.
//! - `calibrateRobotWorldHandEye` (Shah, Li) solves AX = ZB with A = "world to camera", B = "base
//!   to gripper". Here the tag plays the camera on the hand and our camera the static world:
//!   A = `tag_from_camera`, B = `tool_from_base`, so X = `camera_from_base` and Z = `tag_from_tool`.
//!
//! The tests check both mappings against a known cell.

use crate::error::VisionError;
use crate::pose::{rotation_from_mat, vec3_from_mat};
use nalgebra::{Isometry3, Translation3};
use opencv::core::{Mat, Vector};
use vlink_engine::camera::Intrinsics;
use vlink_engine::handeye::{self, HandEye, IntrinsicsPrior, Residuals, Sample, Uncertainty};
use vlink_engine::Robot;

/// The solvers vlink runs.
pub const METHODS: [&str; 7] = [
    "tsai",
    "park",
    "horaud",
    "andreff",
    "daniilidis",
    "shah",
    "li",
];

/// One method's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodResult {
    /// Method name.
    pub method: String,
    /// OpenCV's closed-form answer, or why there is none.
    pub closed_form: Result<HandEye, String>,
    /// Its residuals against the samples (when it answered).
    pub closed_form_residuals: Option<Residuals>,
    /// The pixel refinement started from it.
    pub refined: Option<HandEye>,
    /// The refinement's residuals.
    pub refined_residuals: Option<Residuals>,
    /// The intrinsics the refinement ended with.
    pub refined_intrinsics: Option<Intrinsics>,
    /// The refinement's uncertainty.
    pub refined_uncertainty: Option<Uncertainty>,
    /// A warning about this method's answer (OpenCV 4.6's Tsai, for one).
    pub warning: Option<String>,
}

/// All methods and the choice.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// One entry per method, in [`METHODS`] order (or only the one asked for).
    pub methods: Vec<MethodResult>,
    /// The method chosen: the lowest refined RMS reprojection error.
    pub chosen: String,
    /// Its calibration.
    pub hand_eye: HandEye,
    /// Its intrinsics (refined when a prior was given).
    pub intrinsics: Intrinsics,
    /// Its residuals.
    pub residuals: Residuals,
    /// Its uncertainty (from the pixel refinement).
    pub uncertainty: Option<Uncertainty>,
}

fn mats(ts: &[Isometry3<f64>]) -> Result<(Vector<Mat>, Vector<Mat>), VisionError> {
    let mut rs = Vector::<Mat>::new();
    let mut tv = Vector::<Mat>::new();
    for t in ts {
        let r = t.rotation.to_rotation_matrix().into_inner();
        let rm = Mat::from_slice_2d(&[
            [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
            [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
            [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
        ])?;
        let p = t.translation.vector;
        let tm = Mat::from_slice_2d(&[[p.x], [p.y], [p.z]])?;
        rs.push(rm);
        tv.push(tm);
    }
    Ok((rs, tv))
}

fn iso(r: &Mat, t: &Mat) -> Result<Isometry3<f64>, VisionError> {
    Ok(Isometry3::from_parts(
        Translation3::from(vec3_from_mat(t)?),
        rotation_from_mat(r)?,
    ))
}

fn finite(t: &Isometry3<f64>) -> bool {
    t.translation.vector.iter().all(|v| v.is_finite())
        && t.rotation.coords.iter().all(|v| v.is_finite())
}

/// OpenCV's closed-form answer for one method.
pub fn closed_form(
    robot: &Robot,
    samples: &[Sample],
    method: &str,
) -> Result<HandEye, VisionError> {
    let tool_from_base: Vec<Isometry3<f64>> =
        samples.iter().map(|s| robot.fk(&s.q).inverse()).collect();
    let camera_from_tag: Vec<Isometry3<f64>> = samples.iter().map(|s| s.camera_from_tag).collect();
    let he = match method {
        "tsai" | "park" | "horaud" | "andreff" | "daniilidis" => {
            use opencv::calib3d::HandEyeCalibrationMethod as M;
            let m = match method {
                "tsai" => M::CALIB_HAND_EYE_TSAI,
                "park" => M::CALIB_HAND_EYE_PARK,
                "horaud" => M::CALIB_HAND_EYE_HORAUD,
                "andreff" => M::CALIB_HAND_EYE_ANDREFF,
                _ => M::CALIB_HAND_EYE_DANIILIDIS,
            };
            let (rg, tg) = mats(&tool_from_base)?;
            let (rt, tt) = mats(&camera_from_tag)?;
            let (mut r, mut t) = (Mat::default(), Mat::default());
            opencv::calib3d::calibrate_hand_eye(&rg, &tg, &rt, &tt, &mut r, &mut t, m)?;
            let base_from_camera = iso(&r, &t)?;
            HandEye {
                base_from_camera,
                tool_from_tag: handeye::tool_from_tag_given_camera(
                    robot,
                    samples,
                    &base_from_camera,
                ),
            }
        }
        "shah" | "li" => {
            use opencv::calib3d::RobotWorldHandEyeCalibrationMethod as M;
            let m = if method == "shah" {
                M::CALIB_ROBOT_WORLD_HAND_EYE_SHAH
            } else {
                M::CALIB_ROBOT_WORLD_HAND_EYE_LI
            };
            let tag_from_camera: Vec<Isometry3<f64>> =
                camera_from_tag.iter().map(|t| t.inverse()).collect();
            let (ra, ta) = mats(&tag_from_camera)?;
            let (rb, tb) = mats(&tool_from_base)?;
            let (mut rx, mut tx, mut rz, mut tz) = (
                Mat::default(),
                Mat::default(),
                Mat::default(),
                Mat::default(),
            );
            opencv::calib3d::calibrate_robot_world_hand_eye(
                &ra, &ta, &rb, &tb, &mut rx, &mut tx, &mut rz, &mut tz, m,
            )?;
            HandEye {
                base_from_camera: iso(&rx, &tx)?.inverse(),
                tool_from_tag: iso(&rz, &tz)?.inverse(),
            }
        }
        other => {
            return Err(VisionError::Calibration(format!(
                "unknown method '{other}'; known: {}",
                METHODS.join(", ")
            )))
        }
    };
    if !finite(&he.base_from_camera) || !finite(&he.tool_from_tag) {
        return Err(VisionError::Calibration(format!(
            "{method} returned a non-finite answer"
        )));
    }
    Ok(he)
}

/// Runs `methods` (all of [`METHODS`] when empty), refines each on the pixels, and chooses.
pub fn calibrate(
    robot: &Robot,
    samples: &[Sample],
    k: &Intrinsics,
    tag_size_m: f64,
    prior: Option<&IntrinsicsPrior>,
    methods: &[&str],
) -> Result<Calibration, VisionError> {
    if samples.len() < 3 {
        return Err(VisionError::Calibration(format!(
            "{} samples; at least 3 are needed (10 or more recommended)",
            samples.len()
        )));
    }
    let list: Vec<&str> = if methods.is_empty() {
        METHODS.to_vec()
    } else {
        methods.to_vec()
    };
    let mut results = Vec::new();
    for m in &list {
        let cf = closed_form(robot, samples, m).map_err(|e| e.to_string());
        let mut r = MethodResult {
            method: m.to_string(),
            closed_form: cf.clone(),
            closed_form_residuals: None,
            refined: None,
            refined_residuals: None,
            refined_intrinsics: None,
            refined_uncertainty: None,
            warning: None,
        };
        if let Ok(he) = cf {
            r.closed_form_residuals = Some(handeye::residuals(robot, k, tag_size_m, samples, &he));
            let refined = handeye::refine(robot, samples, &he, k, tag_size_m, prior);
            r.refined_residuals = Some(handeye::residuals(
                robot,
                &refined.intrinsics,
                tag_size_m,
                samples,
                &refined.hand_eye,
            ));
            r.refined = Some(refined.hand_eye);
            r.refined_intrinsics = Some(refined.intrinsics);
            r.refined_uncertainty = Some(refined.uncertainty);
        }
        results.push(r);
    }
    // Flag closed-form answers far worse than the best one: OpenCV 4.6's Tsai is known to return
    // wrong answers on some valid motion sets (OpenCV issue 24871), and says nothing.
    let best_cf = results
        .iter()
        .filter_map(|r| r.closed_form_residuals.map(|x| x.mean_m))
        .fold(f64::INFINITY, f64::min);
    for r in &mut results {
        if let Some(res) = r.closed_form_residuals {
            if res.mean_m > 5.0 * best_cf.max(1e-4) && res.mean_m > 0.005 {
                r.warning = Some(format!(
                    "closed-form answer is {:.1} mm off on average against {:.1} mm for the best method: not trusted{}",
                    res.mean_m * 1e3,
                    best_cf * 1e3,
                    if r.method == "tsai" { " (OpenCV 4.6's Tsai fails on some motion sets, OpenCV issue 24871)" } else { "" }
                ));
            }
        }
    }
    let chosen = results
        .iter()
        .filter(|r| r.warning.is_none())
        .filter_map(|r| r.refined_residuals.map(|x| (x.rms_px, r)))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, r)| r)
        .ok_or_else(|| VisionError::Calibration("no method produced a calibration".into()))?;
    let (hand_eye, intrinsics, residuals) = match (
        chosen.refined,
        chosen.refined_intrinsics,
        chosen.refined_residuals,
    ) {
        (Some(h), Some(i), Some(r)) => (h, i, r),
        _ => {
            return Err(VisionError::Calibration(
                "no method produced a calibration".into(),
            ))
        }
    };
    let uncertainty = chosen.refined_uncertainty.clone();
    Ok(Calibration {
        chosen: chosen.method.clone(),
        hand_eye,
        intrinsics,
        residuals,
        uncertainty,
        methods: results,
    })
}
