//! A real arm through its ROS 1 driver (kinova-ros for the Jaco2; any FollowJointTrajectory arm
//! by configuration), as an [`Arm`]: the driver's joint states become [`JointState`]s, a plan
//! becomes one FollowJointTrajectory goal, the e-stop cancels it and calls the driver's stop
//! service. The driver's controller replays the trajectory open-loop, so the plan is watched
//! here ([`super::monitor`]): a joint too far from the plan, or joint states that stop coming,
//! stop the arm and end the plan with the reason. A lost master or driver is a lost link: the
//! plan in progress is stopped, nothing runs until the link is back, and a plan approved in an
//! earlier link epoch is refused on the wire too.
//!
//! Everything runs on a thread of its own with its own runtime, so that nothing the server's
//! runtime is doing can delay a stop.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, watch};
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_ros1::{FingerGoal, GoalState, KinovaLink, LinkConfig, LinkState, TrajectoryGoal};

use super::monitor::{Tolerance, Watch};
use crate::server::joint::JointNo;
use crate::server::rig::{
    Arm, ArmCapabilities, CellEvent, Fault, JointState, Link, Motion, Progress, RigError,
};

/// How vlink reaches a ROS 1 arm (`[arm]` in the TOML file).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Ros1Settings {
    /// The ROS master (default: `ROS_MASTER_URI`, else http://127.0.0.1:11311).
    pub master_uri: String,
    /// kinova-ros's robot name (`j2n6s300`): the driver's topic, action and service names.
    pub robot: String,
    /// Overrides: the joint state topic, the FollowJointTrajectory action, the arm's six joint
    /// names (in the plan's order), the stop and start services (empty: none, as on a UR).
    pub joint_state_topic: Option<String>,
    pub trajectory_action: Option<String>,
    pub joint_names: Option<Vec<String>>,
    pub stop_service: Option<String>,
    pub start_service: Option<String>,
    /// A joint farther than this from the plan stops it, deg (default 2).
    pub max_deviation_deg: f64,
}

impl Default for Ros1Settings {
    fn default() -> Self {
        Self {
            master_uri: std::env::var("ROS_MASTER_URI")
                .ok()
                .filter(|v| !v.is_empty())
                .unwrap_or_else(|| "http://127.0.0.1:11311".into()),
            robot: "j2n6s300".into(),
            joint_state_topic: None,
            trajectory_action: None,
            joint_names: None,
            stop_service: None,
            start_service: None,
            max_deviation_deg: 2.0,
        }
    }
}

impl Ros1Settings {
    /// The link's configuration: kinova-ros's names for the robot, with the overrides.
    pub fn link_config(&self) -> Result<LinkConfig, String> {
        let mut c = LinkConfig::kinova(&self.master_uri, &self.robot);
        if let Some(t) = &self.joint_state_topic {
            c.joint_state_topic = t.clone();
        }
        if let Some(a) = &self.trajectory_action {
            c.trajectory_action = a.clone();
        }
        if let Some(names) = &self.joint_names {
            if names.len() != N_JOINTS {
                return Err(format!(
                    "[arm] joint_names has {} names: the arm has {N_JOINTS} joints",
                    names.len()
                ));
            }
            c.arm_joints = names.clone();
        }
        let service = |s: &Option<String>, default: Option<String>| match s.as_deref() {
            Some("") => None,
            Some(name) => Some(name.to_string()),
            None => default,
        };
        c.stop_service = service(&self.stop_service, c.stop_service.clone());
        c.start_service = service(&self.start_service, c.start_service.clone());
        if !(self.max_deviation_deg.is_finite() && (0.1..=30.0).contains(&self.max_deviation_deg)) {
            return Err(format!(
                "[arm] max_deviation_deg {} must be in [0.1, 30]",
                self.max_deviation_deg
            ));
        }
        Ok(c)
    }
}

/// How long a trajectory sent to the driver holds still at its end, s.
const FINAL_HOLD_SECS: f64 = 1.0;

/// The finger action's goal for closed fingers, Kinova API units (kinova-ros's 0 open to about
/// 6800 closed; the fingers stop earlier on a part).
const FINGERS_CLOSED_UNITS: f32 = 6800.0;
/// And for open fingers.
const FINGERS_OPEN_UNITS: f32 = 0.0;
/// A closing finger goal the driver aborts with the fingers at least this far closed (of
/// [`FINGERS_CLOSED_UNITS`]) has gripped a part: kinova-ros's finger action aborts when the
/// fingers stall, which is what they do on a part (kinova_fingers_action.cpp).
const GRIPPED_FRACTION: f32 = 0.1;
/// The fingers' joint state at [`FINGERS_CLOSED_UNITS`], rad: kinova-ros reports a finger's
/// position as units * 80 / 6800 deg, in radians (kinova_arm.cpp's joint state).
const FINGERS_CLOSED_RAD: f64 = 80.0 * std::f64::consts::PI / 180.0;
/// A finger goal that has not ended after this long stops the arm, s.
const FINGERS_TIMEOUT_SECS: f64 = 10.0;

