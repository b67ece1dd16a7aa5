//! `vlink detect`, `calibrate`, `recover`, `simulate` and `bench vision|recover`.

use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vlink_engine::recover::propose_view;
use vlink_engine::Robot;
use vlink_vision::bundle::{Bundle, HandEyeFile};
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::image::GrayImage;
use vlink_vision::pipeline::{self, FaultKind};
use vlink_vision::{camera_info, evaluate, pose, sim, simulate};

fn detector(family: &str) -> Result<TagDetector, String> {
    TagDetector::spawn(&DetectorConfig {
        family: family.to_string(),
        ..DetectorConfig::default()
    })
    .map_err(|e| e.to_string())
}

#[derive(Serialize)]
struct DetectionOut {
    id: u32,
    family: String,
    corners_px: [[f64; 2]; 4],
    hamming: u32,
    decision_margin: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    camera_from_tag: Option<[[f64; 4]; 4]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reprojection_px: Option<f64>,
}

#[derive(Serialize)]
struct ImageOut {
    image: String,
    detections: Vec<DetectionOut>,
}

#[derive(Serialize)]
struct DetectOut {
    images: Vec<ImageOut>,
}

/// `vlink detect`.
pub fn detect(
    images: &[PathBuf],
    family: &str,
    camera: Option<&Path>,
    tag_size: Option<f64>,
    json: bool,
) -> Result<(), String> {
    vlink_vision::tag::check_family(family).map_err(|e| format!("--family: {e}"))?;
    let k = match (camera, tag_size) {
        (Some(c), Some(s)) => {
            if !(s.is_finite() && s > 0.0 && s < 2.0) {
                return Err(format!("--tag-size: must be in (0, 2) m, got {s}"));
            }
            Some((
                camera_info::read(c).map_err(|e| format!("--camera: {e}"))?,
                s,
            ))
        }
        (None, None) => None,
        _ => return Err("--camera and --tag-size go together (both give the pose)".into()),
    };
    if images.is_empty() {
        return Err("give at least one image".into());
    }
    let det = detector(family)?;
    let mut out = DetectOut { images: Vec::new() };
    for path in images {
        let image = GrayImage::read(path).map_err(|e| e.to_string())?;
        let found = det.detect(&image).map_err(|e| e.to_string())?;
        let detections = found
            .into_iter()
            .map(|d| {
                let p = k
                    .as_ref()
                    .and_then(|(k, s)| pose::solve(k, &d.corners_opencv(), *s).ok());
                DetectionOut {
                    id: d.id,
                    family: d.family.clone(),
                    corners_px: d.corners_px,
                    hamming: d.hamming,
                    decision_margin: d.decision_margin,
                    camera_from_tag: p.map(|p| vlink_vision::bundle::to_rows(&p.camera_from_tag)),
                    reprojection_px: p.map(|p| p.reprojection_px),
                }
            })
            .collect();
        out.images.push(ImageOut {
            image: path.to_string_lossy().into(),
            detections,
        });
    }
    if json {
        return crate::print_json(&out).map_err(|e| e.0);
    }
    for im in &out.images {
        println!("{}: {} tag(s)", im.image, im.detections.len());
        for d in &im.detections {
            let c = d.corners_px;
            print!("  {} id {} margin {:.1} hamming {} corners ({:.1},{:.1}) ({:.1},{:.1}) ({:.1},{:.1}) ({:.1},{:.1})", d.family, d.id, d.decision_margin, d.hamming, c[0][0], c[0][1], c[1][0], c[1][1], c[2][0], c[2][1], c[3][0], c[3][1]);
            if let Some(t) = d.camera_from_tag {
                print!(" at ({:.4}, {:.4}, {:.4}) m", t[0][3], t[1][3], t[2][3]);
            }
            println!();
        }
    }
    Ok(())
}

#[derive(Serialize)]
struct ResidualOut {
    mean_mm: f64,
    max_mm: f64,
    mean_deg: f64,
    max_deg: f64,
    rms_px: f64,
}

impl From<vlink_engine::handeye::Residuals> for ResidualOut {
    fn from(r: vlink_engine::handeye::Residuals) -> Self {
        Self {
            mean_mm: r.mean_m * 1e3,
            max_mm: r.max_m * 1e3,
            mean_deg: r.mean_rad.to_degrees(),
            max_deg: r.max_rad.to_degrees(),
            rms_px: r.rms_px,
        }
    }
}

