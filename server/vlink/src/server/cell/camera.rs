//! The camera thread: frames from the simulated camera (rendered from the simulator's true
//! joints, which only the simulator hands it) or from a real source (a V4L2 device, a video, a
//! folder), each detected and tracked, kept as observations with the arm's encoder readings of
//! that moment, and streamed as a JPEG with its overlay. Behind [`Camera`] (rig.rs).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, watch};
use vlink_engine::camera::Intrinsics;
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::Joints;
use vlink_engine::Robot;
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::pipeline::{Observed, Tracker};
use vlink_vision::sim::SimCell;
use vlink_vision::source::{CaptureSource, FolderSource, FrameSource};

use super::Prediction;
use crate::server::rig::{Camera, CameraFrame, JointState, Observations, RigError, TagSpec};

/// What the server knows of a real camera source (not the simulated one).
#[derive(Debug, Clone, Copy)]
pub struct RealCamera {
    /// Its camera_info, when given: then its tag gets a pose.
    pub intrinsics: Option<vlink_engine::camera::Intrinsics>,
    pub tag_id: u32,
    pub tag_size_m: f64,
}

/// Where the camera thread's frames come from.
pub enum Supply {
    /// The simulated camera: rendered from the simulator's true joints (`truth`); the simulated
    /// time of each frame is written to `frame_sim_t` (f64 bits) for the simulated arm to keep
    /// pace with.
    Rendered {
        sim: Arc<SimCell>,
        truth: watch::Receiver<Joints>,
        frame_sim_t: Arc<AtomicU64>,
    },
    /// A real source: "device:N", "video:FILE" or "folder:DIR".
    Source { spec: String, real: RealCamera },
    /// A ROS camera's image topic (decoded to grey) and its camera_info, which gives the
    /// intrinsics when it comes (else `real`'s).
    Topic {
        frames: watch::Receiver<Option<Arc<vlink_ros1::GrayFrame>>>,
        info: watch::Receiver<Option<vlink_ros1::CameraIntrinsics>>,
        real: RealCamera,
    },
}

/// A camera_info's intrinsics (plumb_bob's k1, k2, p1, p2, k3; another model: none).
fn from_camera_info(c: &vlink_ros1::CameraIntrinsics) -> Option<Intrinsics> {
    let d = |i: usize| c.distortion.get(i).copied().unwrap_or(0.0);
    let plumb = c.distortion_model.is_empty() || c.distortion_model == "plumb_bob";
    let sane = c.k_px.iter().chain(&c.distortion).all(|v| v.is_finite())
        && c.k_px[0] > 0.0
        && c.k_px[4] > 0.0
        && c.width_px > 0
        && c.height_px > 0;
    (plumb && sane).then(|| Intrinsics {
        width: c.width_px,
        height: c.height_px,
        fx: c.k_px[0],
        fy: c.k_px[4],
        cx: c.k_px[2],
        cy: c.k_px[5],
        dist: [d(0), d(1), d(2), d(3), d(4)],
    })
}

/// The camera thread as a [`Camera`].
pub struct ThreadCamera {
    name: String,
    frames: broadcast::Sender<CameraFrame>,
    observations: Observations,
    /// What it knows of its intrinsics (a ROS camera's arrive with its camera_info).
    intrinsics: Arc<std::sync::Mutex<Option<Intrinsics>>>,
    tag: TagSpec,
    simulated: bool,
    /// Simulation only (a trainer's exercise): the simulated camera's lens is covered, so its
    /// frames are dark and show no tag, as when a hand or a part hides it in a real cell.
    lens_covered: Arc<AtomicBool>,
}

impl Camera for ThreadCamera {
    fn name(&self) -> &str {
        &self.name
    }
    fn frames(&self) -> broadcast::Receiver<CameraFrame> {
        self.frames.subscribe()
    }
    fn observations(&self) -> &Observations {
        &self.observations
    }
    fn intrinsics(&self) -> Option<Intrinsics> {
        self.intrinsics.lock().ok().and_then(|k| *k)
    }
    fn tag(&self) -> TagSpec {
        self.tag.clone()
    }
    fn can_cover(&self) -> bool {
        self.simulated
    }
    fn cover(&self, covered: bool) -> Result<(), RigError> {
        if !self.can_cover() {
            return Err(RigError::Unsupported(
                "the camera is a real one: only the simulated camera can be covered from here"
                    .into(),
            ));
        }
        self.lens_covered.store(covered, Ordering::Release);
        Ok(())
    }
    fn covered(&self) -> bool {
        self.lens_covered.load(Ordering::Acquire)
    }
}

