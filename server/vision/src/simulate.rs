//! Calibration and recovery runs of the simulated cell, in memory or written as bundles with a
//! `truth.json` that no vlink command reads.

use crate::bundle::{to_rows, BundleWriter, TagSpec};
use crate::detect::TagDetector;
use crate::error::VisionError;
use crate::image::GrayImage;
use crate::sim::SimCell;
use serde::Serialize;
use std::path::Path;
use vlink_engine::handeye::choose_poses;
use vlink_engine::recover::{propose_view, Cell};
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::Joints;

/// A fault staged in the simulation.
#[derive(Debug, Clone, PartialEq)]
pub enum SimFault {
    /// Joints (0-based) locked at true angles (rad); their encoders are dead.
    Locked(Vec<(usize, f64)>),
    /// A joint (0-based) that moves but whose encoder reads `offset` (rad) more than the truth.
    EncoderOffset(usize, f64),
}

/// One simulated frame.
#[derive(Debug, Clone)]
pub struct SimFrame {
    /// The picture.
    pub image: GrayImage,
    /// Time, s.
    pub t_secs: f64,
    /// What the encoders said, rad.
    pub q_reading: Joints,
    /// What the joints were, rad (truth).
    pub q_true: Joints,
}

/// Frames of the healthy arm at `n` well-conditioned poses (one frame each), chosen from the
/// nominal model as the pipeline would.
pub fn calibration_frames(cell: &SimCell, n: usize, seed: u64) -> Vec<SimFrame> {
    let nominal = &cell.nominal;
    let poses = choose_poses(
        &cell.robot,
        &nominal.intrinsics,
        &nominal.hand_eye,
        cell.config.tag_size_m,
        &cell.robot.home,
        n,
        seed,
    );
    let mut rng = SplitMix64::new(seed ^ 0xCA1);
    poses
        .iter()
        .enumerate()
        .map(|(i, q)| SimFrame {
            image: cell.render(q, &mut rng),
            t_secs: i as f64 * 2.0,
            q_reading: cell.readings(q, &[], &mut rng),
            q_true: *q,
        })
        .collect()
}

/// Frames of the faulty arm: it stopped at home with the fault; the healthy joints then visit
/// three nearby configurations (the encoder-offset joint moves too). When the first frame shows
/// no tag, the pipeline's view proposal (from the calibration, for every angle within 15 deg of
/// the controller's last command to the joint) moves the healthy joints first.
pub fn recovery_frames(
    cell: &SimCell,
    fault: &SimFault,
    frames: usize,
    seed: u64,
    detector: &TagDetector,
    calibration: Option<&Cell>,
) -> Result<Vec<SimFrame>, VisionError> {
    recovery_frames_in(cell, fault, (frames, 3), seed, detector, calibration)
}

/// [`recovery_frames`] with `configs` configurations (1: the frames where the arm stopped only;
/// more: the healthy joints then visit `configs - 1` others, within 6 deg of it), the frames
/// spread evenly over them.
pub fn recovery_frames_in(
    cell: &SimCell,
    fault: &SimFault,
    (frames, configs): (usize, usize),
    seed: u64,
    detector: &TagDetector,
    calibration: Option<&Cell>,
) -> Result<Vec<SimFrame>, VisionError> {
    let robot = &cell.robot;
    let mut rng = SplitMix64::new(seed ^ 0x2EC);
    let mut base = robot.home;
    let mut dead: Vec<(usize, f64)> = Vec::new();
    match fault {
        SimFault::Locked(locks) => {
            for &(j, a) in locks {
                base[j] = a;
                dead.push((j, rng.range(-std::f64::consts::PI, std::f64::consts::PI)));
            }
        }
        SimFault::EncoderOffset(_, _) => {}
    }
    let locked: Vec<usize> = dead.iter().map(|d| d.0).collect();
    let read = |q: &Joints, rng: &mut SplitMix64| -> Joints {
        let mut r = cell.readings(q, &dead, rng);
        if let SimFault::EncoderOffset(j, off) = fault {
            r[*j] += off;
        }
        r
    };
    // Does the pipeline see the tag where the arm stopped?
    let first = cell.render(&base, &mut rng);
    let seen = detector
        .detect(&first)?
        .iter()
        .any(|d| d.id == cell.config.tag_id || cell.cube_ids().contains(&d.id));
    if !seen {
        if let (Some(&j), Some(c)) = (locked.first(), calibration) {
            let reading = read(&base, &mut rng);
            // The controller knows where it last commanded the joint: it locked within 15 deg
            // of that (the arm had stopped at home with the joint where the fault left it).
            let last_command = base[j];
            let margin = 15f64.to_radians();
            let (lo, hi) = robot.joints[j]
                .limits
                .unwrap_or((f64::NEG_INFINITY, f64::INFINITY));
            let range = (
                (last_command - margin).max(lo),
                (last_command + margin).min(hi),
            );
            if let Some(p) = propose_view(robot, c, &reading, j, range, seed) {
                for (i, (b, pq)) in base.iter_mut().zip(p.q).enumerate() {
                    if !locked.contains(&i) {
                        *b = pq;
                    }
                }
            }
        }
    }
    let configs: Vec<Joints> = (0..configs.max(1))
        .map(|c| {
            let mut q = base;
            if c > 0 {
                for (i, qi) in q.iter_mut().enumerate() {
                    if !locked.contains(&i) {
                        *qi += rng.range(-6.0, 6.0).to_radians();
                    }
                }
            }
            q
        })
        .collect();
    let mut out = Vec::with_capacity(frames);
    for k in 0..frames {
        let q = configs[(k * configs.len()) / frames.max(1)];
        let q = if robot.check_joints(&q).is_ok() {
            q
        } else {
            base
        };
        out.push(SimFrame {
            image: cell.render(&q, &mut rng),
            t_secs: k as f64 / cell.config.fps,
            q_reading: read(&q, &mut rng),
            q_true: q,
        });
    }
    Ok(out)
}