#[derive(Serialize)]
struct MethodOut {
    method: String,
    ok: bool,
    error: Option<String>,
    closed_form: Option<ResidualOut>,
    refined: Option<ResidualOut>,
    warning: Option<String>,
}

#[derive(Serialize)]
struct CoverageOut {
    max_pair_rotation_deg: f64,
    mean_tilt_deg: f64,
    image_coverage: f64,
}

#[derive(Serialize)]
struct CalibrateOut {
    samples: usize,
    undetected: usize,
    refused: Vec<String>,
    coverage: CoverageOut,
    chosen: String,
    base_from_camera: [[f64; 4]; 4],
    tool_from_tag: [[f64; 4]; 4],
    residuals: ResidualOut,
    methods: Vec<MethodOut>,
    written: String,
}

/// `vlink calibrate`.
pub fn calibrate(
    robot: &Robot,
    dir: &Path,
    method: Option<&str>,
    json: bool,
) -> Result<(), String> {
    let bundle = Bundle::read(dir).map_err(|e| e.to_string())?;
    if let Some(m) = method {
        if !vlink_vision::handeye::METHODS.contains(&m) {
            return Err(format!(
                "--method: unknown method '{m}'; known: {}",
                vlink_vision::handeye::METHODS.join(", ")
            ));
        }
    }
    let det = detector(&bundle.tag.family)?;
    let methods: Vec<&str> = method.into_iter().collect();
    let (cal, used) = pipeline::calibrate_bundle(robot, &bundle, &det, &methods, true)
        .map_err(|e| e.to_string())?;
    let file = HandEyeFile::new(
        &cal.hand_eye,
        Some(cal.chosen.clone()),
        Some(&cal.intrinsics),
        cal.uncertainty.as_ref(),
    );
    file.write(&bundle.handeye_path())
        .map_err(|e| e.to_string())?;
    let out = CalibrateOut {
        samples: used.used,
        undetected: used.undetected,
        refused: used.refused.clone(),
        coverage: CoverageOut {
            max_pair_rotation_deg: used.coverage.max_pair_rotation_rad.to_degrees(),
            mean_tilt_deg: used.coverage.mean_tilt_rad.to_degrees(),
            image_coverage: used.coverage.image_coverage,
        },
        chosen: cal.chosen.clone(),
        base_from_camera: file.base_from_camera,
        tool_from_tag: file.tool_from_tag,
        residuals: cal.residuals.into(),
        methods: cal
            .methods
            .iter()
            .map(|m| MethodOut {
                method: m.method.clone(),
                ok: m.closed_form.is_ok(),
                error: m.closed_form.as_ref().err().cloned(),
                closed_form: m.closed_form_residuals.map(Into::into),
                refined: m.refined_residuals.map(Into::into),
                warning: m.warning.clone(),
            })
            .collect(),
        written: bundle.handeye_path().to_string_lossy().into(),
    };
    if json {
        return crate::print_json(&out).map_err(|e| e.0);
    }
    println!(
        "{} samples ({} without the tag, {} near-duplicates refused); coverage: poses up to {:.0} deg apart, tag tilted {:.0} deg on average, {:.0} % of the image",
        out.samples,
        out.undetected,
        out.refused.len(),
        out.coverage.max_pair_rotation_deg,
        out.coverage.mean_tilt_deg,
        out.coverage.image_coverage * 100.0
    );
    for r in &out.refused {
        println!("  refused {r}");
    }
    println!("residuals per method (closed form -> refined on the pixels):");
    println!(
        "{:<11} {:>22} {:>22} {:>9}",
        "method", "mean mm / deg", "refined mm / deg", "rms px"
    );
    for m in &out.methods {
        match (&m.closed_form, &m.refined) {
            (Some(c), Some(r)) => println!(
                "{:<11} {:>22} {:>22} {:>9.3}",
                m.method,
                format!("{:.2} / {:.3}", c.mean_mm, c.mean_deg),
                format!("{:.2} / {:.3}", r.mean_mm, r.mean_deg),
                r.rms_px
            ),
            _ => println!(
                "{:<11} failed: {}",
                m.method,
                m.error.clone().unwrap_or_default()
            ),
        }
        if let Some(w) = &m.warning {
            println!("    warning: {w}");
        }
    }
    println!(
        "chosen: {} (rms {:.3} px); written to {}",
        out.chosen, out.residuals.rms_px, out.written
    );
    Ok(())
}