/// Starts the camera thread: `supply`'s frames, read with the encoders of `arm_state`, until
/// `stop` is set.
pub fn spawn(
    name: String,
    supply: Supply,
    robot: Robot,
    arm_state: watch::Receiver<JointState>,
    prediction_rx: watch::Receiver<Option<Prediction>>,
    stop: Arc<AtomicBool>,
) -> Result<(ThreadCamera, std::thread::JoinHandle<()>), String> {
    let (camera_tx, _) = broadcast::channel::<CameraFrame>(4);
    let observations = Observations::default();
    let lens_covered = Arc::new(AtomicBool::new(false));
    let (intrinsics, tag, simulated) = match &supply {
        Supply::Rendered { sim, .. } => (
            Some(sim.nominal.intrinsics),
            TagSpec {
                family: sim.config.family.clone(),
                id: sim.config.tag_id,
                size_m: sim.config.tag_size_m,
            },
            true,
        ),
        Supply::Source { real, .. } | Supply::Topic { real, .. } => (
            real.intrinsics,
            TagSpec {
                family: "tag36h11".into(),
                id: real.tag_id,
                size_m: real.tag_size_m,
            },
            false,
        ),
    };
    let intrinsics = Arc::new(std::sync::Mutex::new(intrinsics));
    let known = intrinsics.clone();
    let camera = ThreadCamera {
        name,
        frames: camera_tx.clone(),
        observations: observations.clone(),
        intrinsics,
        tag,
        simulated,
        lens_covered: lens_covered.clone(),
    };
    let thread = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            run(
                supply,
                robot,
                arm_state,
                prediction_rx,
                stop,
                (camera_tx, observations, lens_covered, known),
            )
        })
        .map_err(|e| e.to_string())?;
    Ok((camera, thread))
}

/// Where the camera thread's work goes: the stream, the observations, the lens cover it reads,
/// the intrinsics it learns.
type Outlets = (
    broadcast::Sender<CameraFrame>,
    Observations,
    Arc<AtomicBool>,
    Arc<std::sync::Mutex<Option<Intrinsics>>>,
);

