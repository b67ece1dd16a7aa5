//! Recovering a broken joint from what the camera sees (the "virtual link").
//!
//! - [`virtual_link_angle`]: the paper's eq. 6 for one frame, with atan2 instead of acos (which
//!   loses the sign): the measured tool pose `base_from_camera * camera_from_tag * tag_from_tool`
//!   and the healthy joints' readings leave one rotation about joint j's axis.
//! - [`fit`]: the estimator vlink reports: the unknown angle(s) or offset fitted to the tag's corner
//!   pixels over all frames and configurations at once (a bundle adjustment with one or two
//!   unknowns), robust to dropped and outlying frames, with a 95 % interval.
//! - [`rank_joints`]: which joint is broken, without being told: each hypothesis is scored by how
//!   well one free angle explains the pixels.
//! - [`propose_view`]: when the tag is out of view, a motion of the healthy joints that brings it
//!   back for every angle the broken joint may have.

use crate::camera::{project_tag, Intrinsics};
use crate::handeye::{apply_correction, HandEye, Uncertainty, CALIBRATION_PARAMS};
use crate::rng::SplitMix64;
use crate::robot::{wrap_pi, Joints, Robot, N_JOINTS};
use nalgebra::{DMatrix, DVector, Isometry3, Vector2, Vector3};
use std::f64::consts::PI;

/// What the pipeline knows about the cell: the calibration, the intrinsics and the tag.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// The hand-eye calibration.
    pub hand_eye: HandEye,
    /// The camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// Side of the tag's black square, m.
    pub tag_size_m: f64,
    /// The calibration's uncertainty, propagated into the intervals when known.
    pub uncertainty: Option<Uncertainty>,
    /// Further tags of known layout (a tag cube): `tag0_from_tag` for tags 1, 2, ... (the
    /// calibrated `tool_from_tag` is tag 0's). Empty for a single tag.
    pub layout: Vec<Isometry3<f64>>,
    /// The corner error shared by every frame of one view, px RMS (the detector's bias at that
    /// viewpoint, the encoders' and the model's errors there): averaging frames of one
    /// configuration does not shrink it. The calibration's reprojection error measures it; 0
    /// when unknown.
    pub view_error_px: f64,
}

impl Cell {
    /// `camera_from_tag` of tag `i` for joints `q`.
    pub fn camera_from_tag(&self, robot: &Robot, q: &Joints, i: usize) -> Isometry3<f64> {
        let t = self.hand_eye.camera_from_tag(robot, q);
        match i {
            0 => t,
            _ => {
                t * self
                    .layout
                    .get(i - 1)
                    .copied()
                    .unwrap_or_else(Isometry3::identity)
            }
        }
    }

    /// Whether any of the cell's tags is fully in view for joints `q` (see [`crate::handeye::tag_visible`]).
    pub fn any_tag_visible(
        &self,
        robot: &Robot,
        q: &Joints,
        margin_px: f64,
        max_tilt_rad: f64,
    ) -> bool {
        (0..=self.layout.len()).any(|i| {
            let ct = self.camera_from_tag(robot, q, i);
            crate::camera::tag_faces_camera(&ct, max_tilt_rad.cos())
                && project_tag(&self.intrinsics, &ct, self.tag_size_m)
                    .is_some_and(|px| px.iter().all(|p| self.intrinsics.contains(p, margin_px)))
        })
    }

    /// The same cell with its calibration moved by a correction vector (see [`Uncertainty`]).
    fn corrected(&self, delta: &[f64]) -> Cell {
        let (hand_eye, intrinsics) = apply_correction(&self.hand_eye, &self.intrinsics, delta);
        Cell {
            hand_eye,
            intrinsics,
            tag_size_m: self.tag_size_m,
            uncertainty: None,
            layout: self.layout.clone(),
            view_error_px: self.view_error_px,
        }
    }
}

/// One frame: the joint readings (a broken joint's reading is whatever its encoder says) and the
/// corners of every tag detected in it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Encoder readings, rad.
    pub q_reading: Joints,
    /// (tag index in the cell's layout, corners in AprilTag's order, OpenCV pixel convention).
    pub tags: Vec<(usize, [Vector2<f64>; 4])>,
}

impl Frame {
    /// A frame of a single-tag cell.
    pub fn single(q_reading: Joints, corners_px: Option<[Vector2<f64>; 4]>) -> Self {
        Self {
            q_reading,
            tags: corners_px.map(|c| (0, c)).into_iter().collect(),
        }
    }