enum Command {
    Execute {
        plan_id: String,
        link_epoch: u64,
        dead_joint: Option<JointNo>,
        motion: Motion,
    },
    Stop,
    Release(std::sync::mpsc::Sender<Result<(), RigError>>),
}

/// The ROS 1 arm as the server holds it.
pub struct Ros1Arm {
    name: String,
    /// The driver has a finger action (kinova-ros's; a UR's driver has none).
    has_fingers: bool,
    commands: mpsc::UnboundedSender<Command>,
    state: watch::Receiver<JointState>,
    events: broadcast::Sender<CellEvent>,
    link: watch::Receiver<Link>,
}

impl Arm for Ros1Arm {
    fn name(&self) -> &str {
        &self.name
    }
    fn capabilities(&self) -> ArmCapabilities {
        ArmCapabilities {
            stage_faults: false,
            reset_home: false,
        }
    }
    fn state(&self) -> watch::Receiver<JointState> {
        self.state.clone()
    }
    fn events(&self) -> broadcast::Receiver<CellEvent> {
        self.events.subscribe()
    }
    fn link(&self) -> watch::Receiver<Link> {
        self.link.clone()
    }
    fn execute(
        &self,
        plan_id: &str,
        link_epoch: u64,
        dead_joint: Option<JointNo>,
        motion: Motion,
    ) -> Result<(), RigError> {
        if let Some(problem) = motion.problem() {
            return Err(RigError::Unsupported(problem));
        }
        if !motion.grips.is_empty() && !self.has_fingers {
            return Err(RigError::Unsupported(format!(
                "{} has no finger action configured: a plan that grips cannot run on it",
                self.name
            )));
        }
        self.commands
            .send(Command::Execute {
                plan_id: plan_id.to_string(),
                link_epoch,
                dead_joint,
                motion,
            })
            .map_err(|_| RigError::Gone("arm"))
    }
    fn stop(&self) {
        let _ = self.commands.send(Command::Stop);
    }
    fn release(&self) -> Result<(), RigError> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.commands
            .send(Command::Release(tx))
            .map_err(|_| RigError::Gone("arm"))?;
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| RigError::Gone("arm's driver (its start service did not answer in 5 s)"))?
    }
    fn stage_fault(&self, _fault: Option<Fault>) -> Result<(), RigError> {
        Err(RigError::Unsupported(format!(
            "{} is a real arm: faults cannot be staged on it",
            self.name
        )))
    }
    fn reset_home(&self) -> Result<(), RigError> {
        Err(RigError::Unsupported(format!(
            "{} is a real arm: it cannot be put back home at once (move it with a plan or its pendant)",
            self.name
        )))
    }
}

/// A ROS camera's frames and camera_info, as its subscriber on the arm's thread receives them.
pub type CameraTopics = (
    watch::Receiver<Option<Arc<vlink_ros1::GrayFrame>>>,
    watch::Receiver<Option<vlink_ros1::CameraIntrinsics>>,
);

/// A ROS camera's subscriber, on a thread and runtime of its own (decoding frames is CPU work
/// that must not sit in front of the arm's stop), until `stop_thread` is set.
pub fn start_camera(
    master_uri: &str,
    namespace: &str,
    stop_thread: Arc<std::sync::atomic::AtomicBool>,
) -> Result<(CameraTopics, std::thread::JoinHandle<()>), String> {
    let config = vlink_ros1::CameraConfig::new(master_uri, namespace);
    let (topics_tx, topics_rx) = std::sync::mpsc::channel::<Result<CameraTopics, String>>();
    let thread = std::thread::Builder::new()
        .name("ros1-camera".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    let _ = topics_tx.send(Err(format!("the ROS camera's runtime: {e}")));
                    return;
                }
            };
            rt.block_on(async move {
                let camera = match vlink_ros1::RosCamera::connect(config).await {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = topics_tx.send(Err(format!("the ROS camera: {e}")));
                        return;
                    }
                };
                let _ = topics_tx.send(Ok((camera.frames(), camera.camera_info())));
                while !stop_thread.load(std::sync::atomic::Ordering::Acquire) {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            });
        })
        .map_err(|e| e.to_string())?;
    let topics = topics_rx
        .recv_timeout(Duration::from_secs(10))
        .map_err(|_| "the ROS camera's subscriber did not start in 10 s".to_string())??;
    Ok((topics, thread))
}