#[allow(clippy::too_many_arguments)]
fn run(
    supply: Supply,
    cam_robot: Robot,
    state_for_cam: watch::Receiver<JointState>,
    prediction_rx: watch::Receiver<Option<Prediction>>,
    cam_stop: Arc<AtomicBool>,
    (cam_tx, cam_obs, cam_covered, known): Outlets,
) {
    let Ok(det) = TagDetector::spawn(&DetectorConfig::default()) else {
        tracing::error!("the camera's tag detector did not start");
        return;
    };
    let mut rng = SplitMix64::new(23);
    let mut seq = 0u64;
    let period = Duration::from_secs_f64(1.0 / 30.0);
    // A real source loops (a folder or a video starts over when it ends).
    let open = |spec: &str| -> Option<Box<dyn FrameSource>> {
        let r: Result<Box<dyn FrameSource>, vlink_vision::VisionError> = match spec.split_once(':')
        {
            Some(("device", n)) => CaptureSource::device(n.parse().unwrap_or(0))
                .map(|s| Box::new(s) as Box<dyn FrameSource>),
            Some(("video", f)) => CaptureSource::file(std::path::Path::new(f))
                .map(|s| Box::new(s) as Box<dyn FrameSource>),
            Some(("folder", d)) => FolderSource::new(std::path::Path::new(d))
                .map(|s| Box::new(s) as Box<dyn FrameSource>),
            _ => return None,
        };
        r.map_err(|e| tracing::error!(error = %e, "camera source"))
            .ok()
    };
    // The simulated camera is tracked (search window, pose) with the intrinsics the pipeline is
    // told; a real source is detected over the whole frame and shows every tag it sees (no
    // camera_info: no pose).
    let mut tracker = match &supply {
        Supply::Rendered { sim, .. } => Some(Tracker::new(
            &det,
            sim.nominal.intrinsics,
            sim.config.tag_id,
            sim.config.tag_size_m,
            None,
        )),
        Supply::Source { .. } | Supply::Topic { .. } => None,
    };
    let mut source = match &supply {
        Supply::Source { spec, .. } => open(spec),
        Supply::Rendered { .. } | Supply::Topic { .. } => None,
    };
    let mut last_frame_seq = 0u64;
    let mut size_warned = false;
    loop {
        if cam_stop.load(Ordering::Acquire) {
            break;
        }
        let start = std::time::Instant::now();
        let (t_sim, reading) = {
            let s = state_for_cam.borrow();
            (s.t_secs, s.q_measured_deg.map(f64::to_radians))
        };
        let t_frame = seq as f64 / 30.0;
        let (image, obs, shown, stream_k, stream_tag_m) = match &supply {
            Supply::Rendered { sim, truth, .. } => {
                let k = sim.nominal.intrinsics;
                let image = if cam_covered.load(Ordering::Acquire) {
                    vlink_vision::image::GrayImage::new(k.width as usize, k.height as usize, 14)
                } else {
                    let q_true = *truth.borrow();
                    sim.render(&q_true, &mut rng)
                };
                let Some(Ok(obs)) = tracker
                    .as_mut()
                    .map(|t| t.observe(&image, &reading, t_frame))
                else {
                    break;
                };
                let shown: Vec<vlink_vision::detect::Detection> =
                    obs.detection.iter().cloned().collect();
                (image, obs, shown, Some(k), sim.config.tag_size_m)
            }
            Supply::Source { .. } | Supply::Topic { .. } => {
                let (image, real) = match &supply {
                    Supply::Topic { frames, info, real } => {
                        // The next frame the topic brings (a new one, not the one seen).
                        let frame = frames.borrow().clone();
                        let Some(frame) = frame.filter(|f| f.seq != last_frame_seq) else {
                            std::thread::sleep(Duration::from_millis(5));
                            continue;
                        };
                        last_frame_seq = frame.seq;
                        let mut real = *real;
                        if let Some(k) = info.borrow().as_ref().and_then(from_camera_info) {
                            real.intrinsics = Some(k);
                            if let Ok(mut kn) = known.lock() {
                                *kn = Some(k);
                            }
                        }
                        let image = vlink_vision::image::GrayImage {
                            width: frame.width_px as usize,
                            height: frame.height_px as usize,
                            data: frame.pixels.clone(),
                        };
                        (image, real)
                    }
                    Supply::Source { spec, real } => {
                        match source.as_mut().map(|s| s.next_frame()) {
                            Some(Ok(Some(i))) => (i, *real),
                            _ => {
                                // Ended or failed: start the replay over, after a pause.
                                std::thread::sleep(Duration::from_millis(100));
                                source = open(spec);
                                continue;
                            }
                        }
                    }
                    Supply::Rendered { .. } => continue,
                };
                let real = &real;
                let shown = det.detect(&image).unwrap_or_default();
                let detection = shown
                    .iter()
                    .filter(|d| d.id == real.tag_id)
                    .max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin))
                    .cloned();
                // With the camera's camera_info, its tag gets a pose (a frame of another size
                // than the camera_info's does not: its intrinsics would be wrong).
                let pose = match (&real.intrinsics, &detection) {
                    (Some(k), Some(d))
                        if k.width as usize == image.width && k.height as usize == image.height =>
                    {
                        vlink_vision::pose::solve(k, &d.corners_opencv(), real.tag_size_m).ok()
                    }
                    (Some(k), Some(_)) => {
                        if !size_warned {
                            tracing::warn!(frame = %format!("{}x{}", image.width, image.height), camera_info = %format!("{}x{}", k.width, k.height), "the camera's frames are not the size its camera_info describes: no poses");
                            size_warned = true;
                        }
                        None
                    }
                    _ => None,
                };
                let obs = Observed {
                    q_reading: reading,
                    t_secs: t_frame,
                    detection,
                    others: Vec::new(),
                    pose,
                    windowed: false,
                };
                (image, obs, shown, real.intrinsics, real.tag_size_m)
            }
        };
        let (axes_px, predicted_px) = overlay_geometry(
            &cam_robot,
            stream_k.as_ref(),
            stream_tag_m,
            &obs,
            &reading,
            prediction_rx.borrow().as_ref(),
        );
        let t_unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        let overlay = serde_json::json!({
            "seq": seq,
            "t_unix": t_unix,
            "width": image.width,
            "height": image.height,
            "tags": shown.iter().map(|d| serde_json::json!({
                "id": d.id, "corners_px": d.corners_px, "decision_margin": d.decision_margin
            })).collect::<Vec<_>>(),
            "camera_from_tag": obs.pose.map(|p| vlink_vision::bundle::to_rows(&p.camera_from_tag)),
            "windowed": obs.windowed,
            "axes_px": axes_px,
            "predicted_corners_px": predicted_px,
        });
        cam_obs.push(obs, (image.clone(), reading.map(f64::to_degrees), t_frame));
        if let Ok(jpeg) = image.encode_jpeg(80) {
            let _ = cam_tx.send(CameraFrame {
                jpeg: Arc::new(jpeg),
                overlay,
            });
        }
        if let Supply::Rendered { frame_sim_t, .. } = &supply {
            frame_sim_t.store(t_sim.to_bits(), Ordering::Release);
        }
        seq += 1;
        // A topic paces itself (its frames come when they come); the others at 30 per second.
        if matches!(supply, Supply::Topic { .. }) {
            continue;
        }
        if let Some(rest) = period.checked_sub(start.elapsed()) {
            std::thread::sleep(rest);
        }
    }
}

