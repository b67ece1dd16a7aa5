//! The cell as the rest of the server sees it: an [`Arm`] and a [`Camera`]. The workflow's
//! handlers, the recovery and the verification speak only these; the simulated cell (cell.rs)
//! is one implementation of both, and the only code that sees the true world. A driver for a
//! real arm is a new module implementing [`Arm`] (and a real camera one implementing
//! [`Camera`]), chosen in `cell::start` by the configuration.
//!
//! Units: joint angles in the [`JointState`] are actuator degrees as the arm reports them;
//! trajectories given to [`Arm::execute`] are radians (the engine's unit) with their times in s.

use super::joint::JointNo;
use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use tokio::sync::{broadcast, watch};
use vlink_engine::robot::Joints;
use vlink_vision::pipeline::Observed;

/// A fault the trainer staged.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Fault {
    /// 0-based joint.
    pub joint: usize,
    /// Locked at this true angle (rad), its encoder dead.
    pub locked_at: Option<f64>,
    /// Or: moving, its encoder off by this much (rad).
    pub offset: Option<f64>,
}

/// What the arm reports: the simulated arm 100 times a second, a driver at its own rate.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct JointState {
    pub t_secs: f64,
    pub q_cmd_deg: [f64; 6],
    pub q_measured_deg: [f64; 6],
    pub moving: bool,
    pub estopped: bool,
    /// 1-based joint whose encoder disagrees with its command.
    pub suspected_joint: Option<JointNo>,
    pub executing: Option<Progress>,
    /// How far the fingers are closed, % (0 open, 100 closed), as the arm reports them; None
    /// when it reports none (an arm without a gripper, or a driver without finger joints).
    pub fingers_closed_pct: Option<f64>,
    /// The driver's own time stamp of the joint state measured (its `header.stamp`, Unix s): how
    /// old a reading is, end to end. None in simulation (no driver).
    pub driver_stamp_unix: Option<f64>,
}

impl JointState {
    /// The encoder readings, rad (the engine's unit).
    pub fn measured_rad(&self) -> Joints {
        self.q_measured_deg.map(f64::to_radians)
    }
}

/// The gripper's step in a motion: at waypoint `waypoint` (where the plan holds still for the
/// gripper's time, up to the next waypoint) the fingers close (`close`) or open, and the motion
/// goes on from there once they have.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GripStep {
    pub waypoint: usize,
    pub close: bool,
    /// Where the plan puts the tool point there (the pick or the place point), m: for the
    /// camera's verification; the arm does not need it.
    pub target_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Progress {
    pub plan_id: String,
    pub t_secs: f64,
    pub duration_secs: f64,
    pub fraction: f64,
}

/// What the cell tells the workflow.
#[derive(Debug, Clone, PartialEq)]
pub enum CellEvent {
    /// Commanded and encoder angles disagree on this joint.
    FaultSuspected(JointNo),
    /// Plan `0` ran to its end.
    ExecutionDone(String),
    /// The arm stopped plan `plan_id` before its end, or did not take it; `reason` in the arm's
    /// (or its driver's) own words.
    ExecutionStopped { plan_id: String, reason: String },
    /// The arm's driver is lost (its connection, its master, its joint states): nothing can run
    /// until it is back, and nothing approved before runs after.
    LinkLost(String),
    /// The driver answers again.
    LinkRestored,
}

/// Whether the arm's driver answers. `epoch` counts the connections made: it changes at every
/// reconnection.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Link {
    pub connected: bool,
    pub epoch: u64,
    /// Why it is not connected.
    pub reason: Option<String>,
}

impl Link {
    pub fn up(epoch: u64) -> Self {
        Self {
            connected: true,
            epoch,
            reason: None,
        }
    }
}

/// A trajectory for [`Arm::execute`]: `qs[i]` (rad) at `times[i]` (s from its start), and the
/// gripper's steps on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub times: Vec<f64>,
    pub qs: Vec<Joints>,
    pub grips: Vec<GripStep>,
}

impl Motion {
    /// Why the motion cannot run, or None: times and waypoints paired, the grips on waypoints
    /// that hold still until the next one, in order.
    pub fn problem(&self) -> Option<String> {
        if self.qs.is_empty() || self.times.len() != self.qs.len() {
            return Some(format!(
                "the motion has {} times for {} waypoints",
                self.times.len(),
                self.qs.len()
            ));
        }
        let mut after = None;
        for g in &self.grips {
            let next = g.waypoint.saturating_add(1);
            if next >= self.qs.len() || after.is_some_and(|a| g.waypoint <= a) {
                return Some(format!(
                    "a gripper step at waypoint {} is not inside the motion in order",
                    g.waypoint
                ));
            }
            let still = (0..vlink_engine::N_JOINTS)
                .all(|i| (self.qs[next][i] - self.qs[g.waypoint][i]).abs() < 1e-9);
            if !still {
                return Some(format!(
                    "the arm does not hold still for the gripper at waypoint {}",
                    g.waypoint
                ));
            }
            after = Some(g.waypoint);
        }
        None
    }
}

