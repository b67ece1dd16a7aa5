//! Hand-eye calibration math for the eye-to-hand cell (camera fixed near the base, tag on the
//! tool): residuals of a calibration against its samples, the tag mounting from a camera pose,
//! a joint refinement of both transforms (and optionally the intrinsics, with a prior) on the
//! corner pixels, and the choice of well-conditioned sample poses. OpenCV's closed-form solvers
//! (Tsai, Park, Horaud, Andreff, Daniilidis, Shah, Li) live in the vision crate; they give this
//! refinement its starting point.

use crate::camera::{project_tag, tag_faces_camera, Intrinsics};
use crate::rng::SplitMix64;
use crate::robot::{Joints, Robot, N_JOINTS};
use nalgebra::{
    DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector2, Vector3, Vector6,
};

/// One calibration sample: the healthy arm's joint readings and the tag's corners in the image
/// (OpenCV pixel convention), plus the tag pose PnP measured from them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Joint readings, rad.
    pub q: Joints,
    /// Corner pixels in AprilTag's order, OpenCV convention.
    pub corners_px: [Vector2<f64>; 4],
    /// The measured tag pose.
    pub camera_from_tag: Isometry3<f64>,
}

/// The result of a hand-eye calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandEye {
    /// The camera in the robot's base frame.
    pub base_from_camera: Isometry3<f64>,
    /// The tag on the tool.
    pub tool_from_tag: Isometry3<f64>,
}

impl HandEye {
    /// Where the calibration predicts the tag in the camera for joints `q`.
    pub fn camera_from_tag(&self, robot: &Robot, q: &Joints) -> Isometry3<f64> {
        self.base_from_camera.inverse() * robot.fk(q) * self.tool_from_tag
    }
}

/// How well a calibration explains its samples.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Residuals {
    /// Mean distance between the predicted and the measured tag position, m.
    pub mean_m: f64,
    /// Largest such distance, m.
    pub max_m: f64,
    /// Mean rotation between predicted and measured tag orientation, rad.
    pub mean_rad: f64,
    /// Largest, rad.
    pub max_rad: f64,
    /// RMS of the corner reprojection error, px.
    pub rms_px: f64,
}

/// Residuals of `he` over `samples`.
pub fn residuals(
    robot: &Robot,
    k: &Intrinsics,
    tag_size_m: f64,
    samples: &[Sample],
    he: &HandEye,
) -> Residuals {
    let mut r = Residuals::default();
    let mut sq = 0.0;
    let mut n_px = 0;
    for s in samples {
        let predicted = he.camera_from_tag(robot, &s.q);
        let dt = (predicted.translation.vector - s.camera_from_tag.translation.vector).norm();
        let dr = predicted.rotation.angle_to(&s.camera_from_tag.rotation);
        r.mean_m += dt;
        r.mean_rad += dr;
        r.max_m = r.max_m.max(dt);
        r.max_rad = r.max_rad.max(dr);
        match project_tag(k, &predicted, tag_size_m) {
            Some(px) => {
                for (p, o) in px.iter().zip(&s.corners_px) {
                    sq += (p - o).norm_squared();
                    n_px += 1;
                }
            }
            None => {
                sq += 1e6;
                n_px += 1;
            }
        }
    }
    let n = samples.len().max(1) as f64;
    r.mean_m /= n;
    r.mean_rad /= n;
    r.rms_px = (sq / n_px.max(1) as f64).sqrt();
    r
}

/// The tag mounting implied by a camera pose: the average over the samples of
/// `tool_from_base * base_from_camera * camera_from_tag`.
pub fn tool_from_tag_given_camera(
    robot: &Robot,
    samples: &[Sample],
    base_from_camera: &Isometry3<f64>,
) -> Isometry3<f64> {
    let each: Vec<Isometry3<f64>> = samples
        .iter()
        .map(|s| robot.fk(&s.q).inverse() * base_from_camera * s.camera_from_tag)
        .collect();
    average(&each)
}

