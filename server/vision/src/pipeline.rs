//! The pipeline over bundles and frames: detection (with a search window around where the
//! previous frame saw the tag, or where the calibration predicts it), tag poses, calibration
//! samples, and the recovery of a broken joint.

use crate::bundle::{Bundle, HandEyeFile, SampleLine};
use crate::detect::{Detection, TagDetector, Window};
use crate::error::VisionError;
use crate::handeye::{calibrate, Calibration};
use crate::image::GrayImage;
use crate::pose::{self, TagPose};
use nalgebra::Vector2;
use vlink_engine::camera::{project_tag, Intrinsics};
use vlink_engine::handeye::{HandEye, IntrinsicsPrior, Sample};
use vlink_engine::recover::{self, Cell, Fit, Frame, Hypothesis, Unknown};
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_engine::Robot;

/// One frame as the pipeline saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    /// Encoder readings, rad.
    pub q_reading: Joints,
    /// Time, s.
    pub t_secs: f64,
    /// The primary tag's detection, if any.
    pub detection: Option<Detection>,
    /// The other tags of a tag cube seen in the frame: (index in the layout, detection).
    pub others: Vec<(usize, Detection)>,
    /// Its pose with the intrinsics used.
    pub pose: Option<TagPose>,
    /// Whether a search window sufficed.
    pub windowed: bool,
}

/// Tracks the tag from frame to frame: a window around the last detection, else around the
/// calibration's prediction (when the joints are trusted), else the full frame.
pub struct Tracker<'a> {
    detector: &'a TagDetector,
    intrinsics: Intrinsics,
    tag_id: u32,
    tag_size_m: f64,
    last: Option<Vec<Vector2<f64>>>,
    predictor: Option<(&'a Robot, HandEye)>,
    cube_ids: Vec<u32>,
}

impl<'a> Tracker<'a> {
    /// A tracker; `predictor` predicts the tag from healthy joint readings.
    pub fn new(
        detector: &'a TagDetector,
        intrinsics: Intrinsics,
        tag_id: u32,
        tag_size_m: f64,
        predictor: Option<(&'a Robot, HandEye)>,
    ) -> Self {
        Self {
            detector,
            intrinsics,
            tag_id,
            tag_size_m,
            last: None,
            predictor,
            cube_ids: Vec::new(),
        }
    }

    /// Also looks for the other tags of a tag cube (their ids, in layout order from index 1).
    pub fn with_cube(mut self, ids: Vec<u32>) -> Self {
        self.cube_ids = ids;
        self
    }

    /// Where the tag is expected in the next frame, as a window.
    pub fn window(&self, q_reading: &Joints) -> Option<Window> {
        let (w, h) = (
            self.intrinsics.width as usize,
            self.intrinsics.height as usize,
        );
        if let Some(c) = &self.last {
            return Window::around(c, 24.0, w, h);
        }
        let (robot, he) = self.predictor.as_ref()?;
        let px = project_tag(
            &self.intrinsics,
            &he.camera_from_tag(robot, q_reading),
            self.tag_size_m,
        )?;
        Window::around(&px, 40.0, w, h)
    }

    /// Detects and solves the pose in one frame.
    pub fn observe(
        &mut self,
        image: &GrayImage,
        q_reading: &Joints,
        t_secs: f64,
    ) -> Result<Observed, VisionError> {
        let window = self.window(q_reading);
        let (found, windowed) = self.detector.detect_in(image, window)?;
        let best = |id: u32| {
            found
                .iter()
                .filter(|d| d.id == id)
                .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))
                .cloned()
        };
        let detection = best(self.tag_id);
        let others: Vec<(usize, Detection)> = self
            .cube_ids
            .iter()
            .enumerate()
            .filter_map(|(i, &id)| best(id).map(|d| (i + 1, d)))
            .collect();
        let pose = match &detection {
            Some(d) => pose::solve(&self.intrinsics, &d.corners_opencv(), self.tag_size_m).ok(),
            None => None,
        };
        let seen: Vec<Vector2<f64>> = detection
            .iter()
            .chain(others.iter().map(|(_, d)| d))
            .flat_map(|d| d.corners_opencv())
            .collect();
        self.last = (!seen.is_empty()).then_some(seen);
        Ok(Observed {
            q_reading: *q_reading,
            t_secs,
            detection,
            others,
            pose,
            windowed,
        })
    }
}

