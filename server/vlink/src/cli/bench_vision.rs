//! `vlink bench vision` and `vlink bench recover`: the camera's timings, and the locked-angle
//! accuracy on the simulated cell.

use super::failure::Failure;
use super::output;
use super::vision::detector;
use serde::Serialize;
use std::time::Instant;
use vlink_engine::Robot;
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::{evaluate, pipeline, pose, sim};

#[derive(Serialize)]
struct VisionBench {
    frames: usize,
    window_median_ms: f64,
    window_p95_ms: f64,
    window_hit_rate: f64,
    full_frame_median_ms: f64,
    full_frame_decimate2_median_ms: f64,
    render_median_ms: f64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[((v.len() as f64 * p) as usize).min(v.len() - 1)]
    }
}

/// `vlink bench vision`: detection plus pose per 640x480 frame.
pub(crate) fn vision(robot: &Robot, frames: usize, json: bool) -> Result<(), Failure> {
    let cell =
        sim::SimCell::new(robot.clone(), sim::SimConfig::default()).map_err(|e| e.to_string())?;
    let k = cell.nominal.intrinsics;
    let mut rng = vlink_engine::rng::SplitMix64::new(5);
    // The arm moving slowly through its calibration poses' neighbourhood.
    let mut images = Vec::new();
    let mut render = Vec::new();
    for i in 0..frames {
        let mut q = robot.home;
        q[0] += 0.002 * i as f64;
        q[4] += 0.003 * i as f64;
        let t = Instant::now();
        images.push(cell.render(&q, &mut rng));
        render.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let det = detector("tag36h11")?;
    let det2 = TagDetector::spawn(&DetectorConfig {
        decimation: 2.0,
        ..DetectorConfig::default()
    })
    .map_err(|e| e.to_string())?;
    let mut tracker = pipeline::Tracker::new(&det, k, 0, 0.03, None);
    let (mut win, mut full, mut full2) = (Vec::new(), Vec::new(), Vec::new());
    let mut hits = 0;
    for (i, im) in images.iter().enumerate() {
        let t = Instant::now();
        let o = tracker
            .observe(im, &robot.home, i as f64)
            .map_err(|e| e.to_string())?;
        win.push(t.elapsed().as_secs_f64() * 1e3);
        if o.windowed && o.pose.is_some() {
            hits += 1;
        }
        let t = Instant::now();
        let d = det.detect(im).map_err(|e| e.to_string())?;
        if let Some(d) = d.first() {
            let _ = pose::solve(&k, &d.corners_opencv(), 0.03);
        }
        full.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let d = det2.detect(im).map_err(|e| e.to_string())?;
        if let Some(d) = d.first() {
            let _ = pose::solve(&k, &d.corners_opencv(), 0.03);
        }
        full2.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let out = VisionBench {
        frames,
        window_median_ms: median(&mut win.clone()),
        window_p95_ms: pct(&mut win, 0.95),
        window_hit_rate: hits as f64 / frames.max(1) as f64,
        full_frame_median_ms: median(&mut full),
        full_frame_decimate2_median_ms: median(&mut full2),
        render_median_ms: median(&mut render),
    };
    output::emit(json, &out, |w| {
        writeln!(
            w,
            "detection + pose per 640x480 frame, {} frames:",
            out.frames
        )?;
        writeln!(
            w,
            "  search window: median {:.2} ms, p95 {:.2} ms ({:.0} % of frames found in the window)",
            out.window_median_ms,
            out.window_p95_ms,
            out.window_hit_rate * 100.0
        )?;
        writeln!(
            w,
            "  full frame:    median {:.2} ms (decimation 1), {:.2} ms (decimation 2)",
            out.full_frame_median_ms, out.full_frame_decimate2_median_ms
        )?;
        writeln!(
            w,
            "  rendering the simulated frame: median {:.2} ms",
            out.render_median_ms
        )?;
        Ok(())
    })
}

#[derive(Serialize)]
struct JointStats {
    joint: usize,
    trials: usize,
    no_view: usize,
    median_error_deg: f64,
    p95_error_deg: f64,
    max_error_deg: f64,
    ci95_coverage: f64,
    ranked_first: f64,
    paper_eq6_median_error_deg: f64,
    median_secs: f64,
}

#[derive(Serialize)]
struct TrialOut {
    cell: u64,
    joint: usize,
    true_angle_deg: f64,
    estimate_deg: Option<f64>,
    error_deg: Option<f64>,
    ci95_deg: Option<f64>,
    frames_used: usize,
    failure: Option<String>,
}

/// One simulated cell of the benchmark and how far its calibration is from its truth.
#[derive(Serialize)]
struct CellOut {
    seed: u64,
    calibration_method: String,
    hand_eye_camera_error_mm: f64,
    hand_eye_camera_error_deg: f64,
    hand_eye_tag_error_mm: f64,
    hand_eye_tag_error_deg: f64,
    rms_px: f64,
}

#[derive(Serialize)]
struct RecoverBench {
    frames_per_trial: usize,
    configurations_per_trial: usize,
    cells: Vec<CellOut>,
    all: JointStats,
    joints: Vec<JointStats>,
    trials: Vec<TrialOut>,
}

fn stats(joint: usize, trials: &[&evaluate::Trial]) -> JointStats {
    let ok: Vec<&&evaluate::Trial> = trials.iter().filter(|t| t.failure.is_none()).collect();
    let e: Vec<f64> = ok.iter().map(|t| t.error().to_degrees()).collect();
    let vl_errors: Vec<f64> = ok
        .iter()
        .filter(|t| t.virtual_link_mean.is_finite())
        .map(|t| {
            vlink_engine::robot::wrap_pi(t.virtual_link_mean - t.true_angle)
                .abs()
                .to_degrees()
        })
        .collect();
    let mut secs: Vec<f64> = ok.iter().map(|t| t.secs).collect();
    let covered = ok.iter().filter(|t| t.error() <= t.ci95).count();
    let first = ok.iter().filter(|t| t.ranked_first).count();
    let n = ok.len().max(1) as f64;
    JointStats {
        joint,
        trials: trials.len(),
        no_view: trials.len() - ok.len(),
        median_error_deg: median(&mut e.clone()),
        p95_error_deg: pct(&mut e.clone(), 0.95),
        max_error_deg: e.iter().copied().fold(f64::NAN, f64::max),
        ci95_coverage: covered as f64 / n,
        ranked_first: first as f64 / n,
        paper_eq6_median_error_deg: median(&mut vl_errors.clone()),
        median_secs: median(&mut secs),
    }
}

/// Calibration poses the recovery benchmark calibrates from (25: the camera's rotation needs
/// them; see docs/BENCHMARKS.md).
const CALIBRATION_POSES: usize = 25;

/// What `vlink bench recover` runs: `cells` simulated cells (seeds 1, 2, ...: each its own
/// camera placement, tag mounting and intrinsics), each calibrated from 25 samples, then
/// `angles` locked angles per joint, `frames` frames each over `configs` configurations.
pub(crate) struct RecoverCase {
    pub(crate) cube: bool,
    pub(crate) angles: usize,
    pub(crate) frames: usize,
    pub(crate) configs: usize,
    pub(crate) cells: usize,
}

/// `vlink bench recover`: locked-angle accuracy on simulated cells, against their truth.
pub(crate) fn recover(robot: &Robot, case: RecoverCase, json: bool) -> Result<(), Failure> {
    let RecoverCase {
        cube,
        angles: angles_per_joint,
        frames,
        configs,
        cells,
    } = case;
    let det = detector("tag36h11")?;
    let mut trials = Vec::new();
    let mut cells_out = Vec::new();
    for seed in 1..=cells as u64 {
        let config = sim::SimConfig {
            cube,
            seed,
            ..sim::SimConfig::default()
        };
        let cell = sim::SimCell::new(robot.clone(), config).map_err(|e| e.to_string())?;
        let (cal, acc) = evaluate::calibrate_cell(&cell, &det, CALIBRATION_POSES, 7, true)
            .map_err(|e| e.to_string())?;
        cells_out.push(CellOut {
            seed,
            calibration_method: cal.chosen.clone(),
            hand_eye_camera_error_mm: acc.camera_m * 1e3,
            hand_eye_camera_error_deg: acc.camera_rad.to_degrees(),
            hand_eye_tag_error_mm: acc.tag_m * 1e3,
            hand_eye_tag_error_deg: acc.tag_rad.to_degrees(),
            rms_px: cal.residuals.rms_px,
        });
        for j in 0..6 {
            for (i, a) in evaluate::trial_angles(&cell, j, angles_per_joint)
                .into_iter()
                .enumerate()
            {
                let trial_seed = 1000 * seed + (j * 100 + i) as u64;
                let t = evaluate::trial(&cell, &det, &cal, (j, a), (frames, configs), trial_seed)
                    .map_err(|e| e.to_string())?;
                trials.push((seed, t));
            }
        }
    }
    let all: Vec<&evaluate::Trial> = trials.iter().map(|(_, t)| t).collect();
    let out = RecoverBench {
        frames_per_trial: frames,
        configurations_per_trial: configs,
        cells: cells_out,
        all: stats(0, &all),
        joints: (0..6)
            .map(|j| {
                stats(
                    j + 1,
                    &all.iter()
                        .filter(|t| t.joint == j)
                        .copied()
                        .collect::<Vec<_>>(),
                )
            })
            .collect(),
        trials: trials
            .iter()
            .map(|(cell, t)| TrialOut {
                cell: *cell,
                joint: t.joint + 1,
                true_angle_deg: t.true_angle.to_degrees(),
                estimate_deg: t.failure.is_none().then(|| t.estimate.to_degrees()),
                error_deg: t.failure.is_none().then(|| t.error().to_degrees()),
                ci95_deg: t.failure.is_none().then(|| t.ci95.to_degrees()),
                frames_used: t.frames_used,
                failure: t.failure.clone(),
            })
            .collect(),
    };
    output::emit(json, &out, |w| {
        for c in &out.cells {
            writeln!(
                w,
                "cell {}: hand-eye ({}), from {} simulated samples, against the truth: camera {:.2} mm / {:.3} deg, tag {:.2} mm / {:.3} deg, {:.3} px RMS",
                c.seed, c.calibration_method, CALIBRATION_POSES, c.hand_eye_camera_error_mm, c.hand_eye_camera_error_deg, c.hand_eye_tag_error_mm, c.hand_eye_tag_error_deg, c.rms_px
            )?;
        }
        writeln!(
            w,
            "locked-angle recovery over {cells} cells, {frames} frames over {configs} configurations per trial, {angles_per_joint} angles per joint:"
        )?;
        writeln!(
            w,
            "{:<6} {:>7} {:>8} {:>11} {:>9} {:>9} {:>10} {:>8} {:>12} {:>8}",
            "joint",
            "trials",
            "no view",
            "median deg",
            "p95 deg",
            "max deg",
            "ci95 cover",
            "ranked",
            "eq.6 median",
            "secs"
        )?;
        for s in out.joints.iter().chain(std::iter::once(&out.all)) {
            let name = if s.joint == 0 {
                "all".to_string()
            } else {
                s.joint.to_string()
            };
            writeln!(
                w,
                "{:<6} {:>7} {:>8} {:>11.4} {:>9.4} {:>9.4} {:>9.0}% {:>7.0}% {:>12.4} {:>8.3}",
                name,
                s.trials,
                s.no_view,
                s.median_error_deg,
                s.p95_error_deg,
                s.max_error_deg,
                s.ci95_coverage * 100.0,
                s.ranked_first * 100.0,
                s.paper_eq6_median_error_deg,
                s.median_secs
            )?;
        }
        Ok(())
    })
}
