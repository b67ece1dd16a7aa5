//! The simulated cell: the arm at 100 Hz (commanded and measured joints, the trainer's faults
//! applied to the true joints, a commanded-versus-encoder watch that raises "fault suspected"),
//! and the camera at 30 Hz (rendered from the true joints, detected and streamed). Only this
//! module and the simulator see the true joints; the rest of the server sees encoder readings
//! and camera frames.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{broadcast, mpsc, watch};
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_engine::Robot;
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::pipeline::{Observed, Tracker};
use vlink_vision::sim::{SimCell, SimConfig};
use vlink_vision::source::{CaptureSource, FolderSource, FrameSource};

use super::rig::{Arm, ArmCapabilities, Camera, Observations, RigError};
pub use super::rig::{CameraFrame, CellEvent, Fault, JointState, Progress, RecentFrame};

/// While a plan runs, the simulated world runs at most this far (s of simulated time) ahead of
/// the simulated camera's last frame.
pub const MAX_UNSEEN_SIM_SECS: f64 = 0.25;

pub enum Command {
    SetFault(Option<Fault>),
    Execute {
        plan_id: String,
        times: Vec<f64>,
        qs: Vec<Joints>,
    },
    EStop,
    ClearStop,
    /// Simulation only (the trainer's reset): the arm is put back at home at once.
    ResetHome,
}

/// What the pipeline believes, for the overlay's predicted tag: the calibration, and the locked
/// joint and its recovered angle (rad) once there is one. Never the truth.
#[derive(Debug, Clone)]
pub struct Prediction {
    pub hand_eye: vlink_engine::handeye::HandEye,
    pub intrinsics: vlink_engine::camera::Intrinsics,
    pub lock: Option<(super::joint::JointNo, f64)>,
}

/// The cell as the server holds it: its arm and its camera behind their interfaces (rig.rs).
pub struct CellHandle {
    pub arm: Arc<dyn Arm>,
    pub camera: Arc<dyn Camera>,
    /// The simulator's model of the cell: the nominal intrinsics and tag the pipeline is told,
    /// and the calibration poses it renders (`POST /api/calibration/hand-eye` runs them
    /// off-line). Never the true world, which stays inside the simulator.
    pub sim: Arc<SimCell>,
    /// Set by the server from the workflow; read by the camera for each frame's overlay.
    pub prediction: watch::Sender<Option<Prediction>>,
    /// Tells the arm and camera threads to end ([`CellHandle::shutdown`]).
    stop: Arc<std::sync::atomic::AtomicBool>,
    threads: Mutex<Vec<std::thread::JoinHandle<()>>>,
}

impl CellHandle {
    /// Ends the arm and camera threads and waits for them (a server in a test, before its
    /// process exits: no thread is left inside OpenCV or AprilTag while the process tears down).
    pub fn shutdown(&self) {
        self.stop.store(true, Ordering::Release);
        let threads = self
            .threads
            .lock()
            .map(|mut t| std::mem::take(&mut *t))
            .unwrap_or_default();
        for t in threads {
            let _ = t.join();
        }
    }
}

/// The simulated arm (a thread at 100 Hz, below), as an [`Arm`].
struct SimArm {
    name: String,
    commands: mpsc::UnboundedSender<Command>,
    state: watch::Receiver<JointState>,
    events: broadcast::Sender<CellEvent>,
}

impl SimArm {
    fn send(&self, c: Command) -> Result<(), RigError> {
        self.commands.send(c).map_err(|_| RigError::Gone("arm"))
    }
}

impl Arm for SimArm {
    fn name(&self) -> &str {
        &self.name
    }
    fn capabilities(&self) -> ArmCapabilities {
        ArmCapabilities {
            stage_faults: true,
            reset_home: true,
        }
    }
    fn state(&self) -> watch::Receiver<JointState> {
        self.state.clone()
    }
    fn events(&self) -> broadcast::Receiver<CellEvent> {
        self.events.subscribe()
    }
    fn execute(&self, plan_id: &str, times: Vec<f64>, qs: Vec<Joints>) -> Result<(), RigError> {
        self.send(Command::Execute {
            plan_id: plan_id.to_string(),
            times,
            qs,
        })
    }
    fn stop(&self) {
        let _ = self.send(Command::EStop);
    }
    fn release(&self) -> Result<(), RigError> {
        self.send(Command::ClearStop)
    }
    fn stage_fault(&self, fault: Option<Fault>) -> Result<(), RigError> {
        self.send(Command::SetFault(fault))
    }
    fn reset_home(&self) -> Result<(), RigError> {
        self.send(Command::ResetHome)
    }
}