/// The mean of rigid transforms: arithmetic mean of translations, normalised mean of aligned
/// quaternions (the chordal L2 mean, fine for rotations within tens of degrees of each other).
pub fn average(ts: &[Isometry3<f64>]) -> Isometry3<f64> {
    let Some(first) = ts.first() else {
        return Isometry3::identity();
    };
    let mut t = Vector3::zeros();
    let mut q = nalgebra::Vector4::zeros();
    let reference = first.rotation.coords;
    for x in ts {
        t += x.translation.vector;
        let c = x.rotation.coords;
        q += if c.dot(&reference) < 0.0 { -c } else { c };
    }
    let n = ts.len() as f64;
    Isometry3::from_parts(
        Translation3::from(t / n),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q / n)),
    )
}

/// A prior on the intrinsics for the joint refinement: the nominal values and their standard
/// deviations. The refinement weighs it against the corner pixels' own noise, which it estimates
/// from its residuals (see [`refine`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsPrior {
    /// Nominal intrinsics.
    pub nominal: Intrinsics,
    /// Standard deviation of fx and fy, px.
    pub focal_sigma_px: f64,
    /// Standard deviation of cx and cy, px.
    pub center_sigma_px: f64,
    /// Standard deviation of the radial coefficients k1 and k2 (0: keep them nominal).
    pub radial_sigma: f64,
    /// Standard deviation of the tangential coefficients p1 and p2 (0: keep them nominal).
    pub tangential_sigma: f64,
}

fn exp6(v: &[f64]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(v[3], v[4], v[5]),
        UnitQuaternion::from_scaled_axis(Vector3::new(v[0], v[1], v[2])),
    )
}

/// Number of calibration parameters an [`Uncertainty`] covers.
pub const CALIBRATION_PARAMS: usize = 18;

/// The uncertainty of a calibration: the covariance of an 18-vector of small corrections
/// `[camera rotation vector, camera translation]` (applied on the left of `base_from_camera`),
/// `[tag rotation vector, tag translation]` (on the right of `tool_from_tag`), `fx, fy, cx, cy`
/// and `k1, k2`. Parameters that were not refined have zero variance.
#[derive(Debug, Clone, PartialEq)]
pub struct Uncertainty {
    /// Row-major 18 x 18 covariance (rad, m, px).
    pub covariance: Vec<f64>,
}

impl Uncertainty {
    /// Entry (i, j).
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.covariance[i * CALIBRATION_PARAMS + j]
    }
}

/// The calibration and intrinsics moved by a correction vector (see [`Uncertainty`]).
pub fn apply_correction(he: &HandEye, k: &Intrinsics, delta: &[f64]) -> (HandEye, Intrinsics) {
    let d = |i: usize| delta.get(i).copied().unwrap_or(0.0);
    let he = HandEye {
        base_from_camera: exp6(&[d(0), d(1), d(2), d(3), d(4), d(5)]) * he.base_from_camera,
        tool_from_tag: he.tool_from_tag * exp6(&[d(6), d(7), d(8), d(9), d(10), d(11)]),
    };
    let mut kk = *k;
    kk.fx += d(12);
    kk.fy += d(13);
    kk.cx += d(14);
    kk.cy += d(15);
    kk.dist[0] += d(16);
    kk.dist[1] += d(17);
    (he, kk)
}

/// The refined calibration, the intrinsics it used (refined when a prior was given), and the
/// final RMS reprojection error, px.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// The calibration.
    pub hand_eye: HandEye,
    /// The intrinsics.
    pub intrinsics: Intrinsics,
    /// RMS corner reprojection error, px.
    pub rms_px: f64,
    /// Iterations used.
    pub iterations: usize,
    /// The corners' noise the pixels were weighed by, px (estimated from the residuals with a
    /// prior; 1 without one, where it changes nothing).
    pub pixel_sigma_px: f64,
    /// Its uncertainty, from the final Jacobian and the pixel residuals.
    pub uncertainty: Uncertainty,
}

/// The smallest corner noise the refinement assumes, px: detections are never better than this,
/// and exact (synthetic) pixels must not make the prior weightless.
pub const MIN_PIXEL_SIGMA_PX: f64 = 0.01;