    fn residual_len(&self) -> usize {
        8 * self.tags.len()
    }
}

/// Where each frame's residuals start in the stacked vector, and the total.
fn offsets(frames: &[&Frame]) -> (Vec<usize>, usize) {
    let mut at = 0;
    let starts = frames
        .iter()
        .map(|f| {
            let s = at;
            at += f.residual_len();
            s
        })
        .collect();
    (starts, at)
}

/// What is unknown about the joints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unknown {
    /// Joint (0-based) locked at an unknown angle; its reading is ignored.
    Locked(usize),
    /// Joint (0-based) moves, but its reading is off by an unknown constant.
    Offset(usize),
    /// Two joints (0-based) locked at unknown angles.
    TwoLocked(usize, usize),
}

impl Unknown {
    fn dim(&self) -> usize {
        match self {
            Unknown::TwoLocked(..) => 2,
            _ => 1,
        }
    }

    /// The joint values for a frame's readings and the parameters.
    pub fn joints(&self, reading: &Joints, p: &[f64]) -> Joints {
        let mut q = *reading;
        match *self {
            Unknown::Locked(j) => q[j] = p[0],
            Unknown::Offset(j) => q[j] = reading[j] + p[0],
            Unknown::TwoLocked(a, b) => {
                q[a] = p[0];
                q[b] = p[1];
            }
        }
        q
    }

    fn grid(&self, robot: &Robot) -> Vec<Vec<f64>> {
        let range = |j: usize| -> Vec<f64> {
            let (lo, hi) = robot.joints[j].limits.unwrap_or((-PI, PI));
            let n = 180;
            (0..n)
                .map(|k| lo + (hi - lo) * (k as f64 + 0.5) / n as f64)
                .collect()
        };
        match *self {
            Unknown::Locked(j) => range(j).into_iter().map(|a| vec![a]).collect(),
            Unknown::Offset(_) => (0..180)
                .map(|k| vec![-PI + 2.0 * PI * (k as f64 + 0.5) / 180.0])
                .collect(),
            Unknown::TwoLocked(a, b) => {
                let coarse = |j: usize| -> Vec<f64> {
                    let (lo, hi) = robot.joints[j].limits.unwrap_or((-PI, PI));
                    (0..48)
                        .map(|k| lo + (hi - lo) * (k as f64 + 0.5) / 48.0)
                        .collect()
                };
                let (ga, gb) = (coarse(a), coarse(b));
                ga.iter()
                    .flat_map(|x| gb.iter().map(move |y| vec![*x, *y]))
                    .collect()
            }
        }
    }
}

/// A fit's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The parameters (angle or offset, rad), one or two.
    pub params: Vec<f64>,
    /// Half-width of the 95 % interval of each, rad.
    pub ci95: Vec<f64>,
    /// RMS corner residual over the frames used, px.
    pub rms_px: f64,
    /// Frames that went into the fit.
    pub frames_used: usize,
    /// Frames left out: no detection, or an outlier.
    pub frames_dropped: usize,
    /// Configurations of the arm among the frames used (frames whose readings of the joints
    /// the fit uses agree within [`SAME_CONFIGURATION_RAD`]).
    pub configurations: usize,
}

/// Frames whose readings of the joints a fit uses agree within this (rad, every joint) were
/// taken in one configuration of the arm (0.2 deg: the encoders' noise at rest is far smaller,
/// a look motion's configurations are degrees apart).
pub const SAME_CONFIGURATION_RAD: f64 = 0.2 * PI / 180.0;

/// A view's corner coordinates (4 corners, x and y) ...
const VIEW_COORDINATES: f64 = 8.0;
/// ... and how many independent measures they count as in a recovery's interval.
const INDEPENDENT_PER_VIEW: f64 = 4.0;

/// Each frame's configuration: an index, in the order first seen (greedy: a frame joins the
/// first configuration whose first frame it agrees with).
fn configurations(frames: &[&Frame], unknown: &Unknown) -> Vec<usize> {
    let used = |i: usize| match *unknown {
        Unknown::Locked(j) => i != j,
        Unknown::TwoLocked(a, b) => i != a && i != b,
        Unknown::Offset(_) => true,
    };
    let mut firsts: Vec<&Joints> = Vec::new();
    frames
        .iter()
        .map(|f| {
            let same = |q: &Joints| {
                (0..N_JOINTS)
                    .filter(|&i| used(i))
                    .all(|i| wrap_pi(q[i] - f.q_reading[i]).abs() <= SAME_CONFIGURATION_RAD)
            };
            match firsts.iter().position(|q| same(q)) {
                Some(c) => c,
                None => {
                    firsts.push(&f.q_reading);
                    firsts.len() - 1
                }
            }
        })
        .collect()
}