#[derive(Serialize)]
struct RankOut {
    joint: usize,
    score: f64,
    angle_deg: f64,
}

#[derive(Serialize)]
struct HistoryOut {
    frames: usize,
    angle_deg: f64,
    ci95_deg: f64,
}

#[derive(Serialize)]
struct ProposalOut {
    q_deg: [f64; 6],
    visible_fraction: f64,
}

#[derive(Serialize)]
struct RecoverOut {
    status: &'static str,
    joint: Option<usize>,
    joints: Vec<usize>,
    kind: &'static str,
    angle_deg: Option<f64>,
    angles_deg: Vec<f64>,
    offset_deg: Option<f64>,
    ci95_deg: Option<f64>,
    frames_used: usize,
    frames_total: usize,
    rms_px: Option<f64>,
    ranking: Vec<RankOut>,
    virtual_link_mean_deg: Option<f64>,
    history: Vec<HistoryOut>,
    converged_at_frame: Option<usize>,
    detail: Option<String>,
    proposal: Option<ProposalOut>,
}

fn circular_mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let (s, c) = v
        .iter()
        .fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
    Some(f64::atan2(s, c))
}

/// `vlink recover`.
pub fn recover(
    robot: &Robot,
    dir: &Path,
    handeye: Option<&Path>,
    joints: &[usize],
    kind: FaultKind,
    json: bool,
) -> Result<(), String> {
    let bundle = Bundle::read(dir).map_err(|e| e.to_string())?;
    let he_path = match handeye {
        Some(p) => p.to_path_buf(),
        None => [bundle.handeye_path(), dir.join("..").join("calibration").join("handeye.json")]
            .into_iter()
            .find(|p| p.is_file())
            .ok_or_else(|| format!("no handeye.json in {} or beside it: run vlink calibrate on a calibration bundle and pass --handeye", dir.display()))?,
    };
    let he = HandEyeFile::read(&he_path).map_err(|e| format!("--handeye: {e}"))?;
    let cell = pipeline::cell_from(&bundle, &he).map_err(|e| e.to_string())?;
    let det = detector(&bundle.tag.family)?;
    let observed = pipeline::observe_bundle(&bundle, &det, &cell.intrinsics, None)
        .map_err(|e| e.to_string())?;
    let kind_name = match kind {
        FaultKind::Locked => "locked",
        FaultKind::EncoderOffset => "encoder_offset",
    };
    let zero_based: Vec<usize> = joints.iter().map(|j| j - 1).collect();
    let mut out = RecoverOut {
        status: "ok",
        joint: None,
        joints: Vec::new(),
        kind: kind_name,
        angle_deg: None,
        angles_deg: Vec::new(),
        offset_deg: None,
        ci95_deg: None,
        frames_used: 0,
        frames_total: observed.len(),
        rms_px: None,
        ranking: Vec::new(),
        virtual_link_mean_deg: None,
        history: Vec::new(),
        converged_at_frame: None,
        detail: None,
        proposal: None,
    };
    match pipeline::recover(
        robot,
        &cell,
        &observed,
        &zero_based,
        kind,
        0.05f64.to_radians(),
    ) {
        Ok(r) => {
            let one_based: Vec<usize> = r.joints.iter().map(|j| j + 1).collect();
            out.joint = one_based.first().copied();
            out.joints = one_based;
            match kind {
                FaultKind::Locked => {
                    out.angles_deg = r.fit.params.iter().map(|a| a.to_degrees()).collect();
                    out.angle_deg = out.angles_deg.first().copied();
                }
                FaultKind::EncoderOffset => out.offset_deg = Some(-r.fit.params[0].to_degrees()),
            }
            out.ci95_deg = r.fit.ci95.iter().map(|c| c.to_degrees()).reduce(f64::max);
            out.frames_used = r.fit.frames_used;
            out.rms_px = Some(r.fit.rms_px);
            out.ranking = r
                .ranking
                .iter()
                .map(|h| RankOut {
                    joint: h.joint + 1,
                    score: h.rms_px,
                    angle_deg: h.angle.to_degrees(),
                })
                .collect();
            out.virtual_link_mean_deg = circular_mean(&r.virtual_link).map(f64::to_degrees);
            out.history = r
                .history
                .iter()
                .map(|(n, a, c)| HistoryOut {
                    frames: *n,
                    angle_deg: a.to_degrees(),
                    ci95_deg: c.to_degrees(),
                })
                .collect();
            out.converged_at_frame = r.converged_at;
        }
        Err(e) => {
            out.status = "no_view";
            out.detail = Some(e.to_string());
            if let (Some(&j), Some(last)) = (zero_based.first(), observed.last()) {
                let range = robot.joints[j]
                    .limits
                    .unwrap_or((-std::f64::consts::PI, std::f64::consts::PI));
                out.proposal =
                    propose_view(robot, &cell, &last.q_reading, j, range, 1).map(|p| ProposalOut {
                        q_deg: p.q.map(f64::to_degrees),
                        visible_fraction: p.visible_fraction,
                    });
            }
        }
    }
    if json {
        return crate::print_json(&out).map_err(|e| e.0);
    }
    if out.status != "ok" {
        println!("no estimate: {}", out.detail.clone().unwrap_or_default());
        match &out.proposal {
            Some(p) => println!("move the healthy joints to {:?} deg: the tag is then in view for {:.0} % of the joint's possible angles", p.q_deg.map(|a| (a * 10.0).round() / 10.0), p.visible_fraction * 100.0),
            None if zero_based.is_empty() => println!("name the broken joint with --joint for a proposal that brings the tag into view"),
            None => println!("no motion of the healthy joints brings the tag into view"),
        }
        return Ok(());
    }
    match kind {
        FaultKind::Locked => println!(
            "joint {} {}: {} deg +- {:.4} deg (95 %), {} of {} frames, rms {:.3} px",
            out.joints
                .iter()
                .map(|j| j.to_string())
                .collect::<Vec<_>>()
                .join(" and "),
            kind_name,
            out.angles_deg
                .iter()
                .map(|a| format!("{a:.4}"))
                .collect::<Vec<_>>()
                .join(", "),
            out.ci95_deg.unwrap_or(f64::NAN),
            out.frames_used,
            out.frames_total,
            out.rms_px.unwrap_or(f64::NAN)
        ),
        FaultKind::EncoderOffset => println!(
            "joint {} encoder reads {:.4} deg off (+- {:.4} deg, 95 %), {} of {} frames",
            out.joint.unwrap_or(0),
            out.offset_deg.unwrap_or(f64::NAN),
            out.ci95_deg.unwrap_or(f64::NAN),
            out.frames_used,
            out.frames_total
        ),
    }
    if let Some(v) = out.virtual_link_mean_deg {
        println!("the paper's per-frame eq. 6 (atan2), averaged: {v:.4} deg");
    }
    println!("ranking (rms px with that joint free):");
    for r in &out.ranking {
        println!(
            "  joint {}: {:.3} px (angle {:.2} deg)",
            r.joint, r.score, r.angle_deg
        );
    }
    Ok(())
}