/// The arm's thread and the handles to it.
pub fn start(
    settings: &Ros1Settings,
    stop_thread: Arc<std::sync::atomic::AtomicBool>,
) -> Result<(Ros1Arm, std::thread::JoinHandle<()>), String> {
    let config = settings.link_config()?;
    let tolerance = Tolerance {
        deviation_rad: settings.max_deviation_deg.to_radians(),
        silence_secs: config.stale_after().as_secs_f64(),
        ..Tolerance::default()
    };
    let name = format!("ROS 1 {} at {}", settings.robot, settings.master_uri);
    let has_fingers = config.finger_action.is_some();
    let (cmd_tx, cmd_rx) = mpsc::unbounded_channel();
    let (state_tx, state_rx) = watch::channel(JointState {
        t_secs: 0.0,
        q_cmd_deg: [f64::NAN; N_JOINTS],
        q_measured_deg: [f64::NAN; N_JOINTS],
        moving: false,
        estopped: false,
        suspected_joint: None,
        executing: None,
        fingers_closed_pct: None,
        driver_stamp_unix: None,
    });
    let (events_tx, _) = broadcast::channel(64);
    let (link_tx, link_rx) = watch::channel(Link {
        connected: false,
        epoch: 0,
        reason: Some("connecting to the ROS master".into()),
    });
    let events = events_tx.clone();
    let thread = std::thread::Builder::new()
        .name("ros1-arm".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::error!(error = %e, "the ROS arm's runtime did not start");
                    return;
                }
            };
            rt.block_on(drive(
                config,
                tolerance,
                cmd_rx,
                state_tx,
                events,
                link_tx,
                stop_thread,
            ));
        })
        .map_err(|e| e.to_string())?;
    Ok((
        Ros1Arm {
            name,
            has_fingers,
            commands: cmd_tx,
            state: state_rx,
            events: events_tx,
            link: link_rx,
        },
        thread,
    ))
}

/// A part of a plan on a ROS cell: a trajectory goal, or a finger goal between two (the arm
/// holding still). `plan_t_secs`: where the part starts in the plan; `plan_part_secs`: how
/// long the plan gives it.
#[derive(Debug, Clone, PartialEq)]
enum Stage {
    Move {
        times: Vec<f64>,
        qs: Vec<Joints>,
        plan_t_secs: f64,
    },
    Fingers {
        close: bool,
        at: Joints,
        plan_t_secs: f64,
        plan_part_secs: f64,
    },
}

/// Splits `motion` (checked: [`Motion::problem`]) at its gripper steps: the trajectory up to
/// each grip's waypoint, the fingers there, the trajectory on from the end of the plan's hold.
fn stages(motion: &Motion) -> VecDeque<Stage> {
    let mut out = VecDeque::new();
    let last = motion.qs.len().saturating_sub(1);
    let part = |from: usize, to: usize| {
        let t0 = motion.times[from];
        Stage::Move {
            times: motion.times[from..=to].iter().map(|t| t - t0).collect(),
            qs: motion.qs[from..=to].to_vec(),
            plan_t_secs: t0,
        }
    };
    let mut from = 0;
    for g in &motion.grips {
        if g.waypoint > from {
            out.push_back(part(from, g.waypoint));
        }
        out.push_back(Stage::Fingers {
            close: g.close,
            at: motion.qs[g.waypoint],
            plan_t_secs: motion.times[g.waypoint],
            plan_part_secs: motion.times[g.waypoint + 1] - motion.times[g.waypoint],
        });
        from = g.waypoint + 1;
    }
    if last > from || out.is_empty() {
        out.push_back(part(from.min(last), last));
    }
    out
}

/// The goal a part of a plan is on the wire as.
enum Goal_ {
    Move(TrajectoryGoal),
    Fingers { goal: FingerGoal, close: bool },
}

impl Goal_ {
    async fn cancel(&self) {
        let _ = match self {
            Self::Move(g) => g.cancel().await,
            Self::Fingers { goal, .. } => goal.cancel().await,
        };
    }
}

/// Where a part sits in its plan, for the progress: its start, its length, the plan's.
#[derive(Clone, Copy)]
struct Place {
    plan_t_secs: f64,
    part_secs: f64,
    plan_secs: f64,
}

/// A plan on its way.
struct Running {
    plan_id: String,
    watch: Watch,
    goal: Goal_,
    started: Instant,
    end: End_,
    later: VecDeque<Stage>,
    place: Place,
}

/// What a plan's goal needs besides itself: the plan's last waypoint, the dead joint (0-based,
/// not watched, not touched up), the link epoch it was planned in, the touch-ups made.
#[derive(Clone, Copy)]
struct End_ {
    end: Joints,
    dead: Option<usize>,
    link_epoch: u64,
    touch_ups: u32,
}

/// A goal handed to the driver and not yet accepted on the wire (the link waits for the action
/// server): the main loop goes on meanwhile, so that a stop never waits for it.
struct Pending {
    plan_id: String,
    watch: Watch,
    end: End_,
    later: VecDeque<Stage>,
    place: Place,
}