/// Why a fit could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RecoverError {
    /// Too few frames with a detection.
    #[error("the tag was detected in {detected} frames; at least {needed} are needed")]
    TooFewFrames {
        /// Frames with a detection.
        detected: usize,
        /// Frames needed.
        needed: usize,
    },
    /// The joints given are not valid.
    #[error("{0}")]
    BadJoint(String),
    /// A frame's reading of a joint the fit uses, or a detected corner, is NaN or infinite.
    #[error("frame {frame}: {what} is not a finite number")]
    NotFinite {
        /// 0-based index of the frame in the list given.
        frame: usize,
        /// What was not finite.
        what: String,
    },
    /// The cell's calibration covariance is not the 18 x 18 matrix [`Uncertainty`] holds.
    #[error("the calibration's covariance has {entries} entries, not {expected}")]
    BadCovariance {
        /// Entries it has.
        entries: usize,
        /// Entries it should have.
        expected: usize,
    },
}

fn frame_residuals(
    robot: &Robot,
    cell: &Cell,
    unknown: &Unknown,
    frame: &Frame,
    p: &[f64],
    out: &mut [f64],
) {
    let q = unknown.joints(&frame.q_reading, p);
    for (k, (tag, corners)) in frame.tags.iter().enumerate() {
        let ct = cell.camera_from_tag(robot, &q, *tag);
        let o = &mut out[8 * k..8 * k + 8];
        match project_tag(&cell.intrinsics, &ct, cell.tag_size_m) {
            Some(px) => {
                for c in 0..4 {
                    o[2 * c] = px[c].x - corners[c].x;
                    o[2 * c + 1] = px[c].y - corners[c].y;
                }
            }
            None => o.iter_mut().for_each(|v| *v = 1e3),
        }
    }
}

fn cost(robot: &Robot, cell: &Cell, unknown: &Unknown, frames: &[&Frame], p: &[f64]) -> f64 {
    frames
        .iter()
        .map(|f| {
            let mut r = vec![0.0; f.residual_len()];
            frame_residuals(robot, cell, unknown, f, p, &mut r);
            r.iter().map(|v| v * v).sum::<f64>()
        })
        .sum()
}