/// Refines `init` by Levenberg-Marquardt on every sample's corner pixels: both transforms (12
/// parameters, as corrections on the left of each), and with a prior the four pinhole
/// intrinsics, optionally k1, k2 and p1, p2 too (a MAP estimate). Pixel residuals make the metres
/// and the radians commensurate by what the camera actually measures, which the closed-form
/// solvers cannot.
///
/// With a prior, the pixels are weighed by their noise, estimated from the residuals (pass after
/// pass, each from the last one's answer, until it settles): the prior's standard deviations are
/// in pixels or coefficients, the pixels' residuals in units of that noise. Weighing the pixels as
/// if they had 1 px of noise, when averaged corners have a few hundredths, let the prior hold the
/// principal point and the distortion near their nominal values and the camera's rotation took
/// up the difference (0.1-0.2 deg in the simulated cell).
pub fn refine(
    robot: &Robot,
    samples: &[Sample],
    init: &HandEye,
    k: &Intrinsics,
    tag_size_m: f64,
    prior: Option<&IntrinsicsPrior>,
) -> Refined {
    let radial = prior.is_some_and(|p| p.radial_sigma > 0.0);
    let tangential = prior.is_some_and(|p| p.tangential_sigma > 0.0);
    // Parameters: 12 for the transforms, then fx, fy, cx, cy, then k1, k2, then p1, p2.
    let pinhole = prior.is_some().then_some(12);
    let radial_at = radial.then_some(16);
    let tangential_at = tangential.then_some(if radial { 18 } else { 16 });
    let n_params = 12
        + 4 * usize::from(prior.is_some())
        + 2 * usize::from(radial)
        + 2 * usize::from(tangential);
    let n_px = samples.len() * 8;
    let build = |p: &DVector<f64>| -> (HandEye, Intrinsics) {
        let he = HandEye {
            base_from_camera: exp6(&p.as_slice()[0..6]) * init.base_from_camera,
            tool_from_tag: init.tool_from_tag * exp6(&p.as_slice()[6..12]),
        };
        let mut kk = *k;
        if let Some(i) = pinhole {
            kk.fx += p[i];
            kk.fy += p[i + 1];
            kk.cx += p[i + 2];
            kk.cy += p[i + 3];
        }
        if let Some(i) = radial_at {
            kk.dist[0] += p[i];
            kk.dist[1] += p[i + 1];
        }
        if let Some(i) = tangential_at {
            kk.dist[2] += p[i];
            kk.dist[3] += p[i + 1];
        }
        (he, kk)
    };
    // Pixel residuals in units of `pixel_sigma_px`, then the prior's in units of its sigmas.
    let residual = |p: &DVector<f64>, pixel_sigma_px: f64| -> DVector<f64> {
        let (he, kk) = build(p);
        let mut r = DVector::zeros(n_px + n_params - 12);
        for (i, s) in samples.iter().enumerate() {
            let predicted = he.camera_from_tag(robot, &s.q);
            match project_tag(&kk, &predicted, tag_size_m) {
                Some(px) => {
                    for c in 0..4 {
                        r[i * 8 + 2 * c] = (px[c].x - s.corners_px[c].x) / pixel_sigma_px;
                        r[i * 8 + 2 * c + 1] = (px[c].y - s.corners_px[c].y) / pixel_sigma_px;
                    }
                }
                None => {
                    for c in 0..8 {
                        r[i * 8 + c] = 1e3 / pixel_sigma_px;
                    }
                }
            }
        }
        if let Some(pr) = prior {
            let mut at = n_px;
            let mut push = |v: f64| {
                r[at] = v;
                at += 1;
            };
            push((kk.fx - pr.nominal.fx) / pr.focal_sigma_px);
            push((kk.fy - pr.nominal.fy) / pr.focal_sigma_px);
            push((kk.cx - pr.nominal.cx) / pr.center_sigma_px);
            push((kk.cy - pr.nominal.cy) / pr.center_sigma_px);
            if radial {
                push((kk.dist[0] - pr.nominal.dist[0]) / pr.radial_sigma);
                push((kk.dist[1] - pr.nominal.dist[1]) / pr.radial_sigma);
            }
            if tangential {
                push((kk.dist[2] - pr.nominal.dist[2]) / pr.tangential_sigma);
                push((kk.dist[3] - pr.nominal.dist[3]) / pr.tangential_sigma);
            }
        }
        r
    };
    // Forward differences: 1e-4 px for fx..cy; 1e-7 for the rest (rad, m, coefficients).
    let jacobian = |p: &DVector<f64>, r: &DVector<f64>, sigma: f64| -> DMatrix<f64> {
        let mut jac = DMatrix::zeros(r.len(), n_params);
        for c in 0..n_params {
            let h = if pinhole.is_some_and(|i| (i..i + 4).contains(&c)) {
                1e-4
            } else {
                1e-7
            };
            let mut pp = p.clone();
            pp[c] += h;
            jac.set_column(c, &((residual(&pp, sigma) - r) / h));
        }
        jac
    };
    let pixels_sq = |r: &DVector<f64>, sigma: f64| -> f64 {
        r.iter().take(n_px).map(|v| v * v).sum::<f64>() * sigma * sigma
    };
    let dof = (n_px as f64 - n_params as f64).max(1.0);
    let mut p = DVector::zeros(n_params);
    let mut sigma = 1.0;
    let mut iterations = 0;
    // Without a prior the weight changes nothing: one pass.
    let passes = if prior.is_some() { 6 } else { 1 };
    for _ in 0..passes {
        let mut r = residual(&p, sigma);
        let mut cost = r.norm_squared();
        let mut lambda = 1e-3;
        for _ in 0..50 {
            iterations += 1;
            let jac = jacobian(&p, &r, sigma);
            let jtj = jac.transpose() * &jac;
            let g = jac.transpose() * &r;
            let mut improved = false;
            for _ in 0..8 {
                let mut a = jtj.clone();
                for d in 0..n_params {
                    a[(d, d)] += lambda * (jtj[(d, d)] + 1e-9);
                }
                let Some(step) = a.cholesky().map(|c| c.solve(&(-&g))) else {
                    lambda *= 10.0;
                    continue;
                };
                let p_try = &p + &step;
                let r_try = residual(&p_try, sigma);
                let cost_try = r_try.norm_squared();
                if cost_try < cost {
                    let rel = (cost - cost_try) / cost.max(1e-300);
                    p = p_try;
                    r = r_try;
                    cost = cost_try;
                    lambda = (lambda * 0.3).max(1e-12);
                    improved = rel > 1e-12;
                    break;
                }
                lambda *= 10.0;
            }
            if !improved {
                break;
            }
        }
        let estimated = (pixels_sq(&r, sigma) / dof).sqrt().max(MIN_PIXEL_SIGMA_PX);
        let settled = (estimated / sigma - 1.0).abs() < 0.02;
        if passes > 1 {
            sigma = estimated;
        }
        if settled {
            break;
        }
    }
    let (hand_eye, intrinsics) = build(&p);
    let r = residual(&p, sigma);
    let px_sq = pixels_sq(&r, sigma);
    // Covariance: (J^T J)^-1 of the weighed residuals at the solution, scaled by the pixels'
    // reduced chi-square (1 once the noise estimate has settled; sigma^2 (J^T J)^-1 without a
    // prior). Of p1, p2 only their share in the others is kept: an [`Uncertainty`] has 18 entries.
    let jac = jacobian(&p, &r, sigma);
    let chi2 = px_sq / (sigma * sigma) / dof;
    let mut covariance = vec![0.0; CALIBRATION_PARAMS * CALIBRATION_PARAMS];
    if let Some(inv) = (jac.transpose() * &jac).try_inverse() {
        let kept = n_params.min(tangential_at.unwrap_or(n_params));
        for i in 0..kept {
            for j in 0..kept {
                covariance[i * CALIBRATION_PARAMS + j] = inv[(i, j)] * chi2;
            }
        }
    }
    Refined {
        hand_eye,
        intrinsics,
        rms_px: (px_sq / n_px.max(1) as f64).sqrt(),
        iterations,
        pixel_sigma_px: sigma,
        uncertainty: Uncertainty { covariance },
    }
}