/// What the link's slow calls, made in tasks of their own, answer.
enum Answer {
    /// A goal on the wire, or why not; `what` it was, for the refusal ("it", "the end's
    /// touch-up", "the fingers' closing").
    Goal(Result<Goal_, vlink_ros1::LinkError>, &'static str),
    Started(
        Result<String, vlink_ros1::LinkError>,
        std::sync::mpsc::Sender<Result<(), RigError>>,
    ),
}

/// A goal that ends farther than this from the plan's last waypoint (any healthy joint, rad) is
/// followed by a short touch-up goal to it: kinova-ros replays velocities open-loop, and lands a
/// few tenths of a degree off.
const TOUCH_UP_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
/// At most this many touch-ups per plan.
const MAX_TOUCH_UPS: u32 = 2;

/// The driver's latest six arm joints, rad.
fn arm_joints(s: &vlink_ros1::JointSample) -> Option<Joints> {
    (s.positions_rad.len() == N_JOINTS).then(|| std::array::from_fn(|i| s.positions_rad[i]))
}

#[allow(clippy::too_many_arguments)]
async fn drive(
    config: LinkConfig,
    tolerance: Tolerance,
    mut commands: mpsc::UnboundedReceiver<Command>,
    state_tx: watch::Sender<JointState>,
    events: broadcast::Sender<CellEvent>,
    link_tx: watch::Sender<Link>,
    stop_thread: Arc<std::sync::atomic::AtomicBool>,
) {
    let link = match KinovaLink::connect(config).await {
        Ok(l) => Arc::new(l),
        Err(e) => {
            let _ = link_tx.send(Link {
                connected: false,
                epoch: 0,
                reason: Some(format!("the ROS link's configuration: {e}")),
            });
            return;
        }
    };
    let t0 = Instant::now();
    let mut connection = link.connection();
    let mut joints = link.joint_states();
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let (answer_tx, mut answers) = mpsc::unbounded_channel::<Answer>();
    let mut running: Option<Running> = None;
    let mut pending: Option<Pending> = None;
    let mut estopped = false;
    let mut suspected: Option<JointNo> = None;
    let mut last_sample_at: Option<Instant> = None;
    let mut was_connected = false;
    // Hands a trajectory goal to the link in a task of its own (the answer comes as
    // `Answer::Goal`).
    let send_goal = |epoch: u64, times: &[f64], qs: &[Joints], what: &'static str| {
        let (link, tx) = (link.clone(), answer_tx.clone());
        let times = times.to_vec();
        let positions: Vec<Vec<f64>> = qs.iter().map(|q| q.to_vec()).collect();
        tokio::spawn(async move {
            let r = link.execute(epoch, &times, &positions, None).await;
            let _ = tx.send(Answer::Goal(r.map(Goal_::Move), what));
        });
    };
    // And a finger goal, likewise.
    let send_fingers = |epoch: u64, close: bool| {
        let (link, tx) = (link.clone(), answer_tx.clone());
        tokio::spawn(async move {
            let (units, what) = if close {
                (FINGERS_CLOSED_UNITS, "the fingers' closing")
            } else {
                (FINGERS_OPEN_UNITS, "the fingers' opening")
            };
            let r = link.grip(epoch, units).await;
            let _ = tx.send(Answer::Goal(
                r.map(|goal| Goal_::Fingers { goal, close }),
                what,
            ));
        });
    };
    // Starts the next part of a plan: its goal on its way, watched (a finger goal's watch holds
    // the arm where it is). None when nothing is left.
    let start_stage = |plan_id: String, e: End_, mut later: VecDeque<Stage>, plan_secs: f64| {
        // The part's watch, where it ends, its start in the plan and its length there.
        let (watch, end, plan_t_secs, part_secs) = match later.pop_front()? {
            Stage::Move {
                mut times,
                mut qs,
                plan_t_secs,
            } => {
                let (t_end, q_end) = (*times.last()?, *qs.last()?);
                // A final hold: kinova-ros replays velocities open-loop from a queue, so the
                // arm is still moving at the last point's time; its server aborts a goal whose
                // joints move at the end. Holding still for a moment ends it at rest
                // (kinova_joint_trajectory_controller.cpp, tests/ros's fake).
                times.push(t_end + FINAL_HOLD_SECS);
                qs.push(q_end);
                send_goal(e.link_epoch, &times, &qs, "it");
                (Watch::new(times, qs, tolerance), q_end, plan_t_secs, t_end)
            }
            Stage::Fingers {
                close,
                at,
                plan_t_secs,
                plan_part_secs,
            } => {
                send_fingers(e.link_epoch, close);
                (
                    Watch::new(vec![0.0], vec![at], tolerance),
                    at,
                    plan_t_secs,
                    plan_part_secs,
                )
            }
        };
        Some(Pending {
            plan_id,
            watch: watch.ignoring(e.dead),
            end: End_ {
                end,
                touch_ups: 0,
                ..e
            },
            later,
            place: Place {
                plan_t_secs,
                part_secs,
                plan_secs,
            },
        })
    };
    let publish =
        |running: &Option<Running>,
         estopped: bool,
         suspected: Option<JointNo>,
         measured: Option<(Joints, std::time::SystemTime, Option<f64>)>| {
            state_tx.send_modify(|s| {
                let now = Instant::now();
                s.t_secs = now.duration_since(t0).as_secs_f64();
                if let Some((m, stamp, fingers_pct)) = measured {
                    s.q_measured_deg = m.map(f64::to_degrees);
                    s.fingers_closed_pct = fingers_pct;
                    s.driver_stamp_unix = stamp
                        .duration_since(std::time::UNIX_EPOCH)
                        .ok()
                        .map(|d| d.as_secs_f64());
                }
                s.estopped = estopped;
                s.suspected_joint = suspected;
                match running {
                    Some(r) => {
                        let t = now.duration_since(r.started).as_secs_f64();
                        if let Some(q) = r.watch.reference(t) {
                            s.q_cmd_deg = q.map(f64::to_degrees);
                        }
                        // The plan's time: the part's start in it, and how far the part is.
                        let p = r.place;
                        let d = p.plan_secs;
                        let t_plan = (p.plan_t_secs + t.min(p.part_secs)).min(d);
                        s.moving = true;
                        s.executing = Some(Progress {
                            plan_id: r.plan_id.clone(),
                            t_secs: t_plan,
                            duration_secs: d,
                            fraction: (t_plan / d.max(1e-9)).min(1.0),
                        });
                    }
                    None => {
                        // At rest the arm is commanded to hold where it is.
                        s.q_cmd_deg = s.q_measured_deg;
                        s.moving = false;
                        s.executing = None;
                    }
                }
            });
        };
    // Ends the plan in progress (or the one whose goal is on its way) with `reason`.
    let stopped = |running: &mut Option<Running>, pending: &mut Option<Pending>, reason: &str| {
        let id = running
            .take()
            .map(|r| r.plan_id)
            .or_else(|| pending.take().map(|p| p.plan_id));
        if let Some(plan_id) = id {
            let _ = events.send(CellEvent::ExecutionStopped {
                plan_id,
                reason: reason.to_string(),
            });
        }
    };
    loop {
        if stop_thread.load(std::sync::atomic::Ordering::Acquire) {
            if running.is_some() || pending.is_some() {
                log_stop(link.stop().await, "shutdown");
            }
            return;
        }
        tokio::select! {
            // A command first when several are ready: the e-stop is one.
            biased;
            c = commands.recv() => {
                let Some(c) = c else { return };
                match c {
                    Command::Stop => {
                        // Never refused, never behind another call: the cancel goes on the wire
                        // first (a goal still on its way is cancelled by the link when it lands).
                        let report = link.stop().await;
                        estopped = true;
                        stopped(&mut running, &mut pending, "the e-stop");
                        log_stop(report, "e-stop");
                        publish(&running, estopped, suspected, None);
                    }
                    Command::Release(reply) => {
                        let (link, tx) = (link.clone(), answer_tx.clone());
                        tokio::spawn(async move {
                            let r = link.start().await;
                            let _ = tx.send(Answer::Started(r, reply));
                        });
                    }
                    Command::Execute { plan_id, link_epoch, dead_joint, motion } => {
                        if running.is_some() || pending.is_some() {
                            let _ = events.send(CellEvent::ExecutionStopped { plan_id, reason: "another plan is running".into() });
                            continue;
                        }
                        let plan_secs = motion.times.last().copied().unwrap_or(0.0);
                        let dead = dead_joint.map(JointNo::index);
                        let e = End_ { end: [0.0; N_JOINTS], dead, link_epoch, touch_ups: 0 };
                        match start_stage(plan_id.clone(), e, stages(&motion), plan_secs) {
                            Some(p) => pending = Some(p),
                            None => {
                                let _ = events.send(CellEvent::ExecutionStopped { plan_id, reason: "the plan has no waypoints".into() });
                                continue;
                            }
                        }
                        suspected = None;
                    }
                }
            }
            a = answers.recv() => {
                let Some(a) = a else { return };
                match a {
                    Answer::Goal(r, what) => {
                        let Some(p) = pending.take() else {
                            // Its plan was stopped while the goal was on its way: the link
                            // cancelled it (its stop latch), or it is cancelled here.
                            if let Ok(goal) = r { goal.cancel().await; }
                            continue;
                        };
                        match r {
                            Ok(goal) => running = Some(Running { plan_id: p.plan_id, watch: p.watch, goal, started: Instant::now(), end: p.end, later: p.later, place: p.place }),
                            Err(e) => {
                                let _ = events.send(CellEvent::ExecutionStopped { plan_id: p.plan_id, reason: format!("the driver did not take {what}: {e}") });
                            }
                        }
                    }
                    Answer::Started(r, reply) => {
                        let r = r.map(|text| {
                            tracing::info!(answer = %text, "release: the driver's start service");
                        }).map_err(|e| RigError::Unsupported(format!("the driver's start service: {e}")));
                        if r.is_ok() {
                            estopped = false;
                            suspected = None;
                        }
                        let _ = reply.send(r);
                    }
                }
                publish(&running, estopped, suspected, None);
            }
            changed = connection.changed() => {
                if changed.is_err() { return; }
                let c = connection.borrow_and_update().clone();
                let up = c.is_connected();
                let reason = match &c.state {
                    LinkState::Disconnected { reason } => Some(reason.clone()),
                    LinkState::Connecting => Some("connecting to the ROS master".into()),
                    LinkState::Connected => None,
                };
                let _ = link_tx.send(Link { connected: up, epoch: c.epoch, reason: reason.clone() });
                if was_connected && !up {
                    // Lost: the plan in progress is stopped (the stop reaches the driver if its
                    // connection still stands), and the workflow told.
                    let reason = reason.unwrap_or_else(|| "lost".into());
                    if running.is_some() || pending.is_some() {
                        log_stop(link.stop().await, "the link lost");
                        estopped = true;
                        stopped(&mut running, &mut pending, &format!("the arm's driver was lost: {reason}"));
                    }
                    let _ = events.send(CellEvent::LinkLost(reason));
                    publish(&running, estopped, suspected, None);
                } else if !was_connected && up && c.epoch > 1 {
                    let _ = events.send(CellEvent::LinkRestored);
                }
                was_connected = up;
            }
            changed = joints.changed() => {
                if changed.is_err() { return; }
                let Some((measured, received_at, stamp, fingers)) = joints.borrow_and_update().as_ref().and_then(|s| Some((arm_joints(s)?, s.received_at, s.stamp, fingers_pct(s)))) else { continue };
                last_sample_at = Some(received_at);
                let breach = running.as_ref().and_then(|r| {
                    r.watch.reading(received_at.saturating_duration_since(r.started).as_secs_f64(), &measured)
                });
                if let Some(breach) = breach {
                    log_stop(link.stop().await, "the path watch");
                    estopped = true;
                    stopped(&mut running, &mut pending, &breach.to_string());
                    if let super::monitor::Breach::Deviation { joint, .. } = breach {
                        if let Some(j) = JointNo::from_index(joint) {
                            suspected = Some(j);
                            let _ = events.send(CellEvent::FaultSuspected(j));
                        }
                    }
                }
                publish(&running, estopped, suspected, Some((measured, stamp, fingers)));
            }
            _ = tick.tick() => {
                match running.as_ref().and_then(|r| ending(r, last_sample_at)) {
                    Some(End::Done) => {
                        let Some(r) = running.take() else { continue };
                        // Where the arm is, against the part's end: a touch-up when it is off.
                        let here = joints.borrow().as_ref().and_then(arm_joints);
                        let e = r.end;
                        let off = here.map(|h| (0..N_JOINTS).filter(|&i| Some(i) != e.dead).map(|i| (h[i] - e.end[i]).abs()).fold(0.0f64, f64::max));
                        let moved = matches!(r.goal, Goal_::Move(_));
                        match (here, off) {
                            (Some(here), Some(off)) if moved && off > TOUCH_UP_RAD && e.touch_ups < MAX_TOUCH_UPS => {
                                // Straight to the end in 1 s (it is within the watch's 2 deg),
                                // then a hold; the dead joint stays where it reads.
                                let mut target = e.end;
                                if let Some(d) = e.dead { target[d] = here[d]; }
                                let times = [0.0, 1.0, 1.0 + FINAL_HOLD_SECS];
                                let qs = [here, target, target];
                                tracing::info!(plan = %r.plan_id, off_deg = off.to_degrees(), "the arm ended off the plan's end: a touch-up");
                                send_goal(e.link_epoch, &times, &qs, "the end's touch-up");
                                pending = Some(Pending {
                                    plan_id: r.plan_id,
                                    watch: Watch::new(times.to_vec(), qs.to_vec(), tolerance).ignoring(e.dead),
                                    end: End_ { touch_ups: e.touch_ups + 1, ..e },
                                    later: r.later,
                                    place: Place { plan_t_secs: r.place.plan_t_secs + r.place.part_secs, part_secs: 0.0, ..r.place },
                                });
                            }
                            _ if r.later.is_empty() => {
                                let _ = events.send(CellEvent::ExecutionDone(r.plan_id));
                            }
                            _ => {
                                if let Goal_::Fingers { goal, close } = &r.goal {
                                    tracing::info!(plan = %r.plan_id, close, state = goal.state().name(), "the fingers' part done");
                                }
                                pending = start_stage(r.plan_id, e, r.later, r.place.plan_secs);
                            }
                        }
                    }
                    Some(End::Stopped { reason, stop }) => {
                        if stop {
                            log_stop(link.stop().await, "the plan stopped");
                            estopped = true;
                        }
                        stopped(&mut running, &mut pending, &reason);
                    }
                    None => {}
                }
                if running.is_some() || state_tx.borrow().executing.is_some() {
                    publish(&running, estopped, suspected, None);
                }
            }
        }
    }
}