/// Gauss-Newton (with Levenberg damping) from `p0`; returns the parameters, the stacked
/// Jacobian and residuals at the end.
fn refine(
    robot: &Robot,
    cell: &Cell,
    unknown: &Unknown,
    frames: &[&Frame],
    p0: Vec<f64>,
) -> (Vec<f64>, DMatrix<f64>, DVector<f64>) {
    let d = unknown.dim();
    let (starts, n) = offsets(frames);
    let eval = |p: &[f64]| -> DVector<f64> {
        let mut r = DVector::zeros(n);
        for (f, &at) in frames.iter().zip(&starts) {
            frame_residuals(
                robot,
                cell,
                unknown,
                f,
                p,
                &mut r.as_mut_slice()[at..at + f.residual_len()],
            );
        }
        r
    };
    let jacobian = |p: &[f64], r: &DVector<f64>| -> DMatrix<f64> {
        let mut jac = DMatrix::zeros(n, d);
        for c in 0..d {
            let mut pp = p.to_vec();
            pp[c] += 1e-7;
            jac.set_column(c, &((eval(&pp) - r) / 1e-7));
        }
        jac
    };
    let mut p = p0;
    let mut r = eval(&p);
    let mut c = r.norm_squared();
    let mut lambda = 1e-4;
    for _ in 0..30 {
        let jac = jacobian(&p, &r);
        let jtj = jac.transpose() * &jac;
        let g = jac.transpose() * &r;
        let mut moved = false;
        for _ in 0..6 {
            let mut a = jtj.clone();
            for i in 0..d {
                a[(i, i)] += lambda * jtj[(i, i)] + 1e-12;
            }
            let Some(step) = a.lu().solve(&(-&g)) else {
                break;
            };
            let p_try: Vec<f64> = p.iter().zip(step.iter()).map(|(x, s)| x + s).collect();
            let r_try = eval(&p_try);
            let c_try = r_try.norm_squared();
            if c_try <= c {
                let small = step.amax() < 1e-10;
                p = p_try;
                r = r_try;
                c = c_try;
                lambda = (lambda * 0.3).max(1e-12);
                moved = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !moved {
            break;
        }
    }
    let jac = jacobian(&p, &r);
    (p, jac, r)
}

/// Fits `unknown` to every detected frame: a coarse grid over the joint's range on a subset of
/// frames, Gauss-Newton on all of them, frames whose residual is an outlier (above 4 times the
/// median and 2 px RMS) dropped and the fit repeated. The 95 % interval is the cluster-robust
/// (per-frame sandwich) standard error times 1.96: it accounts for noise and for errors that are
/// shared within a frame, not for a biased calibration.
pub fn fit(
    robot: &Robot,
    cell: &Cell,
    frames: &[Frame],
    unknown: Unknown,
) -> Result<Fit, RecoverError> {
    let check = |j: usize| {
        if j < N_JOINTS {
            Ok(())
        } else {
            Err(RecoverError::BadJoint(format!("unknown joint {}", j + 1)))
        }
    };
    match unknown {
        Unknown::Locked(j) | Unknown::Offset(j) => check(j)?,
        Unknown::TwoLocked(a, b) => {
            check(a)?;
            check(b)?;
            if a == b {
                return Err(RecoverError::BadJoint(
                    "the two locked joints must differ".into(),
                ));
            }
        }
    }
    if let Some(u) = &cell.uncertainty {
        let expected = CALIBRATION_PARAMS * CALIBRATION_PARAMS;
        if u.covariance.len() != expected {
            return Err(RecoverError::BadCovariance {
                entries: u.covariance.len(),
                expected,
            });
        }
    }
    let detected: Vec<&Frame> = frames.iter().filter(|f| !f.tags.is_empty()).collect();
    // The readings the fit uses (an unknown locked joint's reading is ignored) and the corners
    // must be numbers: a NaN would silently stall the fit at its start.
    let ignored = |i: usize| match unknown {
        Unknown::Locked(j) => i == j,
        Unknown::TwoLocked(a, b) => i == a || i == b,
        Unknown::Offset(_) => false,
    };
    for (index, f) in frames.iter().enumerate() {
        if f.tags.is_empty() {
            continue;
        }
        if let Some(i) = (0..N_JOINTS).find(|&i| !ignored(i) && !f.q_reading[i].is_finite()) {
            return Err(RecoverError::NotFinite {
                frame: index,
                what: format!("the reading of joint {}", i + 1),
            });
        }
        let corners_finite = f
            .tags
            .iter()
            .all(|(_, c)| c.iter().all(|p| p.x.is_finite() && p.y.is_finite()));
        if !corners_finite {
            return Err(RecoverError::NotFinite {
                frame: index,
                what: "a detected corner".into(),
            });
        }
    }
    let d = unknown.dim();
    let needed = 2 * d;
    if detected.len() < needed {
        return Err(RecoverError::TooFewFrames {
            detected: detected.len(),
            needed,
        });
    }
    // Coarse grid on up to 12 frames spread over the set.
    let step = (detected.len() / 12).max(1);
    let subset: Vec<&Frame> = detected.iter().step_by(step).copied().collect();
    let mut best = (f64::INFINITY, vec![0.0; d]);
    for p in unknown.grid(robot) {
        let c = cost(robot, cell, &unknown, &subset, &p);
        if c < best.0 {
            best = (c, p);
        }
    }
    let (mut p, mut jac, mut r) = refine(robot, cell, &unknown, &detected, best.1);
    let mut used = detected.clone();
    // Drop outlying frames once.
    let (starts, _) = offsets(&used);
    let per_frame: Vec<f64> = used
        .iter()
        .zip(&starts)
        .map(|(f, &at)| {
            (r.rows(at, f.residual_len()).norm_squared() / f.residual_len() as f64).sqrt()
        })
        .collect();
    let mut sorted = per_frame.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let keep: Vec<bool> = per_frame
        .iter()
        .map(|&e| e <= (4.0 * median).max(2.0))
        .collect();
    if keep.iter().any(|k| !k) && keep.iter().filter(|k| **k).count() >= needed {
        used = used
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(f, _)| *f)
            .collect();
        (p, jac, r) = refine(robot, cell, &unknown, &used, p);
    }
    // Cluster-robust covariance: (J^T J)^-1 (sum_k g_k g_k^T) (J^T J)^-1, g_k = J_k^T r_k, with
    // the frames of one configuration as one cluster: errors shared by a view (its detector
    // bias, its encoder offsets) do not average out over its frames. With fewer than 3
    // configurations the spread between views cannot be measured; the floor below stands in.
    let jtj = jac.transpose() * &jac;
    let inv = jtj
        .clone()
        .try_inverse()
        .unwrap_or_else(|| DMatrix::from_element(d, d, f64::INFINITY));
    let (starts, n) = offsets(&used);
    let labels = configurations(&used, &unknown);
    let views = labels.iter().max().map_or(0, |m| m + 1);
    let mut by_view = vec![DVector::zeros(d); views];
    let mut meat = DMatrix::zeros(d, d);
    // The information of one frame of each view: sum over views of the mean J_k^T J_k.
    let mut one_frame_a_view = DMatrix::zeros(d, d);
    let mut frames_in = vec![0usize; views];
    for &c in &labels {
        frames_in[c] += 1;
    }
    for ((f, &at), &c) in used.iter().zip(&starts).zip(&labels) {
        let jk = jac.rows(at, f.residual_len());
        let g = jk.transpose() * r.rows(at, f.residual_len());
        meat += &g * g.transpose();
        by_view[c] += &g;
        one_frame_a_view += jk.transpose() * jk / frames_in[c] as f64;
    }
    let m = used.len() as f64;
    let cov = &inv * meat * &inv * (m / (m - d as f64).max(1.0));
    let cov_views = (views >= 3).then(|| {
        let mut meat = DMatrix::zeros(d, d);
        for g in &by_view {
            meat += g * g.transpose();
        }
        let v = views as f64;
        &inv * meat * &inv * (v / (v - d as f64).max(1.0))
    });
    // The floor: every view carries a shared corner error of `view_error_px`, and its 8 corner
    // coordinates are not 8 independent measures (a tag's corners come from the lines fitted
    // to its 4 edges: two corners on one edge share its error): counted as 4.
    let floor = one_frame_a_view
        .try_inverse()
        .map(|i| i * (VIEW_COORDINATES / INDEPENDENT_PER_VIEW) * cell.view_error_px.powi(2));
    // The sandwich alone can be optimistic with few frames; never report less than the
    // plain least-squares interval.
    let sigma2 = r.norm_squared() / ((r.len() - d).max(1)) as f64;
    let plain = &inv * sigma2;
    // The calibration's own uncertainty, carried through: dp/dc = -(J^T J)^-1 J^T J_c.
    let from_calibration = cell.uncertainty.as_ref().map(|u| {
        let active: Vec<usize> = (0..CALIBRATION_PARAMS)
            .filter(|&c| u.get(c, c) > 0.0)
            .collect();
        let mut jc = DMatrix::zeros(n, active.len());
        for (col, &c) in active.iter().enumerate() {
            let mut delta = [0.0; CALIBRATION_PARAMS];
            let h = if (12..16).contains(&c) { 1e-4 } else { 1e-7 };
            delta[c] = h;
            let moved = cell.corrected(&delta);
            for (f, &at) in used.iter().zip(&starts) {
                let mut rr = vec![0.0; f.residual_len()];
                frame_residuals(robot, &moved, &unknown, f, &p, &mut rr);
                for (k, v) in rr.iter().enumerate() {
                    jc[(at + k, col)] = (v - r[at + k]) / h;
                }
            }
        }
        let g = -(&inv * jac.transpose() * jc);
        let sc = DMatrix::from_fn(active.len(), active.len(), |a, b| {
            u.get(active[a], active[b])
        });
        &g * sc * g.transpose()
    });
    let ci95 = (0..d)
        .map(|i| {
            let noise = cov[(i, i)]
                .max(plain[(i, i)])
                .max(cov_views.as_ref().map_or(0.0, |c| c[(i, i)]))
                .max(floor.as_ref().map_or(0.0, |c| c[(i, i)]));
            let calibration = from_calibration.as_ref().map_or(0.0, |c| c[(i, i)]);
            1.96 * (noise + calibration).sqrt()
        })
        .collect();
    let params = match unknown {
        Unknown::Offset(_) => p.iter().map(|&x| wrap_pi(x)).collect(),
        _ => p,
    };
    Ok(Fit {
        params,
        ci95,
        rms_px: (r.norm_squared() / r.len() as f64).sqrt(),
        frames_used: used.len(),
        frames_dropped: frames.len() - used.len(),
        configurations: views,
    })
}

/// The paper's eq. 6 for one frame, with atan2: the angle of 0-based joint `j` that the measured
/// tag pose implies, given the other joints' readings (NaN for a joint that does not exist).
pub fn virtual_link_angle(
    robot: &Robot,
    hand_eye: &HandEye,
    q_reading: &Joints,
    camera_from_tag: &Isometry3<f64>,
    j: usize,
) -> f64 {
    if j >= N_JOINTS {
        return f64::NAN;
    }
    let base_from_tool =
        hand_eye.base_from_camera * camera_from_tag * hand_eye.tool_from_tag.inverse();
    let (before, after) = robot.split(q_reading, j);
    // before * R(axis, q_j) * after = base_from_tool
    let m = (before.inverse() * base_from_tool * after.inverse())
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let a = robot.joints[j].axis.into_inner();
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = a.cross(&helper).normalize();
    let v = a.cross(&u);
    // The least-squares angle of the part of M that turns about a.
    let cos = 0.5 * (u.dot(&(m * u)) + v.dot(&(m * v)));
    let sin = 0.5 * (v.dot(&(m * u)) - u.dot(&(m * v)));
    sin.atan2(cos)
}

/// One joint hypothesis and how well it explains the frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Hypothesis {
    /// 0-based joint.
    pub joint: usize,
    /// RMS corner residual with that joint free, px (lower is better).
    pub rms_px: f64,
    /// The angle it implies, rad.
    pub angle: f64,
}