/// Why a sample was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// Too close to one already taken.
    #[error("near-duplicate of sample {index}: {rotation_deg:.1} deg and {translation_mm:.0} mm from it")]
    NearDuplicate {
        /// The sample it duplicates.
        index: usize,
        /// Rotation between the two tool poses.
        rotation_deg: f64,
        /// Distance between them.
        translation_mm: f64,
    },
}

/// Minimum rotation between two calibration poses, rad, unless they are this far apart.
pub const MIN_SAMPLE_ROTATION_RAD: f64 = 0.087; // 5 deg
/// Minimum distance between two calibration poses, m, unless rotated apart.
pub const MIN_SAMPLE_DISTANCE_M: f64 = 0.02;

/// Refuses `q` when its tool pose is within 5 deg and 20 mm of an accepted one.
pub fn check_new_sample(robot: &Robot, accepted: &[Joints], q: &Joints) -> Result<(), SampleError> {
    let t = robot.fk(q);
    for (index, a) in accepted.iter().enumerate() {
        let u = robot.fk(a);
        let rot = t.rotation.angle_to(&u.rotation);
        let dist = (t.translation.vector - u.translation.vector).norm();
        if rot < MIN_SAMPLE_ROTATION_RAD && dist < MIN_SAMPLE_DISTANCE_M {
            return Err(SampleError::NearDuplicate {
                index,
                rotation_deg: rot.to_degrees(),
                translation_mm: dist * 1e3,
            });
        }
    }
    Ok(())
}