/// The overlay's geometry, in pixels: the measured tag pose's axes (origin, x, y, z tips, one tag
/// side long) and where the pipeline predicts the tag's corners from the calibration and the joints
/// it believes (the readings, the locked joint at its recovered angle).
#[allow(clippy::type_complexity)]
fn overlay_geometry(
    robot: &Robot,
    k: Option<&Intrinsics>,
    size: f64,
    obs: &Observed,
    reading: &Joints,
    prediction: Option<&Prediction>,
) -> (Option<[[f64; 2]; 4]>, Option<[[f64; 2]; 4]>) {
    let px = |v: nalgebra::Vector2<f64>| [v.x, v.y];
    let axes = obs.pose.as_ref().zip(k).and_then(|(p, k)| {
        let pts = [
            [0.0, 0.0, 0.0],
            [size, 0.0, 0.0],
            [0.0, size, 0.0],
            [0.0, 0.0, size],
        ];
        let mut out = [[0.0; 2]; 4];
        for (o, q) in out.iter_mut().zip(pts) {
            let p_in_camera = p.camera_from_tag * nalgebra::Point3::from(q);
            *o = px(k.project(&p_in_camera.coords)?);
        }
        Some(out)
    });
    let predicted = prediction.and_then(|pr| {
        let q = crate::server::joint::believed(reading, pr.lock);
        let camera_from_tag = pr.hand_eye.camera_from_tag(robot, &q);
        vlink_engine::camera::project_tag(&pr.intrinsics, &camera_from_tag, size).map(|c| c.map(px))
    });
    (axes, predicted)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(k_px: [f64; 9], distortion: Vec<f64>, model: &str) -> vlink_ros1::CameraIntrinsics {
        vlink_ros1::CameraIntrinsics {
            stamp: std::time::SystemTime::UNIX_EPOCH,
            frame_id: "camera".into(),
            width_px: 640,
            height_px: 480,
            k_px,
            distortion_model: model.into(),
            distortion,
            rectification: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            projection_px: [0.0; 12],
        }
    }

    #[test]
    fn a_camera_info_gives_intrinsics_only_when_they_make_sense() {
        let k = [600.0, 0.0, 320.0, 0.0, 601.0, 240.0, 0.0, 0.0, 1.0];
        let got = from_camera_info(&info(k, vec![-0.04, 0.06, 0.001, 0.0, 0.0], "plumb_bob"))
            .expect("intrinsics");
        assert_eq!(
            (got.fx, got.fy, got.cx, got.cy),
            (600.0, 601.0, 320.0, 240.0)
        );
        assert_eq!(got.dist[2], 0.001);
        // Missing coefficients are zero.
        assert!(from_camera_info(&info(k, vec![], "")).is_some());
        // Another model, a zero or not-a-number focal length, a not-a-number coefficient.
        assert!(from_camera_info(&info(k, vec![], "equidistant")).is_none());
        let mut zero = k;
        zero[0] = 0.0;
        assert!(from_camera_info(&info(zero, vec![], "plumb_bob")).is_none());
        let mut nan = k;
        nan[2] = f64::NAN;
        assert!(from_camera_info(&info(nan, vec![], "plumb_bob")).is_none());
        assert!(from_camera_info(&info(k, vec![f64::INFINITY], "plumb_bob")).is_none());
    }
}