/// How a plan ended, seen at a tick.
enum End {
    Done,
    /// With the reason; `stop`: the arm is stopped too (it may still move).
    Stopped {
        reason: String,
        stop: bool,
    },
}

/// Whether plan `r`'s part has ended: joint states too long silent, or its goal terminal or
/// lost (a finger goal also when it takes too long).
fn ending(r: &Running, last_sample_at: Option<Instant>) -> Option<End> {
    let silent = last_sample_at.map_or(r.started.elapsed(), |t| {
        t.elapsed().min(r.started.elapsed())
    });
    if let Some(breach) = r.watch.silence(silent.as_secs_f64()) {
        return Some(End::Stopped {
            reason: breach.to_string(),
            stop: true,
        });
    }
    match &r.goal {
        Goal_::Move(goal) => goal_ending(goal.state(), "goal", |x| {
            Some(x.error_string).filter(|s| !s.is_empty())
        }),
        Goal_::Fingers { goal, close } => {
            let state = goal.state();
            // kinova-ros's finger action aborts when the fingers stall: on a part, that is a
            // grip.
            if let GoalState::Aborted {
                result: Some(f), ..
            } = &state
            {
                let mean_units = f.finger_units.iter().sum::<f32>() / 3.0;
                if *close && mean_units >= GRIPPED_FRACTION * FINGERS_CLOSED_UNITS {
                    tracing::info!(units = ?f.finger_units, "the fingers stalled closing: gripped");
                    return Some(End::Done);
                }
            }
            let what = if *close {
                "closing fingers' goal"
            } else {
                "opening fingers' goal"
            };
            goal_ending(state, what, |f| {
                Some(format!("the fingers at {:?} units", f.finger_units))
            })
            .or_else(|| {
                (r.started.elapsed().as_secs_f64() > FINGERS_TIMEOUT_SECS).then(|| End::Stopped {
                    reason: format!(
                        "the driver's {what} did not end within {FINGERS_TIMEOUT_SECS} s: the arm was stopped"
                    ),
                    stop: true,
                })
            })
        }
    }
}