/// `truth.json`.
#[derive(Debug, Serialize)]
pub struct Truth {
    /// The staged fault.
    pub fault: TruthFault,
    /// The true camera pose.
    pub base_from_camera: [[f64; 4]; 4],
    /// The true tag mounting.
    pub tool_from_tag: [[f64; 4]; 4],
    /// The true intrinsics.
    pub intrinsics: vlink_engine::camera::Intrinsics,
    /// The true joints of each recovery frame, deg.
    pub recovery_q_true_deg: Vec<[f64; 6]>,
}

/// The fault in `truth.json`.
#[derive(Debug, Serialize)]
pub struct TruthFault {
    /// "locked" or "encoder_offset".
    pub kind: &'static str,
    /// [{"joint", "angle_deg" | "offset_deg"}].
    pub joints: Vec<serde_json::Value>,
}

fn write_frames(dir: &Path, cell: &SimCell, frames: &[SimFrame]) -> Result<(), VisionError> {
    let tag = TagSpec {
        family: cell.config.family.clone(),
        id: cell.config.tag_id,
        size_m: cell.config.tag_size_m,
        cube: cell
            .cube_ids()
            .iter()
            .zip(cell.layout())
            .map(|(&id, t)| crate::bundle::CubeTag {
                id,
                tag0_from_tag: to_rows(t),
            })
            .collect(),
    };
    let mut w = BundleWriter::create(dir, &cell.nominal.intrinsics, &tag)?;
    for f in frames {
        w.push(&f.image, f.t_secs, f.q_reading.map(f64::to_degrees))?;
    }
    Ok(())
}

/// Writes `out/calibration`, `out/recovery` and `out/truth.json`.
pub fn write_run(
    cell: &SimCell,
    fault: &SimFault,
    calibration_poses: usize,
    frames: usize,
    seed: u64,
    detector: &TagDetector,
    out: &Path,
) -> Result<(usize, usize), VisionError> {
    let cal = calibration_frames(cell, calibration_poses, seed);
    let rec = recovery_frames(cell, fault, frames, seed, detector, None)?;
    write_frames(&out.join("calibration"), cell, &cal)?;
    write_frames(&out.join("recovery"), cell, &rec)?;
    let truth = cell.truth();
    let fault_json = match fault {
        SimFault::Locked(l) => TruthFault {
            kind: "locked",
            joints: l
                .iter()
                .map(|(j, a)| serde_json::json!({"joint": j + 1, "angle_deg": a.to_degrees()}))
                .collect(),
        },
        SimFault::EncoderOffset(j, o) => TruthFault {
            kind: "encoder_offset",
            joints: vec![serde_json::json!({"joint": j + 1, "offset_deg": o.to_degrees()})],
        },
    };
    let t = Truth {
        fault: fault_json,
        base_from_camera: to_rows(&truth.hand_eye.base_from_camera),
        tool_from_tag: to_rows(&truth.hand_eye.tool_from_tag),
        intrinsics: truth.intrinsics,
        recovery_q_true_deg: rec.iter().map(|f| f.q_true.map(f64::to_degrees)).collect(),
    };
    let text = serde_json::to_string_pretty(&t).map_err(|e| VisionError::Format {
        path: "truth.json".into(),
        detail: e.to_string(),
    })?;
    std::fs::write(out.join("truth.json"), text).map_err(|e| VisionError::Io {
        path: out.join("truth.json").to_string_lossy().into(),
        detail: e.to_string(),
    })?;
    Ok((cal.len(), rec.len()))
}