/// A camera frame for the stream: the JPEG and its overlay.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    pub jpeg: Arc<Vec<u8>>,
    pub overlay: serde_json::Value,
}

/// A camera frame kept for recordings: the image, the encoder readings (deg), the time (s).
pub type RecentFrame = (vlink_vision::image::GrayImage, [f64; 6], f64);

/// Why an arm or a camera refused a command.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RigError {
    /// This arm or camera cannot do that (a real arm cannot have faults staged).
    #[error("{0}")]
    Unsupported(String),
    /// The driver is gone (its thread or its connection ended).
    #[error("the {0} is not answering")]
    Gone(&'static str),
}

/// What an arm can do besides moving and stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ArmCapabilities {
    /// Faults can be staged on it (simulation: a trainer's exercise).
    pub stage_faults: bool,
    /// It can be put back at home at once (simulation: no motion to approve).
    pub reset_home: bool,
}

/// An arm: its joint states, its events, a trajectory to run, a stop.
pub trait Arm: Send + Sync {
    /// What it is ("simulated Jaco2", or a driver's name), for logs and health.
    fn name(&self) -> &str;
    fn capabilities(&self) -> ArmCapabilities;
    /// The latest joint state (commanded and measured angles with their time stamp, and the
    /// driver's status: moving, stopped, executing which plan how far).
    fn state(&self) -> watch::Receiver<JointState>;
    /// What the arm reports: a suspected fault, a plan stopped, a plan run to its end, its
    /// driver lost or back.
    fn events(&self) -> broadcast::Receiver<CellEvent>;
    /// Whether its driver answers (the simulated arm's always does).
    fn link(&self) -> watch::Receiver<Link>;
    /// Runs a trajectory (`qs[i]` in rad at `times[i]` s from its start) as plan `plan_id`,
    /// planned in link epoch `link_epoch` (refused when the link has been lost since); its
    /// progress is in [`Arm::state`], its end an event.
    /// `dead_joint`: the locked joint whose encoder is dead (not watched). `grips`: where the
    /// fingers close or open on the way, in waypoint order (a pick and place's grip and release).
    fn execute(
        &self,
        plan_id: &str,
        link_epoch: u64,
        dead_joint: Option<JointNo>,
        motion: Motion,
    ) -> Result<(), RigError>;
    /// Stops now and holds (the e-stop). Never refused.
    fn stop(&self);
    /// Accepts commands again after a stop; nothing moves.
    fn release(&self) -> Result<(), RigError>;
    /// Stages `fault` (or clears it with `None`).
    fn stage_fault(&self, fault: Option<Fault>) -> Result<(), RigError>;
    /// Puts the arm at home at once.
    fn reset_home(&self) -> Result<(), RigError>;
}

/// The camera's latest observations (detections with the joint readings of their frame), newest
/// last, as many as a recovery or a verification reads; and the latest frames themselves for
/// recordings.
#[derive(Clone, Default)]
pub struct Observations {
    pub observed: Arc<Mutex<Vec<Observed>>>,
    pub recent: Arc<Mutex<VecDeque<RecentFrame>>>,
    /// The latest frames in a row without the tag, kept as they come (the state stream reads
    /// it 25 times a second for every client: no scan, no lock).
    without_tag: Arc<std::sync::atomic::AtomicUsize>,
    /// Every frame observed since the start (never cleared): 0 says that no frame has come yet,
    /// when `without_tag`'s 0 would read as "the tag is seen".
    frames: Arc<std::sync::atomic::AtomicU64>,
    /// When the last frame came: nanoseconds after [`process_epoch`], plus one (0: none yet).
    last_frame_ns: Arc<std::sync::atomic::AtomicU64>,
}

/// A camera whose last frame is older than this has stopped (a real camera gives 30 a second;
/// the simulated one, starved on a loaded machine, more than 10), s.
pub const CAMERA_STALLED_SECS: f64 = 1.0;

/// The instant the frame ages are counted from (the first use).
fn process_epoch() -> std::time::Instant {
    static EPOCH: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    *EPOCH.get_or_init(std::time::Instant::now)
}