/// How a goal in `state` ends its part, if it has: `said` gives the driver's words from its
/// result.
fn goal_ending<R, F>(
    state: GoalState<R, F>,
    what: &str,
    said: impl Fn(R) -> Option<String>,
) -> Option<End> {
    let name = state.name();
    match state {
        GoalState::Succeeded { .. } => Some(End::Done),
        GoalState::Aborted { text, result }
        | GoalState::Rejected { text, result }
        | GoalState::Preempted { text, result }
        | GoalState::Recalled { text, result } => {
            let words = result
                .and_then(&said)
                .or(Some(text).filter(|s| !s.is_empty()));
            Some(End::Stopped {
                reason: match words {
                    Some(s) => format!("the driver {name} the {what}: {s}"),
                    None => format!("the driver {name} the {what} (it gave no reason)"),
                },
                stop: false,
            })
        }
        GoalState::Lost { reason } => Some(End::Stopped {
            reason: format!("the {what} was lost ({reason}): the arm was stopped"),
            stop: true,
        }),
        _ => None,
    }
}

/// How far the driver's fingers are closed, %, from its finger joints (none: no percentage).
fn fingers_pct(s: &vlink_ros1::JointSample) -> Option<f64> {
    let f = s.fingers_rad.as_ref().filter(|f| !f.is_empty())?;
    let mean = f.iter().sum::<f64>() / f.len() as f64;
    Some((mean / FINGERS_CLOSED_RAD * 100.0).clamp(0.0, 100.0))
}