/// Coverage of a sample set, for the operator.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Coverage {
    /// Largest rotation between two sample poses, rad (variety of the relative motions).
    pub max_pair_rotation_rad: f64,
    /// Mean tilt of the tag away from facing the camera, rad (25 deg or more pins its rotation).
    pub mean_tilt_rad: f64,
    /// Fraction of a 4 x 4 grid over the image that has a tag centre in it.
    pub image_coverage: f64,
}

/// Coverage of samples as the nominal model sees them.
pub fn coverage(robot: &Robot, k: &Intrinsics, he: &HandEye, qs: &[Joints]) -> Coverage {
    let mut c = Coverage::default();
    let mut cells = [false; 16];
    for (i, a) in qs.iter().enumerate() {
        let ta = robot.fk(a);
        for b in &qs[i + 1..] {
            c.max_pair_rotation_rad = c
                .max_pair_rotation_rad
                .max(ta.rotation.angle_to(&robot.fk(b).rotation));
        }
        let ct = he.camera_from_tag(robot, a);
        let normal = ct.rotation * -Vector3::z();
        let to_cam = -ct.translation.vector.normalize();
        c.mean_tilt_rad += normal.dot(&to_cam).clamp(-1.0, 1.0).acos();
        if let Some(px) = k.project(&ct.translation.vector) {
            let gx = ((px.x / k.width as f64) * 4.0).floor();
            let gy = ((px.y / k.height as f64) * 4.0).floor();
            if (0.0..4.0).contains(&gx) && (0.0..4.0).contains(&gy) {
                cells[gy as usize * 4 + gx as usize] = true;
            }
        }
    }
    c.mean_tilt_rad /= qs.len().max(1) as f64;
    c.image_coverage = cells.iter().filter(|&&x| x).count() as f64 / 16.0;
    c
}

/// Whether the nominal model sees the whole tag for joints `q`: in front, facing within
/// `max_tilt_rad`, every corner `margin_px` inside the image.
pub fn tag_visible(
    robot: &Robot,
    k: &Intrinsics,
    he: &HandEye,
    tag_size_m: f64,
    q: &Joints,
    margin_px: f64,
    max_tilt_rad: f64,
) -> bool {
    let ct = he.camera_from_tag(robot, q);
    if !tag_faces_camera(&ct, max_tilt_rad.cos()) {
        return false;
    }
    match project_tag(k, &ct, tag_size_m) {
        Some(px) => px.iter().all(|p| k.contains(p, margin_px)),
        None => false,
    }
}