/// Scores every joint as the locked one, best first. A hypothesis that cannot be fitted scores
/// infinity.
pub fn rank_joints(robot: &Robot, cell: &Cell, frames: &[Frame]) -> Vec<Hypothesis> {
    let mut out: Vec<Hypothesis> = (0..N_JOINTS)
        .map(|j| match fit(robot, cell, frames, Unknown::Locked(j)) {
            Ok(f) => Hypothesis {
                joint: j,
                rms_px: f.rms_px,
                angle: f.params[0],
            },
            Err(_) => Hypothesis {
                joint: j,
                rms_px: f64::INFINITY,
                angle: f64::NAN,
            },
        })
        .collect();
    out.sort_by(|a, b| a.rms_px.total_cmp(&b.rms_px));
    out
}

/// A proposed motion of the healthy joints.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewProposal {
    /// Joints to move to (the broken joint keeps its reading, which is ignored).
    pub q: Joints,
    /// Fraction of the broken joint's possible angles for which the tag is then in view.
    pub visible_fraction: f64,
    /// Largest healthy-joint change, rad.
    pub max_change: f64,
}

/// A configuration of the healthy joints near `q` from which the tag is in view for as many of
/// the broken joint's angles in `range` as possible (13 samples), preferring small motions
/// (candidates within 20 deg first, then 50, then anywhere).
/// None when no candidate sees it at all, or when `broken` (0-based) is not a joint.
pub fn propose_view(
    robot: &Robot,
    cell: &Cell,
    q: &Joints,
    broken: usize,
    range: (f64, f64),
    seed: u64,
) -> Option<ViewProposal> {
    if broken >= N_JOINTS {
        return None;
    }
    let samples: Vec<f64> = (0..13)
        .map(|k| range.0 + (range.1 - range.0) * k as f64 / 12.0)
        .collect();
    let score = |c: &Joints| -> f64 {
        let seen = samples
            .iter()
            .filter(|&&a| {
                let mut x = *c;
                x[broken] = a;
                robot.check_joints(&x).is_ok()
                    && cell.any_tag_visible(robot, &x, 20.0, 60f64.to_radians())
            })
            .count();
        seen as f64 / samples.len() as f64
    };
    let mut rng = SplitMix64::new(seed);
    let mut best: Option<ViewProposal> = None;
    for k in 0..4000 {
        let reach = match k {
            0..1000 => 0.35,
            1000..2000 => 0.9,
            _ => PI,
        };
        let c: Joints = std::array::from_fn(|i| {
            if i == broken || k == 0 {
                q[i]
            } else {
                q[i] + rng.range(-reach, reach)
            }
        });
        let s = score(&c);
        if s == 0.0 {
            continue;
        }
        let change = (0..N_JOINTS)
            .filter(|&i| i != broken)
            .map(|i| (c[i] - q[i]).abs())
            .fold(0.0, f64::max);
        let better = match &best {
            None => true,
            Some(b) => {
                s > b.visible_fraction + 1e-9
                    || ((s - b.visible_fraction).abs() < 1e-9 && change < b.max_change)
            }
        };
        if better {
            best = Some(ViewProposal {
                q: c,
                visible_fraction: s,
                max_change: change,
            });
        }
    }
    best
}