/// What a stop did, in the log: a cancel that could not be sent at once, and the driver's stop
/// service's answer when it comes (awaited off the loop: the loop never waits on it).
fn log_stop(report: vlink_ros1::StopReport, why: &'static str) {
    if let Err(e) = &report.cancel {
        tracing::error!(error = %e, why, "stop: the trajectory cancel");
    }
    if let Some(service) = report.service {
        tokio::spawn(async move {
            match service.wait().await {
                Ok(text) => tracing::info!(answer = %text, why, "stop: the driver's stop service"),
                Err(e) => tracing::error!(error = %e, why, "stop: the driver's stop service"),
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::rig::GripStep;

    fn q(x: f64) -> Joints {
        [x, 0.1, 0.2, 0.3, 0.4, 0.5]
    }

    /// A pick and place's shape: down to the pick (waypoint 2), the grip's hold to 3, over to
    /// the place (5), the release's hold to 6, up (7).
    fn pick_and_place() -> Motion {
        Motion {
            times: vec![0.0, 1.0, 2.0, 2.5, 4.0, 5.0, 5.5, 6.5],
            qs: vec![
                q(0.0),
                q(0.1),
                q(0.2),
                q(0.2),
                q(0.4),
                q(0.5),
                q(0.5),
                q(0.6),
            ],
            grips: vec![
                GripStep {
                    waypoint: 2,
                    close: true,
                    target_m: [0.0; 3],
                },
                GripStep {
                    waypoint: 5,
                    close: false,
                    target_m: [0.0; 3],
                },
            ],
        }
    }

    #[test]
    fn a_pick_and_place_is_split_at_its_grip_and_release() {
        let m = pick_and_place();
        assert_eq!(m.problem(), None);
        let s: Vec<Stage> = stages(&m).into();
        assert_eq!(
            s,
            vec![
                Stage::Move {
                    times: vec![0.0, 1.0, 2.0],
                    qs: vec![q(0.0), q(0.1), q(0.2)],
                    plan_t_secs: 0.0
                },
                Stage::Fingers {
                    close: true,
                    at: q(0.2),
                    plan_t_secs: 2.0,
                    plan_part_secs: 0.5
                },
                Stage::Move {
                    times: vec![0.0, 1.5, 2.5],
                    qs: vec![q(0.2), q(0.4), q(0.5)],
                    plan_t_secs: 2.5
                },
                Stage::Fingers {
                    close: false,
                    at: q(0.5),
                    plan_t_secs: 5.0,
                    plan_part_secs: 0.5
                },
                Stage::Move {
                    times: vec![0.0, 1.0],
                    qs: vec![q(0.5), q(0.6)],
                    plan_t_secs: 5.5
                },
            ]
        );
    }

    #[test]
    fn a_motion_without_grips_is_one_goal_and_a_grip_at_the_start_or_end_makes_no_empty_goal() {
        let mut m = pick_and_place();
        m.grips.clear();
        let s: Vec<Stage> = stages(&m).into();
        assert_eq!(s.len(), 1);
        assert!(matches!(&s[0], Stage::Move { times, .. } if times.len() == 8));
        // One waypoint: one goal of one point (the final hold is added when it is sent).
        let one = Motion {
            times: vec![0.0],
            qs: vec![q(0.0)],
            grips: vec![],
        };
        assert_eq!(stages(&one).len(), 1);
        // Fingers first, then the rest; fingers last, nothing after.
        let m = Motion {
            times: vec![0.0, 0.5, 1.5],
            qs: vec![q(0.0), q(0.0), q(0.3)],
            grips: vec![GripStep {
                waypoint: 0,
                close: true,
                target_m: [0.0; 3],
            }],
        };
        let s: Vec<Stage> = stages(&m).into();
        assert!(matches!(s[0], Stage::Fingers { close: true, .. }), "{s:?}");
        assert!(
            matches!(&s[1], Stage::Move { times, .. } if times == &vec![0.0, 1.0]),
            "{s:?}"
        );
        assert_eq!(s.len(), 2);
        let m = Motion {
            times: vec![0.0, 1.0, 1.5],
            qs: vec![q(0.0), q(0.3), q(0.3)],
            grips: vec![GripStep {
                waypoint: 1,
                close: false,
                target_m: [0.0; 3],
            }],
        };
        let s: Vec<Stage> = stages(&m).into();
        assert_eq!(s.len(), 2, "{s:?}");
        assert!(matches!(s[1], Stage::Fingers { close: false, .. }), "{s:?}");
    }

    #[test]
    fn a_grip_where_the_arm_does_not_hold_still_or_out_of_order_is_refused() {
        let mut m = pick_and_place();
        m.grips[0].waypoint = 1; // the arm moves from waypoint 1 to 2
        assert!(m.problem().expect("refused").contains("hold still"));
        let mut m = pick_and_place();
        m.grips.swap(0, 1);
        assert!(m.problem().expect("refused").contains("in order"));
        let mut m = pick_and_place();
        m.grips[1].waypoint = 7; // the last waypoint: no hold after it
        assert!(m.problem().expect("refused").contains("inside the motion"));
        m.grips[1].waypoint = usize::MAX;
        assert!(m.problem().expect("refused").contains("inside the motion"));
        let mut m = pick_and_place();
        m.times.pop();
        assert!(m.problem().expect("refused").contains("times for"));
    }

    #[test]
    fn the_fingers_percentage_is_read_from_kinovas_finger_joints() {
        let sample = |fingers: Option<Vec<f64>>| vlink_ros1::JointSample {
            seq: 1,
            epoch: 1,
            header_seq: 0,
            stamp: std::time::SystemTime::now(),
            received_at: Instant::now(),
            positions_rad: vec![0.0; 6],
            velocities_rad_s: None,
            efforts_nm: None,
            fingers_rad: fingers,
        };
        // 3400 units = 40 deg of kinova-ros's finger joint: half closed.
        let half = 40f64.to_radians();
        let pct = fingers_pct(&sample(Some(vec![half; 3]))).expect("pct");
        assert!((pct - 50.0).abs() < 1e-9, "{pct}");
        assert_eq!(fingers_pct(&sample(None)), None);
        assert_eq!(fingers_pct(&sample(Some(vec![]))), None);
        assert_eq!(fingers_pct(&sample(Some(vec![2.0; 3]))), Some(100.0));
    }
}
