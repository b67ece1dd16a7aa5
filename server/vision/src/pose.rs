//! The tag's pose from its corners: OpenCV's `SOLVEPNP_IPPE_SQUARE`, refined by
//! Levenberg-Marquardt, with the reprojection error as the quality measure.

use crate::error::VisionError;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use opencv::core::{Mat, Point2d, Point3d, TermCriteria, Vector};
use opencv::prelude::*;
use vlink_engine::camera::{project_tag, tag_corners, Intrinsics};

/// A tag pose and how well it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagPose {
    /// The tag in the camera frame.
    pub camera_from_tag: Isometry3<f64>,
    /// RMS reprojection error of the four corners, px.
    pub reprojection_px: f64,
}

pub(crate) fn camera_matrix(k: &Intrinsics) -> Result<Mat, VisionError> {
    Ok(Mat::from_slice_2d(&[
        [k.fx, 0.0, k.cx],
        [0.0, k.fy, k.cy],
        [0.0, 0.0, 1.0],
    ])?)
}

pub(crate) fn dist_coeffs(k: &Intrinsics) -> Result<Mat, VisionError> {
    Ok(Mat::from_slice(&k.dist)?.try_clone()?)
}

/// A rotation matrix Mat (3 x 3, f64) into nalgebra.
pub(crate) fn rotation_from_mat(m: &Mat) -> Result<UnitQuaternion<f64>, VisionError> {
    let mut r = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            r[(i, j)] = *m.at_2d::<f64>(i as i32, j as i32)?;
        }
    }
    Ok(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix(&r),
    ))
}

pub(crate) fn vec3_from_mat(m: &Mat) -> Result<Vector3<f64>, VisionError> {
    Ok(Vector3::new(
        *m.at::<f64>(0)?,
        *m.at::<f64>(1)?,
        *m.at::<f64>(2)?,
    ))
}

pub(crate) fn rvec_to_rotation(rvec: &Mat) -> Result<UnitQuaternion<f64>, VisionError> {
    Ok(UnitQuaternion::from_scaled_axis(vec3_from_mat(rvec)?))
}

/// Solves the tag pose from its corners (OpenCV pixel convention, AprilTag order).
pub fn solve(
    k: &Intrinsics,
    corners: &[Vector2<f64>; 4],
    tag_size_m: f64,
) -> Result<TagPose, VisionError> {
    let object: Vector<Point3d> = tag_corners(tag_size_m)
        .iter()
        .map(|p| Point3d::new(p.x, p.y, p.z))
        .collect();
    let image: Vector<Point2d> = corners.iter().map(|c| Point2d::new(c.x, c.y)).collect();
    let km = camera_matrix(k)?;
    let dm = dist_coeffs(k)?;
    let mut rvec = Mat::default();
    let mut tvec = Mat::default();
    let ok = opencv::calib3d::solve_pnp(
        &object,
        &image,
        &km,
        &dm,
        &mut rvec,
        &mut tvec,
        false,
        opencv::calib3d::SOLVEPNP_IPPE_SQUARE,
    )?;
    if !ok {
        return Err(VisionError::Calibration(
            "PnP found no pose for the tag".into(),
        ));
    }
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        20,
        1e-10,
    )?;
    opencv::calib3d::solve_pnp_refine_lm(
        &object, &image, &km, &dm, &mut rvec, &mut tvec, criteria,
    )?;
    let camera_from_tag = Isometry3::from_parts(
        Translation3::from(vec3_from_mat(&tvec)?),
        rvec_to_rotation(&rvec)?,
    );
    let reprojection_px = match project_tag(k, &camera_from_tag, tag_size_m) {
        Some(px) => (px
            .iter()
            .zip(corners)
            .map(|(p, c)| (p - c).norm_squared())
            .sum::<f64>()
            / 4.0)
            .sqrt(),
        None => f64::INFINITY,
    };
    Ok(TagPose {
        camera_from_tag,
        reprojection_px,
    })
}
