//! `vlink detect`, `calibrate` and `simulate`: the camera's side of the cell. `vlink recover` is
//! `recover`; `vlink bench vision|recover` is `bench_vision`.

use super::args::{CalibrateArgs, DetectArgs, ExportArgs, SimulateArgs};
use super::failure::Failure;
use super::output;
use super::parse::{self, number};
use serde::Serialize;
use vlink_vision::bundle::{Bundle, HandEyeFile};
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::image::GrayImage;
use vlink_vision::pipeline;
use vlink_vision::{camera_info, pose, sim, simulate};

/// A tag detector for `family`, with the default settings.
pub(crate) fn detector(family: &str) -> Result<TagDetector, String> {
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
pub(crate) fn detect(cmd: DetectArgs) -> Result<(), Failure> {
    let tag_size = match cmd.tag_size {
        Some(t) => Some(number("--tag-size", &t)?),
        None => None,
    };
    vlink_vision::tag::check_family(&cmd.family).map_err(|e| format!("--family: {e}"))?;
    let k = match (cmd.camera.as_deref(), tag_size) {
        (Some(c), Some(s)) => {
            if !(s.is_finite() && s > 0.0 && s < 2.0) {
                return Err(format!("--tag-size: must be in (0, 2) m, got {s}").into());
            }
            Some((
                camera_info::read(c).map_err(|e| format!("--camera: {e}"))?,
                s,
            ))
        }
        (None, None) => None,
        _ => {
            return Err("--camera and --tag-size go together (both give the pose)"
                .to_string()
                .into())
        }
    };
    if cmd.images.is_empty() {
        return Err("give at least one image".to_string().into());
    }
    let det = detector(&cmd.family)?;
    let mut out = DetectOut { images: Vec::new() };
    for path in &cmd.images {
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
    output::emit(cmd.json, &out, |w| {
        for im in &out.images {
            writeln!(w, "{}: {} tag(s)", im.image, im.detections.len())?;
            for d in &im.detections {
                let c = d.corners_px;
                write!(w, "  {} id {} margin {:.1} hamming {} corners ({:.1},{:.1}) ({:.1},{:.1}) ({:.1},{:.1}) ({:.1},{:.1})", d.family, d.id, d.decision_margin, d.hamming, c[0][0], c[0][1], c[1][0], c[1][1], c[2][0], c[2][1], c[3][0], c[3][1])?;
                if let Some(t) = d.camera_from_tag {
                    write!(w, " at ({:.4}, {:.4}, {:.4}) m", t[0][3], t[1][3], t[2][3])?;
                }
                writeln!(w)?;
            }
        }
        Ok(())
    })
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
    frames: usize,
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
pub(crate) fn calibrate(cmd: CalibrateArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let opened = vlink_vision::recording::open(&cmd.bundle).map_err(|e| e.to_string())?;
    let bundle = Bundle::read(&opened.dir).map_err(|e| e.to_string())?;
    // A recording's calibration goes beside it (its scratch bundle is removed).
    let handeye_path = if opened.dir == cmd.bundle {
        bundle.handeye_path()
    } else {
        cmd.bundle.with_extension("handeye.json")
    };
    let method = cmd.method.as_deref();
    if let Some(m) = method {
        if !vlink_vision::handeye::METHODS.contains(&m) {
            return Err(format!(
                "--method: unknown method '{m}'; known: {}",
                vlink_vision::handeye::METHODS.join(", ")
            )
            .into());
        }
    }
    let det = detector(&bundle.tag.family)?;
    let methods: Vec<&str> = method.into_iter().collect();
    let (cal, used) = pipeline::calibrate_bundle(&robot, &bundle, &det, &methods, true)
        .map_err(|e| e.to_string())?;
    let file = HandEyeFile::new(
        &cal.hand_eye,
        Some(cal.chosen.clone()),
        Some(&cal.intrinsics),
        cal.uncertainty.as_ref(),
    )
    .with_rms_px(cal.residuals.rms_px);
    file.write(&handeye_path).map_err(|e| e.to_string())?;
    let out = CalibrateOut {
        samples: used.used,
        frames: used.frames,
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
        written: handeye_path.to_string_lossy().into(),
    };
    output::emit(cmd.json, &out, |w| {
        writeln!(
            w,
            "{} samples (one a pose, from {} frames; {} frames without the tag, {} near-duplicates refused); coverage: poses up to {:.0} deg apart, tag tilted {:.0} deg on average, {:.0} % of the image",
            out.samples,
            out.frames,
            out.undetected,
            out.refused.len(),
            out.coverage.max_pair_rotation_deg,
            out.coverage.mean_tilt_deg,
            out.coverage.image_coverage * 100.0
        )?;
        for r in &out.refused {
            writeln!(w, "  refused {r}")?;
        }
        writeln!(
            w,
            "residuals per method (closed form -> refined on the pixels):"
        )?;
        writeln!(
            w,
            "{:<11} {:>22} {:>22} {:>9}",
            "method", "mean mm / deg", "refined mm / deg", "rms px"
        )?;
        for m in &out.methods {
            match (&m.closed_form, &m.refined) {
                (Some(c), Some(r)) => writeln!(
                    w,
                    "{:<11} {:>22} {:>22} {:>9.3}",
                    m.method,
                    format!("{:.2} / {:.3}", c.mean_mm, c.mean_deg),
                    format!("{:.2} / {:.3}", r.mean_mm, r.mean_deg),
                    r.rms_px
                )?,
                _ => writeln!(
                    w,
                    "{:<11} failed: {}",
                    m.method,
                    m.error.clone().unwrap_or_default()
                )?,
            }
            if let Some(warning) = &m.warning {
                writeln!(w, "    warning: {warning}")?;
            }
        }
        writeln!(
            w,
            "chosen: {} (rms {:.3} px); written to {}",
            out.chosen, out.residuals.rms_px, out.written
        )
    })
}

/// `vlink simulate`.
pub(crate) fn simulate(cmd: SimulateArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let joints = parse::joint_list("--joint", &cmd.joint)?;
    if joints.len() > 2 {
        return Err("--joint: one or two joints".to_string().into());
    }
    let offset_deg = match &cmd.offset {
        Some(o) => Some(number("--offset", o)?),
        None => None,
    };
    let angles_deg = match (&cmd.angle, offset_deg) {
        (Some(a), None) => parse::numbers("--angle", a, &[joints.len()])?,
        (None, Some(_)) => Vec::new(),
        _ => {
            return Err(
                "give --angle (a locked joint) or --offset (an encoder offset)"
                    .to_string()
                    .into(),
            )
        }
    };
    if cmd.frames < 4 || cmd.poses < 3 {
        return Err("--frames must be at least 4 and --poses at least 3"
            .to_string()
            .into());
    }
    let out = &cmd.out;
    if out.join("calibration").join("samples.jsonl").exists()
        || out.join("recovery").join("samples.jsonl").exists()
    {
        return Err(format!(
            "{} already holds a simulated run; choose another directory",
            out.display()
        )
        .into());
    }
    let config = sim::SimConfig {
        seed: cmd.seed,
        cube: cmd.cube,
        ..sim::SimConfig::default()
    };
    let cell = sim::SimCell::new(robot.clone(), config).map_err(|e| e.to_string())?;
    let fault = match offset_deg {
        Some(o) => {
            if joints.len() != 1 {
                return Err("--offset: one joint at a time".to_string().into());
            }
            simulate::SimFault::EncoderOffset(joints[0] - 1, o.to_radians())
        }
        None => {
            if joints.len() != angles_deg.len() {
                return Err(format!(
                    "--angle: give one angle per joint ({} joints, {} angles)",
                    joints.len(),
                    angles_deg.len()
                )
                .into());
            }
            let mut locks = vlink_engine::Locks::none();
            for (j, a) in joints.iter().zip(&angles_deg) {
                locks = locks
                    .with(&robot, *j, a.to_radians())
                    .map_err(|e| format!("--angle: {e}"))?;
            }
            simulate::SimFault::Locked(
                joints
                    .iter()
                    .zip(&angles_deg)
                    .map(|(j, a)| (j - 1, a.to_radians()))
                    .collect(),
            )
        }
    };
    let det = detector(&cell.config.family)?;
    let (c, r) = simulate::write_run(&cell, &fault, cmd.poses, cmd.frames, cmd.seed, &det, out)
        .map_err(|e| e.to_string())?;
    output::text(|w| {
        writeln!(
            w,
            "wrote {}/calibration ({c} samples), {}/recovery ({r} frames) and {}/truth.json",
            out.display(),
            out.display(),
            out.display()
        )
    })
}

#[derive(Serialize)]
struct ExportOut {
    written: String,
    format: &'static str,
    frames: usize,
    bytes: u64,
    with_calibration: bool,
}

/// `vlink export`: a bundle to an MCAP recording, or a recording to a bundle.
pub(crate) fn export(cmd: ExportArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let out = if cmd.input.is_dir() {
        if cmd.output.extension().and_then(|e| e.to_str()) != Some("mcap") {
            return Err(format!(
                "{}: an MCAP recording's name ends in .mcap",
                cmd.output.display()
            )
            .into());
        }
        if cmd.output.exists() {
            return Err(format!(
                "{}: already exists; vlink does not overwrite it",
                cmd.output.display()
            )
            .into());
        }
        let bundle = Bundle::read(&cmd.input).map_err(|e| e.to_string())?;
        let he_path = cmd.handeye.clone().unwrap_or_else(|| bundle.handeye_path());
        let he = if he_path.is_file() {
            Some(HandEyeFile::read(&he_path).map_err(|e| format!("--handeye: {e}"))?)
        } else if cmd.handeye.is_some() {
            return Err(format!("--handeye {}: no such file", he_path.display()).into());
        } else {
            None
        };
        let stats = vlink_vision::recording::write_mcap(&bundle, he.as_ref(), &robot, &cmd.output)
            .map_err(|e| e.to_string())?;
        ExportOut {
            written: cmd.output.to_string_lossy().into(),
            format: "mcap",
            frames: stats.frames,
            bytes: stats.bytes,
            with_calibration: he.is_some(),
        }
    } else {
        if cmd.handeye.is_some() {
            return Err(
                "--handeye is for a bundle to MCAP: a recording carries its own"
                    .to_string()
                    .into(),
            );
        }
        let stats = vlink_vision::recording::read_mcap(&cmd.input, &cmd.output)
            .map_err(|e| e.to_string())?;
        ExportOut {
            written: cmd.output.to_string_lossy().into(),
            format: "bundle",
            frames: stats.frames,
            bytes: stats.bytes,
            with_calibration: cmd.output.join("handeye.json").is_file(),
        }
    };
    output::emit(cmd.json, &out, |w| {
        writeln!(
            w,
            "wrote {} ({}: {} frames{})",
            out.written,
            out.format,
            out.frames,
            if out.with_calibration {
                ", with its calibration"
            } else {
                ""
            }
        )
    })
}
