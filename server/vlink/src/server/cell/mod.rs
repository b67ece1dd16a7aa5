//! The cell: an arm and a camera behind their interfaces ([`Arm`], [`Camera`] in rig.rs), chosen
//! by the configuration. `sim` (the default) is the simulated Jaco2 with the simulated camera or
//! a real camera source; a driver for a real arm is one more module here and one more
//! [`ArmKind`].

mod camera;
mod monitor;
mod ros1;
mod sim;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::watch;
use vlink_engine::Robot;
use vlink_vision::sim::SimCell;

use super::rig::{Arm, Camera};
pub use super::rig::{CellEvent, Fault, RecentFrame};
pub use camera::RealCamera;
pub use ros1::Ros1Settings;

/// Which arm the cell drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmKind {
    /// The simulated Jaco2 (no hardware).
    #[default]
    Sim,
    /// A real arm through its ROS 1 driver (kinova-ros; any FollowJointTrajectory arm).
    Ros1,
}

impl ArmKind {
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "sim" => Ok(Self::Sim),
            "ros1" => Ok(Self::Ros1),
            other => Err(format!("arm '{other}' is not one of: sim, ros1")),
        }
    }
}

/// What the cell is made of.
#[derive(Debug, Clone)]
pub struct CellConfig {
    pub arm: ArmKind,
    /// "sim", "device:N", "video:FILE" or "folder:DIR".
    pub camera: String,
    /// The simulated arm's time runs this many times faster than the wall clock.
    pub time_scale: f64,
    /// The simulated cell's layout (camera stand and tag mount).
    pub sim_layout: vlink_vision::sim::Layout,
    /// A real camera source's intrinsics and tag.
    pub real: RealCamera,
    /// How to reach a ROS 1 arm.
    pub ros1: Ros1Settings,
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
    /// Simulation only: the simulator's calibration poses, rendered off-line with the nominal
    /// intrinsics and tag the pipeline is told (`POST /api/calibration/hand-eye` runs them).
    /// Never the true world, which stays inside the simulator. A real arm has none: its
    /// calibration is a run of motions it makes.
    pub offline_calibration: Option<Arc<SimCell>>,
    /// Set by the server from the workflow; read by the camera for each frame's overlay.
    pub prediction: watch::Sender<Option<Prediction>>,
    /// Tells the arm and camera threads to end ([`CellHandle::shutdown`]).
    stop: Arc<AtomicBool>,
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

/// Starts the cell the configuration names.
pub fn start(robot: Robot, config: &CellConfig) -> Result<CellHandle, String> {
    match config.arm {
        ArmKind::Sim if config.camera.starts_with("ros:") => {
            Err("a ROS camera (--camera ros:...) goes with a ROS arm (--arm ros1)".into())
        }
        ArmKind::Sim => sim::start(robot, config),
        ArmKind::Ros1 => {
            if config.camera == "sim" {
                return Err("--arm ros1 needs a real camera (--camera device:N, ros:NAMESPACE, ...): the simulated camera renders the simulated arm".into());
            }
            let stop = Arc::new(AtomicBool::new(false));
            let (arm, arm_thread) = ros1::start(&config.ros1, stop.clone())?;
            let mut threads = vec![arm_thread];
            let (prediction_tx, prediction_rx) = watch::channel::<Option<Prediction>>(None);
            let supply = match config.camera.strip_prefix("ros:") {
                Some(namespace) => {
                    let ((frames, info), t) =
                        ros1::start_camera(&config.ros1.master_uri, namespace, stop.clone())?;
                    threads.push(t);
                    camera::Supply::Topic {
                        frames,
                        info,
                        real: config.real,
                    }
                }
                None => camera::Supply::Source {
                    spec: config.camera.clone(),
                    real: config.real,
                },
            };
            let (camera, camera_thread) = camera::spawn(
                config.camera.clone(),
                supply,
                robot,
                arm.state(),
                prediction_rx,
                stop.clone(),
            )?;
            threads.push(camera_thread);
            Ok(CellHandle {
                arm: Arc::new(arm),
                camera: Arc::new(camera),
                offline_calibration: None,
                prediction: prediction_tx,
                stop,
                threads: Mutex::new(threads),
            })
        }
    }
}