/// `vlink simulate`.
#[allow(clippy::too_many_arguments)]
pub fn simulate(
    cube: bool,
    robot: &Robot,
    joints: &[usize],
    angles_deg: &[f64],
    offset_deg: Option<f64>,
    frames: usize,
    poses: usize,
    seed: u64,
    out: &Path,
) -> Result<(), String> {
    if out.join("calibration").join("samples.jsonl").exists()
        || out.join("recovery").join("samples.jsonl").exists()
    {
        return Err(format!(
            "{} already holds a simulated run; choose another directory",
            out.display()
        ));
    }
    let config = sim::SimConfig {
        seed,
        cube,
        ..sim::SimConfig::default()
    };
    let cell = sim::SimCell::new(robot.clone(), config).map_err(|e| e.to_string())?;
    let fault = match offset_deg {
        Some(o) => {
            if joints.len() != 1 {
                return Err("--offset: one joint at a time".into());
            }
            simulate::SimFault::EncoderOffset(joints[0] - 1, o.to_radians())
        }
        None => {
            if joints.len() != angles_deg.len() {
                return Err(format!(
                    "--angle: give one angle per joint ({} joints, {} angles)",
                    joints.len(),
                    angles_deg.len()
                ));
            }
            let mut locks = vlink_engine::Locks::none();
            for (j, a) in joints.iter().zip(angles_deg) {
                locks = locks
                    .with(robot, *j, a.to_radians())
                    .map_err(|e| format!("--angle: {e}"))?;
            }
            simulate::SimFault::Locked(
                joints
                    .iter()
                    .zip(angles_deg)
                    .map(|(j, a)| (j - 1, a.to_radians()))
                    .collect(),
            )
        }
    };
    let det = detector(&cell.config.family)?;
    let (c, r) = simulate::write_run(&cell, &fault, poses, frames, seed, &det, out)
        .map_err(|e| e.to_string())?;
    println!(
        "wrote {}/calibration ({c} samples), {}/recovery ({r} frames) and {}/truth.json",
        out.display(),
        out.display(),
        out.display()
    );
    Ok(())
}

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
pub fn bench_vision(robot: &Robot, frames: usize, json: bool) -> Result<(), String> {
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
    if json {
        return crate::print_json(&out).map_err(|e| e.0);
    }
    println!("detection + pose per 640x480 frame, {} frames:", out.frames);
    println!(
        "  search window: median {:.2} ms, p95 {:.2} ms ({:.0} % of frames found in the window)",
        out.window_median_ms,
        out.window_p95_ms,
        out.window_hit_rate * 100.0
    );
    println!(
        "  full frame:    median {:.2} ms (decimation 1), {:.2} ms (decimation 2)",
        out.full_frame_median_ms, out.full_frame_decimate2_median_ms
    );
    println!(
        "  rendering the simulated frame: median {:.2} ms",
        out.render_median_ms
    );
    Ok(())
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
    joint: usize,
    true_angle_deg: f64,
    estimate_deg: Option<f64>,
    error_deg: Option<f64>,
    ci95_deg: Option<f64>,
    frames_used: usize,
    failure: Option<String>,
}