/// The camera thread (below) as a [`Camera`]: the simulated one, or a real source it reads.
struct ThreadCamera {
    name: String,
    frames: broadcast::Sender<CameraFrame>,
    observations: Observations,
    /// Simulation only (a trainer's exercise): the simulated camera's lens is covered, so its
    /// frames are dark and show no tag, as when a hand or a part hides it in a real cell.
    lens_covered: Arc<std::sync::atomic::AtomicBool>,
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
    fn can_cover(&self) -> bool {
        self.name == "sim"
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

fn deg(q: &Joints) -> [f64; 6] {
    q.map(f64::to_degrees)
}

/// What the server knows of a real camera source (not the simulated one).
#[derive(Debug, Clone, Copy)]
pub struct RealCamera {
    /// Its camera_info, when given: then its tag gets a pose.
    pub intrinsics: Option<vlink_engine::camera::Intrinsics>,
    pub tag_id: u32,
    pub tag_size_m: f64,
}

/// Starts the cell's arm task and camera thread.
pub fn start(
    robot: Robot,
    time_scale: f64,
    camera: &str,
    real: RealCamera,
) -> Result<CellHandle, String> {
    let camera = camera.to_string();
    let camera_name = camera.clone();
    let sim =
        Arc::new(SimCell::new(robot.clone(), SimConfig::default()).map_err(|e| e.to_string())?);
    let (cmd_tx, mut cmd_rx) = mpsc::unbounded_channel::<Command>();
    let initial = JointState {
        t_secs: 0.0,
        q_cmd_deg: deg(&robot.home),
        q_measured_deg: deg(&robot.home),
        moving: false,
        estopped: false,
        suspected_joint: None,
        executing: None,
    };
    let (state_tx, state_rx) = watch::channel(initial);
    let (truth_tx, truth_rx) = watch::channel(robot.home);
    // The simulated time of the camera's last frame (f64 bits), for the arm to keep within
    // [`MAX_UNSEEN_SIM_SECS`] of it.
    let camera_sim_t = Arc::new(AtomicU64::new(0f64.to_bits()));
    let lens_covered = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let cam_covered = lens_covered.clone();
    let arm_camera_t = camera_sim_t.clone();
    let simulated_camera = camera == "sim";
    let (events_tx, _) = broadcast::channel(64);
    let (camera_tx, _) = broadcast::channel::<CameraFrame>(4);
    let (prediction_tx, prediction_rx) = watch::channel::<Option<Prediction>>(None);
    let cam_robot = robot.clone();
    let observations = Observations::default();
    let events = events_tx.clone();
    let arm_robot = robot.clone();
    // The arm: a thread of its own, so that nothing the server's runtime is doing (logins, plans,
    // streams) can delay a tick, or the e-stop that the next tick applies.
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let arm_stop = stop.clone();
    let cam_stop = stop.clone();
    let arm_thread = std::thread::Builder::new()
        .name("arm".into())
        .spawn(move || {
            let robot = arm_robot;
            let mut rng = SplitMix64::new(17);
            let period = Duration::from_millis(10);
            let mut next_tick = std::time::Instant::now();
            let mut last_camera_t = f64::NAN;
            let mut camera_moved_at = std::time::Instant::now();
            let dt = 0.01 * time_scale;
            let mut t = 0.0f64;
            let mut q_cmd = robot.home;
            let mut fault: Option<Fault> = None;
            let mut dead_reading = 0.0;
            let mut executing: Option<(String, Vec<f64>, Vec<Joints>, f64)> = None;
            let mut estopped = false;
            let mut suspected: Option<super::joint::JointNo> = None;
            let mut mismatch_secs = [0.0f64; N_JOINTS];
            // The production cycle the line runs until something is wrong: a gentle motion about
            // the pose it stopped in, enough to expose a joint that does not follow.
            let mut cycle_centre = robot.home;
            loop {
                if arm_stop.load(Ordering::Acquire) {
                    break;
                }
                // Every 10 ms; a tick missed is skipped, not caught up.
                next_tick += period;
                let now = std::time::Instant::now();
                match next_tick.checked_duration_since(now) {
                    Some(rest) => std::thread::sleep(rest),
                    None => next_tick = now,
                }
                while let Ok(c) = cmd_rx.try_recv() {
                    match c {
                        Command::SetFault(f) => {
                            fault = f;
                            suspected = None;
                            mismatch_secs = [0.0; N_JOINTS];
                            dead_reading = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
                            cycle_centre = q_cmd;
                        }
                        Command::Execute { plan_id, times, qs } => {
                            if !estopped && !qs.is_empty() {
                                executing = Some((plan_id, times, qs, t));
                            }
                        }
                        Command::EStop => {
                            estopped = true;
                            if let Some((id, ..)) = executing.take() {
                                let _ = events.send(CellEvent::ExecutionStopped(id));
                            }
                        }
                        Command::ClearStop => estopped = false,
                        Command::ResetHome => {
                            if executing.is_none() {
                                q_cmd = robot.home;
                                cycle_centre = q_cmd;
                            }
                        }
                    }
                }
                // A simulated camera sees only as fast as it is rendered: while a plan runs, the
                // simulated world waits for it rather than move where it has not looked (a
                // starved camera slows the simulation down; a real camera sees in real time).
                // A camera that has delivered nothing for a second (stopped, not slow) is not
                // waited for: the arm goes on, and the verification judges what was seen.
                let camera_t = f64::from_bits(arm_camera_t.load(Ordering::Acquire));
                if camera_t != last_camera_t {
                    last_camera_t = camera_t;
                    camera_moved_at = std::time::Instant::now();
                }
                let camera_alive = camera_moved_at.elapsed() < Duration::from_secs(1);
                if simulated_camera && camera_alive && executing.is_some() && !estopped {
                    let give_up = std::time::Instant::now() + Duration::from_secs(1);
                    while t - f64::from_bits(arm_camera_t.load(Ordering::Acquire))
                        > MAX_UNSEEN_SIM_SECS
                        && std::time::Instant::now() < give_up
                        && cmd_rx.is_empty()
                    {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                }
                t += dt;
                let mut progress = None;
                if estopped {
                    // Hold.
                } else if let Some((id, times, qs, t0)) = &executing {
                    let s = t - t0;
                    let duration = *times.last().unwrap_or(&0.0);
                    let k = times.partition_point(|&x| x <= s);
                    q_cmd = if k == 0 {
                        qs[0]
                    } else if k >= qs.len() {
                        qs[qs.len() - 1]
                    } else {
                        let f = (s - times[k - 1]) / (times[k] - times[k - 1]).max(1e-9);
                        std::array::from_fn(|i| qs[k - 1][i] + f * (qs[k][i] - qs[k - 1][i]))
                    };
                    progress = Some(Progress {
                        plan_id: id.clone(),
                        t_secs: s.min(duration),
                        duration_secs: duration,
                        fraction: (s / duration.max(1e-9)).min(1.0),
                    });
                    if s >= duration {
                        let _ = events.send(CellEvent::ExecutionDone(id.clone()));
                        executing = None;
                    }
                } else if suspected.is_none() && fault.is_some() {
                    for (i, q) in q_cmd.iter_mut().enumerate() {
                        *q = cycle_centre[i]
                            + 0.8f64.to_radians()
                                * (2.0 * std::f64::consts::PI * 0.25 * t + i as f64).sin();
                    }
                }
                // The true joints: healthy ones follow their commands; a locked one stays.
                let mut q_true = q_cmd;
                if let Some(Fault {
                    joint,
                    locked_at: Some(a),
                    ..
                }) = fault
                {
                    q_true[joint] = a;
                }
                let noise = 0.01f64.to_radians();
                let mut measured: Joints =
                    std::array::from_fn(|i| q_true[i] + noise * rng.normal());
                match fault {
                    Some(Fault {
                        joint,
                        locked_at: Some(_),
                        ..
                    }) => measured[joint] = dead_reading,
                    Some(Fault {
                        joint,
                        offset: Some(o),
                        ..
                    }) => measured[joint] += o,
                    _ => {}
                }
                // Commanded versus encoder: 0.5 deg for 0.2 s raises a suspicion and holds the arm.
                if suspected.is_none() {
                    for i in 0..N_JOINTS {
                        let gap = vlink_engine::robot::wrap_pi(q_cmd[i] - measured[i]).abs();
                        mismatch_secs[i] = if gap > 0.5f64.to_radians() {
                            mismatch_secs[i] + dt
                        } else {
                            0.0
                        };
                    }
                    if let Some(j) = (0..N_JOINTS)
                        .filter(|&i| mismatch_secs[i] > 0.2)
                        .max_by(|&a, &b| mismatch_secs[a].total_cmp(&mismatch_secs[b]))
                    {
                        suspected = super::joint::JointNo::from_index(j);
                        if let Some((id, ..)) = executing.take() {
                            let _ = events.send(CellEvent::ExecutionStopped(id));
                        }
                        if let Some(joint) = suspected {
                            let _ = events.send(CellEvent::FaultSuspected(joint));
                        }
                    }
                }
                let _ = truth_tx.send(q_true);
                let _ = state_tx.send(JointState {
                    t_secs: t,
                    q_cmd_deg: deg(&q_cmd),
                    q_measured_deg: deg(&measured),
                    moving: progress.is_some(),
                    estopped,
                    suspected_joint: suspected,
                    executing: progress,
                });
            }
        })
        .map_err(|e| e.to_string())?;
    // The camera: its own thread (rendering and detection are CPU work; the detector is not Send).
    let cam_sim = sim.clone();
    let cam_tx = camera_tx.clone();
    let cam_obs = observations.clone();
    let state_for_cam = state_rx.clone();
    let camera_thread = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            let Ok(det) = TagDetector::spawn(&DetectorConfig::default()) else {
                tracing::error!("the camera's tag detector did not start");
                return;
            };
            let k = cam_sim.nominal.intrinsics;
            let mut tracker = Tracker::new(&det, k, 0, cam_sim.config.tag_size_m, None);
            let mut rng = SplitMix64::new(23);
            let mut seq = 0u64;
            let period = Duration::from_secs_f64(1.0 / 30.0);
            // A real source replaces the rendering (a folder or a video loops).
            let open = |spec: &str| -> Option<Box<dyn FrameSource>> {
                let r: Result<Box<dyn FrameSource>, vlink_vision::VisionError> = match spec.split_once(':') {
                    Some(("device", n)) => CaptureSource::device(n.parse().unwrap_or(0)).map(|s| Box::new(s) as Box<dyn FrameSource>),
                    Some(("video", f)) => CaptureSource::file(std::path::Path::new(f)).map(|s| Box::new(s) as Box<dyn FrameSource>),
                    Some(("folder", d)) => FolderSource::new(std::path::Path::new(d)).map(|s| Box::new(s) as Box<dyn FrameSource>),
                    _ => return None,
                };
                r.map_err(|e| tracing::error!(error = %e, "camera source")).ok()
            };
            let mut source = open(&camera);
            let mut size_warned = false;
            // The intrinsics and tag the overlay's axes are drawn with.
            let (stream_k, stream_tag_m) = match (&camera[..], real.intrinsics) {
                ("sim", _) | (_, None) => (cam_sim.nominal.intrinsics, cam_sim.config.tag_size_m),
                (_, Some(k)) => (k, real.tag_size_m),
            };
            loop {
                if cam_stop.load(Ordering::Acquire) {
                    break;
                }
                let start = std::time::Instant::now();
                let t_sim = state_for_cam.borrow().t_secs;
                let q_true = *truth_rx.borrow();
                let reading = state_for_cam.borrow().q_measured_deg.map(f64::to_radians);
                let image = if camera == "sim" && cam_covered.load(Ordering::Acquire) {
                    vlink_vision::image::GrayImage::new(cam_sim.nominal.intrinsics.width as usize, cam_sim.nominal.intrinsics.height as usize, 14)
                } else if camera == "sim" {
                    cam_sim.render(&q_true, &mut rng)
                } else {
                    match source.as_mut().map(|s| s.next_frame()) {
                        Some(Ok(Some(i))) => i,
                        _ => {
                            // Ended or failed: start the replay over, after a pause.
                            std::thread::sleep(Duration::from_millis(100));
                            source = open(&camera);
                            continue;
                        }
                    }
                };
                // The sim camera is tracked (search window, pose); another source is detected once
                // over the whole frame and shows every tag it sees (no camera_info: no pose).
                let (obs, shown) = if camera == "sim" {
                    let Ok(obs) = tracker.observe(&image, &reading, seq as f64 / 30.0) else { break };
                    let shown: Vec<vlink_vision::detect::Detection> = obs.detection.iter().cloned().collect();
                    (obs, shown)
                } else {
                    let shown = det.detect(&image).unwrap_or_default();
                    let detection = shown.iter().filter(|d| d.id == real.tag_id).max_by(|a, b| a.decision_margin.total_cmp(&b.decision_margin)).cloned();
                    // With the camera's camera_info, its tag gets a pose (a frame of another size
                    // than the camera_info's does not: its intrinsics would be wrong).
                    let pose = match (&real.intrinsics, &detection) {
                        (Some(k), Some(d)) if k.width as usize == image.width && k.height as usize == image.height => {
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
                        t_secs: seq as f64 / 30.0,
                        detection,
                        others: Vec::new(),
                        pose,
                        windowed: false,
                    };
                    (obs, shown)
                };
                let (axes_px, predicted_px) = overlay_geometry(&cam_robot, &stream_k, stream_tag_m, &obs, &reading, prediction_rx.borrow().as_ref());
                let t_unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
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
                cam_obs.push(obs, (image.clone(), reading.map(f64::to_degrees), seq as f64 / 30.0));
                if let Ok(jpeg) = image.encode_jpeg(80) {
                    let _ = cam_tx.send(CameraFrame { jpeg: Arc::new(jpeg), overlay });
                }
                camera_sim_t.store(t_sim.to_bits(), Ordering::Release);
                seq += 1;
                if let Some(rest) = period.checked_sub(start.elapsed()) {
                    std::thread::sleep(rest);
                }
            }
        })
        .map_err(|e| e.to_string())?;
    Ok(CellHandle {
        arm: Arc::new(SimArm {
            name: format!("simulated {}", robot.name),
            commands: cmd_tx,
            state: state_rx,
            events: events_tx,
        }),
        camera: Arc::new(ThreadCamera {
            name: camera_name,
            frames: camera_tx,
            observations,
            lens_covered,
        }),
        sim,
        prediction: prediction_tx,
        stop,
        threads: Mutex::new(vec![arm_thread, camera_thread]),
    })
}

/// The overlay's geometry, in pixels: the measured tag pose's axes (origin, x, y, z tips, one tag
/// side long) and where the pipeline predicts the tag's corners from the calibration and the joints
/// it believes (the readings, the locked joint at its recovered angle).
#[allow(clippy::type_complexity)]
fn overlay_geometry(
    robot: &Robot,
    k: &vlink_engine::camera::Intrinsics,
    size: f64,
    obs: &Observed,
    reading: &Joints,
    prediction: Option<&Prediction>,
) -> (Option<[[f64; 2]; 4]>, Option<[[f64; 2]; 4]>) {
    let px = |v: nalgebra::Vector2<f64>| [v.x, v.y];
    let axes = obs.pose.as_ref().and_then(|p| {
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
        let q = super::joint::believed(reading, pr.lock);
        let camera_from_tag = pr.hand_eye.camera_from_tag(robot, &q);
        vlink_engine::camera::project_tag(&pr.intrinsics, &camera_from_tag, size).map(|c| c.map(px))
    });
    (axes, predicted)
}