/// How far apart two calibration poses are for [`choose_poses`]: the tool's rotation between
/// them in units of [`SPREAD_ROTATION_RAD`] and the distance between the tag's centres in the
/// image in units of [`SPREAD_IMAGE_PX`], combined as a Euclidean distance.
pub const SPREAD_ROTATION_RAD: f64 = 0.35; // 20 deg
/// See [`SPREAD_ROTATION_RAD`].
pub const SPREAD_IMAGE_PX: f64 = 120.0;

/// Chooses `n` calibration poses around `center` for good conditioning: each joint perturbed
/// (up to 20 deg for joints 1-3, 45 deg for the wrist), kept when the nominal model sees the tag
/// tilted 15-55 deg from frontal, within the joint limits and 5 cm above the table, then picked
/// greedily, each the farthest from those chosen in the tool's orientation and in where the tag
/// is in the image (no near-duplicates). The orientations pin the hand-eye rotation; the tag
/// spread to the image's edges and corners tells the principal point and the distortion from the
/// camera's rotation (they move the tag alike near the image's centre only).
pub fn choose_poses(
    robot: &Robot,
    k: &Intrinsics,
    nominal: &HandEye,
    tag_size_m: f64,
    center: &Joints,
    n: usize,
    seed: u64,
) -> Vec<Joints> {
    let mut rng = SplitMix64::new(seed);
    let spread: [f64; N_JOINTS] = [20f64, 20.0, 20.0, 45.0, 45.0, 45.0].map(f64::to_radians);
    // Each candidate with its tool orientation and its tag centre's pixel.
    let mut candidates: Vec<(Joints, UnitQuaternion<f64>, Vector2<f64>)> = Vec::new();
    for _ in 0..4000 {
        let q: Joints = std::array::from_fn(|i| center[i] + rng.range(-spread[i], spread[i]));
        let tool = robot.fk(&q);
        if robot.check_joints(&q).is_err() || tool.translation.vector.z < 0.05 {
            continue;
        }
        let ct = nominal.camera_from_tag(robot, &q);
        let normal = ct.rotation * -Vector3::z();
        let tilt = normal
            .dot(&-ct.translation.vector.normalize())
            .clamp(-1.0, 1.0)
            .acos();
        if !(15f64.to_radians()..55f64.to_radians()).contains(&tilt) {
            continue;
        }
        if !tag_visible(robot, k, nominal, tag_size_m, &q, 40.0, 55f64.to_radians()) {
            continue;
        }
        if let Some(px) = k.project(&ct.translation.vector) {
            candidates.push((q, tool.rotation, px));
        }
    }
    let apart = |a: &(Joints, UnitQuaternion<f64>, Vector2<f64>),
                 b: &(Joints, UnitQuaternion<f64>, Vector2<f64>)| {
        let r = a.1.angle_to(&b.1) / SPREAD_ROTATION_RAD;
        let i = (a.2 - b.2).norm() / SPREAD_IMAGE_PX;
        (r * r + i * i).sqrt()
    };
    // The first: the candidate whose tag is farthest from the image's centre.
    let middle = Vector2::new(k.cx, k.cy);
    let mut chosen: Vec<(Joints, UnitQuaternion<f64>, Vector2<f64>)> = Vec::new();
    let mut accepted: Vec<Joints> = Vec::new();
    while chosen.len() < n && !candidates.is_empty() {
        let mut best = (f64::NEG_INFINITY, 0usize);
        for (ci, c) in candidates.iter().enumerate() {
            let d = if chosen.is_empty() {
                (c.2 - middle).norm()
            } else {
                chosen
                    .iter()
                    .map(|s| apart(c, s))
                    .fold(f64::INFINITY, f64::min)
            };
            if d > best.0 {
                best = (d, ci);
            }
        }
        let c = candidates.swap_remove(best.1);
        if check_new_sample(robot, &accepted, &c.0).is_ok() {
            accepted.push(c.0);
            chosen.push(c);
        }
    }
    accepted
}