#[derive(Serialize)]
struct RecoverBench {
    calibration_method: String,
    hand_eye_camera_error_mm: f64,
    hand_eye_camera_error_deg: f64,
    hand_eye_tag_error_mm: f64,
    hand_eye_tag_error_deg: f64,
    frames_per_trial: usize,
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

/// `vlink bench recover`: locked-angle accuracy on the simulated cell.
pub fn bench_recover(
    cube: bool,
    robot: &Robot,
    angles_per_joint: usize,
    frames: usize,
    json: bool,
) -> Result<(), String> {
    let config = sim::SimConfig {
        cube,
        ..sim::SimConfig::default()
    };
    let cell = sim::SimCell::new(robot.clone(), config).map_err(|e| e.to_string())?;
    let det = detector("tag36h11")?;
    let (cal, acc) = evaluate::calibrate_cell(&cell, &det, CALIBRATION_POSES, 7, true)
        .map_err(|e| e.to_string())?;
    let mut trials = Vec::new();
    for j in 0..6 {
        for (i, a) in evaluate::trial_angles(&cell, j, angles_per_joint)
            .into_iter()
            .enumerate()
        {
            trials.push(
                evaluate::trial(&cell, &det, &cal, j, a, frames, 1000 + (j * 100 + i) as u64)
                    .map_err(|e| e.to_string())?,
            );
        }
    }
    let all: Vec<&evaluate::Trial> = trials.iter().collect();
    let out = RecoverBench {
        calibration_method: cal.chosen.clone(),
        hand_eye_camera_error_mm: acc.camera_m * 1e3,
        hand_eye_camera_error_deg: acc.camera_rad.to_degrees(),
        hand_eye_tag_error_mm: acc.tag_m * 1e3,
        hand_eye_tag_error_deg: acc.tag_rad.to_degrees(),
        frames_per_trial: frames,
        all: stats(0, &all),
        joints: (0..6)
            .map(|j| {
                stats(
                    j + 1,
                    &trials.iter().filter(|t| t.joint == j).collect::<Vec<_>>(),
                )
            })
            .collect(),
        trials: trials
            .iter()
            .map(|t| TrialOut {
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
    if json {
        return crate::print_json(&out).map_err(|e| e.0);
    }
    println!(
        "hand-eye ({}), from {} simulated samples, against the truth: camera {:.2} mm / {:.3} deg, tag {:.2} mm / {:.3} deg",
        out.calibration_method, CALIBRATION_POSES, out.hand_eye_camera_error_mm, out.hand_eye_camera_error_deg, out.hand_eye_tag_error_mm, out.hand_eye_tag_error_deg
    );
    println!(
        "locked-angle recovery, {frames} frames per trial, {angles_per_joint} angles per joint:"
    );
    println!(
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
    );
    for s in out.joints.iter().chain(std::iter::once(&out.all)) {
        let name = if s.joint == 0 {
            "all".to_string()
        } else {
            s.joint.to_string()
        };
        println!(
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
        );
    }
    Ok(())
}