/// Observations kept (about 100 s at 30 frames per second).
pub const KEPT_OBSERVATIONS: usize = 3000;
/// Frames kept for a recording.
pub const KEPT_FRAMES: usize = 45;

impl Observations {
    /// Adds a frame's observation (and the frame, for recordings).
    pub fn push(&self, observed: Observed, frame: RecentFrame) {
        use std::sync::atomic::Ordering;
        // The tag's count first, then the frame's time: a reader never sees a new frame's time
        // with the last frame's tag.
        if observed.detection.is_some() {
            self.without_tag.store(0, Ordering::Release);
        } else {
            self.without_tag.fetch_add(1, Ordering::AcqRel);
        }
        self.frames.fetch_add(1, Ordering::AcqRel);
        let since = u64::try_from(process_epoch().elapsed().as_nanos()).unwrap_or(u64::MAX - 1);
        self.last_frame_ns.store(since + 1, Ordering::Release);
        if let Ok(mut o) = self.observed.lock() {
            o.push(observed);
            let n = o.len();
            if n > KEPT_OBSERVATIONS {
                o.drain(0..n - KEPT_OBSERVATIONS);
            }
        }
        if let Ok(mut r) = self.recent.lock() {
            r.push_back(frame);
            while r.len() > KEPT_FRAMES {
                r.pop_front();
            }
        }
    }

    /// Forgets what was seen (a recovery or an execution starts afresh). The camera's own
    /// counts stay: a tag lost before is still lost after.
    pub fn clear(&self) {
        if let Ok(mut o) = self.observed.lock() {
            o.clear();
        }
    }

    /// How many observations there are.
    pub fn len(&self) -> usize {
        self.observed.lock().map(|o| o.len()).unwrap_or(0)
    }

    /// A copy of the observations.
    pub fn snapshot(&self) -> Vec<Observed> {
        self.observed.lock().map(|o| o.clone()).unwrap_or_default()
    }

    /// A copy of the latest `n` observations, oldest first.
    pub fn latest(&self, n: usize) -> Vec<Observed> {
        self.observed
            .lock()
            .map(|o| o[o.len().saturating_sub(n)..].to_vec())
            .unwrap_or_default()
    }

    /// Every frame observed since the start.
    pub fn frames(&self) -> u64 {
        self.frames.load(std::sync::atomic::Ordering::Acquire)
    }

    /// Whether the camera sees the tag now: its latest frame showed it, and is not older than
    /// [`CAMERA_STALLED_SECS`] (false before the first frame).
    pub fn tag_in_view(&self) -> bool {
        self.frames_without_tag() == 0
            && self
                .frame_age_secs()
                .is_some_and(|age| age <= CAMERA_STALLED_SECS)
    }

    /// How long ago the last frame came, s (None before the first).
    pub fn frame_age_secs(&self) -> Option<f64> {
        let at = self
            .last_frame_ns
            .load(std::sync::atomic::Ordering::Acquire)
            .checked_sub(1)?;
        let now = process_epoch().elapsed().as_nanos() as f64;
        Some(((now - at as f64) * 1e-9).max(0.0))
    }

    /// Why the camera cannot be worked with now, or None: it has given no frame yet, or none for
    /// [`CAMERA_STALLED_SECS`] (a camera unplugged, a topic that went quiet).
    pub fn stalled(&self, camera: &str) -> Option<String> {
        match self.frame_age_secs() {
            None => Some(format!(
                "the camera {camera} has given no frame yet: check that it is connected and running"
            )),
            Some(age) if age > CAMERA_STALLED_SECS => Some(format!(
                "the camera {camera} has given no frame for {age:.1} s: check that it is connected and running"
            )),
            Some(_) => None,
        }
    }

    /// The latest frames in a row that did not show the tag.
    pub fn frames_without_tag(&self) -> usize {
        self.without_tag.load(std::sync::atomic::Ordering::Acquire)
    }

    /// The last `n` frames kept, oldest first.
    pub fn last_frames(&self, n: usize) -> Vec<RecentFrame> {
        self.recent
            .lock()
            .map(|r| r.iter().rev().take(n).rev().cloned().collect())
            .unwrap_or_default()
    }
}

/// The tag a camera tracks: its family, id and printed side (the black square's edge, m).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TagSpec {
    pub family: String,
    pub id: u32,
    pub size_m: f64,
}