fn q_rad(line: &SampleLine) -> Joints {
    line.q_deg.map(f64::to_radians)
}

/// Observes every frame of a bundle.
pub fn observe_bundle(
    bundle: &Bundle,
    detector: &TagDetector,
    intrinsics: &Intrinsics,
    predictor: Option<(&Robot, HandEye)>,
) -> Result<Vec<Observed>, VisionError> {
    if detector.family() != bundle.tag.family {
        return Err(VisionError::Format {
            path: bundle.dir.join("tag.json").to_string_lossy().into(),
            detail: format!(
                "the detector decodes {}, the bundle's tag is {}",
                detector.family(),
                bundle.tag.family
            ),
        });
    }
    let mut tracker = Tracker::new(
        detector,
        *intrinsics,
        bundle.tag.id,
        bundle.tag.size_m,
        predictor,
    )
    .with_cube(bundle.tag.cube.iter().map(|c| c.id).collect());
    bundle
        .samples
        .iter()
        .map(|s| {
            let image = bundle.image(s)?;
            if image.width != intrinsics.width as usize
                || image.height != intrinsics.height as usize
            {
                return Err(VisionError::Format {
                    path: s.image.clone(),
                    detail: format!(
                        "image is {}x{}, camera.yaml says {}x{}",
                        image.width, image.height, intrinsics.width, intrinsics.height
                    ),
                });
            }
            tracker.observe(&image, &q_rad(s), s.t_secs)
        })
        .collect()
}

/// Calibration samples from observations (frames with a detection and a pose).
pub fn samples(observed: &[Observed]) -> Vec<Sample> {
    observed
        .iter()
        .filter_map(|o| {
            let d = o.detection.as_ref()?;
            let p = o.pose?;
            Some(Sample {
                q: o.q_reading,
                corners_px: d.corners_opencv(),
                camera_from_tag: p.camera_from_tag,
            })
        })
        .collect()
}

/// The default prior on the intrinsics: 1 % of the focal length, 5 px for the principal point,
/// 0.02 for k1 and k2, 0.002 for p1 and p2 (what a checkerboard calibration of a webcam leaves).
pub fn default_prior(nominal: &Intrinsics) -> IntrinsicsPrior {
    IntrinsicsPrior {
        nominal: *nominal,
        focal_sigma_px: 0.01 * nominal.fx,
        center_sigma_px: 5.0,
        radial_sigma: 0.02,
        tangential_sigma: 0.002,
    }
}

/// Frames of one pose: consecutive frames whose readings are all within this of the first
/// one's (rad; 0.1 deg, a few times the encoders' noise, far below the 5 deg that makes two poses
/// different samples).
pub const SAME_POSE_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;

/// The frames of a bundle grouped by pose: runs of consecutive frames at the same readings
/// (within [`SAME_POSE_RAD`]), as a recording of an arm holding at each pose gives them (one
/// frame a pose, as `vlink simulate` writes, makes groups of one). Indices into `observed`.
pub fn poses_of(observed: &[Observed]) -> Vec<std::ops::Range<usize>> {
    let mut out: Vec<std::ops::Range<usize>> = Vec::new();
    for (i, o) in observed.iter().enumerate() {
        let same = out.last().is_some_and(|g| {
            let first = &observed[g.start].q_reading;
            (0..N_JOINTS).all(|j| {
                (vlink_engine::robot::nearest_turn(o.q_reading[j], first[j]) - first[j]).abs()
                    <= SAME_POSE_RAD
            })
        });
        match out.last_mut() {
            Some(g) if same => g.end = i + 1,
            _ => out.push(i..i + 1),
        }
    }
    out
}