/// A 6-vector `[rotation vector; translation]` of the difference `a^-1 b`.
pub fn difference(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Vector6<f64> {
    let d = a.inverse() * b;
    let r = d.rotation.scaled_axis();
    Vector6::new(
        r.x,
        r.y,
        r.z,
        d.translation.vector.x,
        d.translation.vector.y,
        d.translation.vector.z,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arms;
    use crate::camera::project_tag;

    fn cell() -> (Robot, Intrinsics, HandEye) {
        let robot = arms::jaco2();
        let k = Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            dist: [-0.04, 0.06, 0.0, 0.0, 0.0],
        };
        let tool_from_tag = Isometry3::from_parts(
            Translation3::new(0.0, 0.045, -0.10),
            UnitQuaternion::identity(),
        );
        let reference = robot.fk(&robot.home) * tool_from_tag;
        let centre = reference.translation.vector;
        let eye = centre + reference.rotation * -Vector3::z() * 0.6 + Vector3::new(0.0, 0.1, 0.05);
        let z = (centre - eye).normalize();
        let x = z.cross(&Vector3::z()).normalize();
        let y = z.cross(&x);
        let r = nalgebra::Rotation3::from_basis_unchecked(&[x, y, z]);
        let he = HandEye {
            base_from_camera: Isometry3::from_parts(
                Translation3::from(eye),
                UnitQuaternion::from_rotation_matrix(&r),
            ),
            tool_from_tag,
        };
        (robot, k, he)
    }

    #[test]
    fn chosen_poses_see_the_tag_and_differ() {
        let (robot, k, he) = cell();
        let poses = choose_poses(&robot, &k, &he, 0.03, &robot.home, 12, 3);
        assert_eq!(poses.len(), 12);
        for (i, q) in poses.iter().enumerate() {
            assert!(tag_visible(
                &robot,
                &k,
                &he,
                0.03,
                q,
                40.0,
                55f64.to_radians()
            ));
            assert!(check_new_sample(&robot, &poses[..i], q).is_ok());
        }
        let c = coverage(&robot, &k, &he, &poses);
        assert!(c.max_pair_rotation_rad > 20f64.to_radians());
        assert!(c.mean_tilt_rad > 15f64.to_radians());
    }

    #[test]
    fn near_duplicates_are_refused() {
        let robot = arms::jaco2();
        let q = robot.home;
        let mut near = q;
        near[5] += 1f64.to_radians();
        let err = check_new_sample(&robot, &[q], &near).unwrap_err();
        assert!(
            err.to_string().contains("near-duplicate of sample 0"),
            "{err}"
        );
        let mut far = q;
        far[5] += 20f64.to_radians();
        assert!(check_new_sample(&robot, &[q], &far).is_ok());
    }

    #[test]
    fn refinement_recovers_the_truth_from_exact_pixels() {
        let (robot, k, truth) = cell();
        let poses = choose_poses(&robot, &k, &truth, 0.03, &robot.home, 12, 5);
        let samples: Vec<Sample> = poses
            .iter()
            .map(|q| {
                let ct = truth.camera_from_tag(&robot, q);
                Sample {
                    q: *q,
                    corners_px: project_tag(&k, &ct, 0.03).expect("in view"),
                    camera_from_tag: ct,
                }
            })
            .collect();
        let start = HandEye {
            base_from_camera: exp6(&[0.02, -0.01, 0.015, 0.01, -0.008, 0.005])
                * truth.base_from_camera,
            tool_from_tag: truth.tool_from_tag * exp6(&[0.01, 0.02, -0.01, 0.003, 0.002, -0.002]),
        };
        let r = refine(&robot, &samples, &start, &k, 0.03, None);
        assert!(r.rms_px < 1e-6, "{}", r.rms_px);
        assert!(
            (r.hand_eye.base_from_camera.translation.vector
                - truth.base_from_camera.translation.vector)
                .norm()
                < 1e-6
        );
        assert!(
            r.hand_eye
                .tool_from_tag
                .rotation
                .angle_to(&truth.tool_from_tag.rotation)
                < 1e-6
        );
        let res = residuals(&robot, &k, 0.03, &samples, &r.hand_eye);
        assert!(res.max_m < 1e-6 && res.max_rad < 1e-6);
        // The averaged mounting from the true camera is the true mounting.
        let t = tool_from_tag_given_camera(&robot, &samples, &truth.base_from_camera);
        assert!((t.translation.vector - truth.tool_from_tag.translation.vector).norm() < 1e-9);
    }
}