/// A camera: its frames (JPEG and overlay, for the stream) and what its tag tracking observed.
pub trait Camera: Send + Sync {
    /// "sim", "device:0", ...
    fn name(&self) -> &str;
    /// The intrinsics it knows (the simulated camera's nominal ones, a real camera's
    /// camera_info), or none: then its tag has no pose.
    fn intrinsics(&self) -> Option<vlink_engine::camera::Intrinsics>;
    /// The tag it tracks.
    fn tag(&self) -> TagSpec;
    /// Each frame as it comes, for the stream.
    fn frames(&self) -> broadcast::Receiver<CameraFrame>;
    /// What the tracking observed.
    fn observations(&self) -> &Observations;
    /// Whether its lens can be covered from here (the simulated camera's can).
    fn can_cover(&self) -> bool;
    /// Covers the lens (simulation: the trainer's "tag lost" exercise).
    fn cover(&self, covered: bool) -> Result<(), RigError>;
    /// Whether the lens is covered.
    fn covered(&self) -> bool;
}

#[cfg(test)]
mod tests {
    use super::*;
    use vlink_vision::detect::Detection;
    use vlink_vision::image::GrayImage;

    fn frame(seen: bool, t_secs: f64) -> (Observed, RecentFrame) {
        let detection = seen.then(|| Detection {
            id: 0,
            family: "tag36h11".into(),
            corners_px: [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]],
            hamming: 0,
            decision_margin: 50.0,
        });
        let observed = Observed {
            q_reading: [0.0; 6],
            t_secs,
            detection,
            others: vec![],
            pose: None,
            windowed: false,
        };
        (observed, (GrayImage::new(4, 4, 0), [0.0; 6], t_secs))
    }

    #[test]
    fn no_frame_yet_is_not_the_tag_in_view_and_a_clear_keeps_a_lost_tag_lost() {
        let o = Observations::default();
        // Before any frame: "0 frames without the tag", but not in view.
        assert_eq!((o.frames(), o.frames_without_tag()), (0, 0));
        assert!(!o.tag_in_view());
        let (ob, f) = frame(true, 0.0);
        o.push(ob, f);
        assert!(o.tag_in_view());
        for k in 0..3 {
            let (ob, f) = frame(false, 1.0 + k as f64);
            o.push(ob, f);
        }
        assert_eq!((o.frames(), o.frames_without_tag()), (4, 3));
        assert!(!o.tag_in_view());
        // A recovery's clear forgets the observations, not what the camera sees now.
        o.clear();
        assert_eq!(o.len(), 0);
        assert_eq!((o.frames(), o.frames_without_tag()), (4, 3));
        assert!(!o.tag_in_view());
        let (ob, f) = frame(true, 9.0);
        o.push(ob, f);
        assert!(o.tag_in_view());
        assert_eq!(o.frames_without_tag(), 0);
    }

    #[test]
    fn a_camera_with_no_frame_or_an_old_one_is_said_to_have_stopped() {
        let o = Observations::default();
        assert_eq!(o.frame_age_secs(), None);
        let why = o.stalled("sim").expect("no frame yet");
        assert!(why.contains("no frame yet"), "{why}");
        let (ob, f) = frame(true, 0.0);
        o.push(ob, f);
        let age = o.frame_age_secs().expect("a frame");
        assert!((0.0..0.5).contains(&age), "{age}");
        assert_eq!(o.stalled("sim"), None);
        std::thread::sleep(std::time::Duration::from_secs_f64(
            CAMERA_STALLED_SECS + 0.1,
        ));
        let age = o.frame_age_secs().expect("a frame");
        assert!(age > CAMERA_STALLED_SECS, "{age}");
        // Its last frame showed the tag, but that was before it stopped.
        assert_eq!(o.frames_without_tag(), 0);
        assert!(!o.tag_in_view());
        let why = o.stalled("device:0").expect("stalled");
        assert!(
            why.starts_with("the camera device:0 has given no frame for ")
                && why.ends_with(" s: check that it is connected and running"),
            "{why}"
        );
        // A new frame: working again.
        let (ob, f) = frame(false, 1.0);
        o.push(ob, f);
        assert_eq!(o.stalled("sim"), None);
    }

    #[test]
    fn latest_gives_the_last_n_oldest_first() {
        let o = Observations::default();
        assert!(o.latest(30).is_empty());
        for k in 0..50 {
            let (ob, f) = frame(k % 2 == 0, k as f64);
            o.push(ob, f);
        }
        let last: Vec<f64> = o.latest(30).iter().map(|x| x.t_secs).collect();
        assert_eq!(last, (20..50).map(|k| k as f64).collect::<Vec<_>>());
        assert_eq!(o.latest(500).len(), 50);
    }
}