/// One sample from the frames of a pose that saw the tag: their corners and readings averaged
/// (the pixel noise of each frame, and the encoders', shrink by the square root of their number),
/// with the middle frame's tag pose as the starting guess. None when no frame saw it.
pub fn averaged_sample(frames: &[&Observed]) -> Option<Sample> {
    let seen: Vec<(&Detection, &TagPose, &Joints)> = frames
        .iter()
        .filter_map(|o| Some((o.detection.as_ref()?, o.pose.as_ref()?, &o.q_reading)))
        .collect();
    let n = seen.len() as f64;
    let (_, middle, _) = seen.get(seen.len() / 2)?;
    let mut corners = [Vector2::zeros(); 4];
    let mut q = [0.0f64; N_JOINTS];
    let first = seen[0].2;
    for (d, _, r) in &seen {
        for (sum, p) in corners.iter_mut().zip(d.corners_opencv()) {
            *sum += p / n;
        }
        for j in 0..N_JOINTS {
            q[j] += vlink_engine::robot::nearest_turn(r[j], first[j]) / n;
        }
    }
    Some(Sample {
        q,
        corners_px: corners,
        camera_from_tag: middle.camera_from_tag,
    })
}

/// Calibrates from a calibration bundle: one sample a pose (the frames at it averaged, see
/// [`poses_of`]), near-duplicate poses refused.
pub fn calibrate_bundle(
    robot: &Robot,
    bundle: &Bundle,
    detector: &TagDetector,
    methods: &[&str],
    refine_intrinsics: bool,
) -> Result<(Calibration, CalibrationSamples), VisionError> {
    let observed = observe_bundle(bundle, detector, &bundle.camera, None)?;
    let mut s: Vec<Sample> = Vec::new();
    let mut refused = Vec::new();
    let mut undetected = 0;
    let mut frames = 0;
    // Each accepted sample's bundle lines, to name it in a refusal.
    let mut names: Vec<String> = Vec::new();
    for g in poses_of(&observed) {
        let at: Vec<&Observed> = observed[g.clone()].iter().collect();
        let seen = at
            .iter()
            .filter(|o| o.detection.is_some() && o.pose.is_some())
            .count();
        undetected += at.len() - seen;
        let Some(x) = averaged_sample(&at) else {
            continue;
        };
        let which = if g.len() == 1 {
            format!("sample {}", g.start + 1)
        } else {
            format!("samples {}-{}", g.start + 1, g.end)
        };
        let accepted: Vec<Joints> = s.iter().map(|a| a.q).collect();
        match vlink_engine::handeye::check_new_sample(robot, &accepted, &x.q) {
            Ok(()) => {
                s.push(x);
                names.push(which);
                frames += seen;
            }
            Err(vlink_engine::handeye::SampleError::NearDuplicate {
                index,
                rotation_deg,
                translation_mm,
            }) => refused.push(format!(
                "{which}: near-duplicate of {}: {rotation_deg:.1} deg and {translation_mm:.0} mm from it",
                names[index]
            )),
            Err(e) => refused.push(format!("{which}: {e}")),
        }
    }
    let prior = default_prior(&bundle.camera);
    let cal = calibrate(
        robot,
        &s,
        &bundle.camera,
        bundle.tag.size_m,
        refine_intrinsics.then_some(&prior),
        methods,
    )?;
    let qs: Vec<Joints> = s.iter().map(|x| x.q).collect();
    let coverage = vlink_engine::handeye::coverage(robot, &cal.intrinsics, &cal.hand_eye, &qs);
    Ok((
        cal,
        CalibrationSamples {
            used: s.len(),
            frames,
            undetected,
            refused,
            coverage,
        },
    ))
}

/// What went into a calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSamples {
    /// Samples used (one a pose).
    pub used: usize,
    /// Frames averaged into them.
    pub frames: usize,
    /// Frames without a detection of the tag.
    pub undetected: usize,
    /// Near-duplicates refused, one sentence each.
    pub refused: Vec<String>,
    /// How well the samples cover rotations and the image.
    pub coverage: vlink_engine::handeye::Coverage,
}

/// How a joint is broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultKind {
    /// Locked at an unknown angle.
    Locked,
    /// Moves, but its encoder is off by a constant.
    EncoderOffset,
}

/// A recovery's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Recovery {
    /// 0-based joint(s) fitted.
    pub joints: Vec<usize>,
    /// What was fitted.
    pub kind: FaultKind,
    /// The fit (for an offset: the correction to add to the reading).
    pub fit: Fit,
    /// Every joint hypothesis, best first (locked model, one joint).
    pub ranking: Vec<Hypothesis>,
    /// The paper's per-frame eq. 6 (atan2), for the first joint, one per frame with a pose.
    pub virtual_link: Vec<f64>,
    /// The estimate as frames accumulate: (frames, estimate, ci95).
    pub history: Vec<(usize, f64, f64)>,
    /// The first frame count at which the interval was narrower than the target.
    pub converged_at: Option<usize>,
    /// Frames in the bundle.
    pub frames_total: usize,
}

/// Recovers the broken joint(s) from observations. `joints` empty: the best-ranked joint.
pub fn recover(
    robot: &Robot,
    cell: &Cell,
    observed: &[Observed],
    joints: &[usize],
    kind: FaultKind,
    target_ci95: f64,
) -> Result<Recovery, VisionError> {
    let frames: Vec<Frame> = observed
        .iter()
        .map(|o| Frame {
            q_reading: o.q_reading,
            tags: o
                .detection
                .iter()
                .map(|d| (0, d.corners_opencv()))
                .chain(o.others.iter().map(|(i, d)| (*i, d.corners_opencv())))
                .collect(),
        })
        .collect();
    let ranking = recover::rank_joints(robot, cell, &frames);
    let joints: Vec<usize> = if joints.is_empty() {
        ranking.first().map(|h| vec![h.joint]).unwrap_or_default()
    } else {
        joints.to_vec()
    };
    if joints.iter().any(|&j| j >= N_JOINTS) || joints.is_empty() || joints.len() > 2 {
        return Err(VisionError::Calibration(
            "one or two joints, numbered 1 to 6".into(),
        ));
    }
    let unknown = match (kind, joints.as_slice()) {
        (FaultKind::Locked, [j]) => Unknown::Locked(*j),
        (FaultKind::EncoderOffset, [j]) => Unknown::Offset(*j),
        (FaultKind::Locked, [a, b]) => Unknown::TwoLocked(*a, *b),
        _ => {
            return Err(VisionError::Calibration(
                "an encoder offset is estimated for one joint at a time".into(),
            ))
        }
    };
    let fit = recover::fit(robot, cell, &frames, unknown)
        .map_err(|e| VisionError::Calibration(e.to_string()))?;
    let virtual_link = observed
        .iter()
        .filter_map(|o| {
            o.pose.map(|p| {
                recover::virtual_link_angle(
                    robot,
                    &cell.hand_eye,
                    &o.q_reading,
                    &p.camera_from_tag,
                    joints[0],
                )
            })
        })
        .collect();
    let mut history = Vec::new();
    let mut converged_at = None;
    let detected: Vec<usize> = frames
        .iter()
        .enumerate()
        .filter(|(_, f)| !f.tags.is_empty())
        .map(|(i, _)| i)
        .collect();
    let step = 2usize.max(detected.len() / 15);
    let mut n = 4.min(detected.len());
    while n <= detected.len() && n > 0 {
        let upto = detected[n - 1] + 1;
        if let Ok(f) = recover::fit(robot, cell, &frames[..upto], unknown) {
            history.push((upto, f.params[0], f.ci95[0]));
            if converged_at.is_none() && f.ci95.iter().all(|c| *c < target_ci95) {
                converged_at = Some(upto);
            }
        }
        if n == detected.len() {
            break;
        }
        n = (n + step).min(detected.len());
    }
    Ok(Recovery {
        joints,
        kind,
        fit,
        ranking,
        virtual_link,
        history,
        converged_at,
        frames_total: frames.len(),
    })
}

/// The pipeline's cell from a bundle and its calibration file.
pub fn cell_from(bundle: &Bundle, handeye: &HandEyeFile) -> Result<Cell, VisionError> {
    let he = handeye.hand_eye().map_err(|detail| VisionError::Format {
        path: "handeye.json".into(),
        detail,
    })?;
    Ok(Cell {
        hand_eye: he,
        intrinsics: handeye.intrinsics(&bundle.camera),
        tag_size_m: bundle.tag.size_m,
        uncertainty: handeye.uncertainty(),
        view_error_px: handeye.view_error_px(),
        layout: bundle.tag.layout().map_err(|detail| VisionError::Format {
            path: bundle.dir.join("tag.json").to_string_lossy().into(),
            detail,
        })?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    const DEG: f64 = std::f64::consts::PI / 180.0;

    /// A frame at readings `q_deg` (every joint), the tag's corners at `corner_x` px (or unseen).
    fn frame(q_deg: [f64; N_JOINTS], corner_x: Option<f64>) -> Observed {
        Observed {
            q_reading: q_deg.map(|v| v * DEG),
            t_secs: 0.0,
            detection: corner_x.map(|x| Detection {
                id: 0,
                family: "tag36h11".into(),
                corners_px: [[x, 10.0], [x + 20.0, 10.0], [x + 20.0, 30.0], [x, 30.0]],
                hamming: 0,
                decision_margin: 50.0,
            }),
            others: Vec::new(),
            pose: corner_x.map(|x| TagPose {
                camera_from_tag: Isometry3::translation(x, 0.0, 1.0),
                reprojection_px: 0.1,
            }),
            windowed: false,
        }
    }

    #[test]
    fn consecutive_frames_at_the_same_readings_are_one_pose_and_average_into_one_sample() {
        let a = [10.0, 150.0, 60.0, 200.0, 90.0, 40.0];
        let mut a_noisy = a;
        a_noisy[2] += 0.04; // encoder noise: the same pose
        let mut b = a;
        b[4] += 0.5; // half a degree: another pose
        let mut c = a;
        c[0] = 370.0; // a whole turn from a: the same angle, the same pose as readings go
        let observed = vec![
            frame(a, Some(100.0)),
            frame(a_noisy, Some(102.0)),
            frame(a, None),
            frame(a_noisy, Some(104.0)),
            frame(b, Some(300.0)),
            frame(b, Some(301.0)),
            frame(a, Some(100.0)), // back at a, not consecutive: its own group
            frame(c, Some(100.0)),
        ];
        let groups = poses_of(&observed);
        assert_eq!(groups, vec![0..4, 4..6, 6..8]);
        let at: Vec<&Observed> = observed[0..4].iter().collect();
        let s = averaged_sample(&at).expect("a sample");
        // The three frames that saw the tag, averaged: x 102 px in AprilTag's convention.
        assert!(
            (s.corners_px[0].x - (102.0 - 0.5)).abs() < 1e-9,
            "{:?}",
            s.corners_px
        );
        assert!((s.corners_px[2].y - (30.0 - 0.5)).abs() < 1e-9);
        assert!(
            ((s.q[2] / DEG) - (60.0 + 0.04 * 2.0 / 3.0)).abs() < 1e-9,
            "{:?}",
            s.q
        );
        // The middle frame that saw the tag gives the starting pose.
        assert!((s.camera_from_tag.translation.vector.x - 102.0).abs() < 1e-9);
        // None seen: no sample.
        let unseen = [frame(a, None), frame(a, None)];
        let at: Vec<&Observed> = unseen.iter().collect();
        assert!(averaged_sample(&at).is_none());
        // A group across a turn averages the same angle, not its mean with 2 pi more.
        let at: Vec<&Observed> = observed[6..8].iter().collect();
        let s = averaged_sample(&at).expect("a sample");
        assert!(((s.q[0] / DEG) - 10.0).abs() < 1e-9, "{:?}", s.q);
    }

    #[test]
    fn one_frame_a_pose_is_one_group_a_frame() {
        let observed: Vec<Observed> = (0..5)
            .map(|i| frame([i as f64 * 3.0, 150.0, 60.0, 200.0, 90.0, 40.0], Some(50.0)))
            .collect();
        assert_eq!(poses_of(&observed), vec![0..1, 1..2, 2..3, 3..4, 4..5]);
        assert!(poses_of(&[]).is_empty());
    }
}
