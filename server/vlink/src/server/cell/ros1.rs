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

use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, watch};
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_ros1::{GoalState, KinovaLink, LinkConfig, LinkState, TrajectoryGoal};

use super::monitor::{Tolerance, Watch};
use crate::server::joint::JointNo;
use crate::server::rig::{
    Arm, ArmCapabilities, CellEvent, Fault, JointState, Link, Progress, RigError,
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

enum Command {
    Execute {
        plan_id: String,
        link_epoch: u64,
        dead_joint: Option<JointNo>,
        times: Vec<f64>,
        qs: Vec<Joints>,
    },
    Stop,
    Release(std::sync::mpsc::Sender<Result<(), RigError>>),
}

/// The ROS 1 arm as the server holds it.
pub struct Ros1Arm {
    name: String,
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
        times: Vec<f64>,
        qs: Vec<Joints>,
    ) -> Result<(), RigError> {
        self.commands
            .send(Command::Execute {
                plan_id: plan_id.to_string(),
                link_epoch,
                dead_joint,
                times,
                qs,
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

/// The arm's thread and the handles to it; with `camera_namespace` (`/camera`), also that ROS
/// camera's topics.
pub fn start(
    settings: &Ros1Settings,
    camera_namespace: Option<&str>,
    stop_thread: Arc<std::sync::atomic::AtomicBool>,
) -> Result<(Ros1Arm, Option<CameraTopics>, std::thread::JoinHandle<()>), String> {
    let config = settings.link_config()?;
    let tolerance = Tolerance {
        deviation_rad: settings.max_deviation_deg.to_radians(),
        silence_secs: config.stale_after().as_secs_f64(),
        ..Tolerance::default()
    };
    let name = format!("ROS 1 {} at {}", settings.robot, settings.master_uri);
    let (cmd_tx, cmd_rx) = mpsc::unbounded_channel();
    let (state_tx, state_rx) = watch::channel(JointState {
        t_secs: 0.0,
        q_cmd_deg: [f64::NAN; N_JOINTS],
        q_measured_deg: [f64::NAN; N_JOINTS],
        moving: false,
        estopped: false,
        suspected_joint: None,
        executing: None,
    });
    let (events_tx, _) = broadcast::channel(64);
    let (link_tx, link_rx) = watch::channel(Link {
        connected: false,
        epoch: 0,
        reason: Some("connecting to the ROS master".into()),
    });
    let events = events_tx.clone();
    let camera_config =
        camera_namespace.map(|ns| vlink_ros1::CameraConfig::new(&settings.master_uri, ns));
    let (topics_tx, topics_rx) = std::sync::mpsc::channel::<Result<CameraTopics, String>>();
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
                    let _ = topics_tx.send(Err(e.to_string()));
                    return;
                }
            };
            // The camera's subscriber lives as long as this thread.
            let _camera = match camera_config {
                Some(c) => match rt.block_on(vlink_ros1::RosCamera::connect(c)) {
                    Ok(cam) => {
                        let _ = topics_tx.send(Ok((cam.frames(), cam.camera_info())));
                        Some(cam)
                    }
                    Err(e) => {
                        let _ = topics_tx.send(Err(format!("the ROS camera: {e}")));
                        return;
                    }
                },
                None => None,
            };
            drop(topics_tx);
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
    let topics = match camera_namespace {
        Some(_) => Some(
            topics_rx
                .recv_timeout(Duration::from_secs(10))
                .map_err(|_| "the ROS camera's subscriber did not start in 10 s".to_string())??,
        ),
        None => None,
    };
    Ok((
        Ros1Arm {
            name,
            commands: cmd_tx,
            state: state_rx,
            events: events_tx,
            link: link_rx,
        },
        topics,
        thread,
    ))
}

/// A plan on its way.
struct Running {
    plan_id: String,
    watch: Watch,
    goal: TrajectoryGoal,
    started: Instant,
    /// The plan's last waypoint, and the dead joint (0-based), for the end's touch-up.
    end: Joints,
    dead: Option<usize>,
    link_epoch: u64,
    touch_ups: u32,
}

/// A goal that ends farther than this from the plan's last waypoint (any healthy joint, rad) is
/// followed by a short touch-up goal to it: kinova-ros replays velocities open-loop, and lands a
/// few tenths of a degree off.
const TOUCH_UP_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
/// At most this many touch-ups per plan.
const MAX_TOUCH_UPS: u32 = 2;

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
        Ok(l) => l,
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
    let mut running: Option<Running> = None;
    let mut estopped = false;
    let mut suspected: Option<JointNo> = None;
    let mut last_sample_at: Option<Instant> = None;
    let mut was_connected = false;
    let publish = |running: &Option<Running>,
                   estopped: bool,
                   suspected: Option<JointNo>,
                   measured: Option<Joints>| {
        state_tx.send_modify(|s| {
            let now = Instant::now();
            s.t_secs = now.duration_since(t0).as_secs_f64();
            if let Some(m) = measured {
                s.q_measured_deg = m.map(f64::to_degrees);
            }
            s.estopped = estopped;
            s.suspected_joint = suspected;
            match running {
                Some(r) => {
                    let t = now.duration_since(r.started).as_secs_f64();
                    let d = r.watch.duration_secs();
                    if let Some(q) = r.watch.reference(t) {
                        s.q_cmd_deg = q.map(f64::to_degrees);
                    }
                    s.moving = true;
                    s.executing = Some(Progress {
                        plan_id: r.plan_id.clone(),
                        t_secs: t.min(d),
                        duration_secs: d,
                        fraction: (t / d.max(1e-9)).min(1.0),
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
    loop {
        if stop_thread.load(std::sync::atomic::Ordering::Acquire) {
            if running.is_some() {
                let _ = link.stop().await;
            }
            return;
        }
        tokio::select! {
            c = commands.recv() => {
                let Some(c) = c else { return };
                match c {
                    Command::Stop => {
                        // Never refused: the cancel goes on the wire first.
                        let report = link.stop().await;
                        estopped = true;
                        if let Some(r) = running.take() {
                            let _ = events.send(CellEvent::ExecutionStopped { plan_id: r.plan_id, reason: "the e-stop".into() });
                        }
                        if let Err(e) = &report.cancel {
                            tracing::error!(error = %e, "e-stop: the trajectory cancel");
                        }
                        if let Some(service) = report.service {
                            tokio::spawn(async move {
                                match service.wait().await {
                                    Ok(text) => tracing::info!(answer = %text, "e-stop: the driver's stop service"),
                                    Err(e) => tracing::error!(error = %e, "e-stop: the driver's stop service"),
                                }
                            });
                        }
                        publish(&running, estopped, suspected, None);
                    }
                    Command::Release(reply) => {
                        let r = link.start().await.map(|text| {
                            tracing::info!(answer = %text, "release: the driver's start service");
                        }).map_err(|e| RigError::Unsupported(format!("the driver's start service: {e}")));
                        if r.is_ok() {
                            estopped = false;
                            suspected = None;
                        }
                        let _ = reply.send(r);
                        publish(&running, estopped, suspected, None);
                    }
                    Command::Execute { plan_id, link_epoch, dead_joint, times, qs } => {
                        if running.is_some() {
                            let _ = events.send(CellEvent::ExecutionStopped { plan_id, reason: "another plan is running".into() });
                            continue;
                        }
                        // A final hold: kinova-ros replays velocities open-loop from a queue, so
                        // the arm is still moving at the last point's time; its server aborts a
                        // goal whose joints move at the end. Holding still for a moment ends it
                        // at rest (kinova_joint_trajectory_controller.cpp, tests/ros's fake).
                        let (mut times, mut qs) = (times, qs);
                        if let (Some(&t), Some(&q)) = (times.last(), qs.last()) {
                            times.push(t + FINAL_HOLD_SECS);
                            qs.push(q);
                        }
                        let positions: Vec<Vec<f64>> = qs.iter().map(|q| q.to_vec()).collect();
                        match link.execute(link_epoch, &times, &positions, None).await {
                            Ok(goal) => {
                                let end = qs.last().copied().unwrap_or([0.0; N_JOINTS]);
                                running = Some(Running { plan_id, watch: Watch::new(times, qs, tolerance).ignoring(dead_joint.map(JointNo::index)), goal, started: Instant::now(), end, dead: dead_joint.map(JointNo::index), link_epoch, touch_ups: 0 });
                                suspected = None;
                            }
                            Err(e) => {
                                let _ = events.send(CellEvent::ExecutionStopped { plan_id, reason: format!("the driver did not take it: {e}") });
                            }
                        }
                        publish(&running, estopped, suspected, None);
                    }
                }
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
                    if let Some(r) = running.take() {
                        let _ = link.stop().await;
                        estopped = true;
                        let _ = events.send(CellEvent::ExecutionStopped { plan_id: r.plan_id, reason: format!("the arm's driver was lost: {}", reason.clone().unwrap_or_default()) });
                    }
                    let _ = events.send(CellEvent::LinkLost(reason.unwrap_or_else(|| "lost".into())));
                    publish(&running, estopped, suspected, None);
                } else if !was_connected && up && c.epoch > 1 {
                    let _ = events.send(CellEvent::LinkRestored);
                }
                was_connected = up;
            }
            changed = joints.changed() => {
                if changed.is_err() { return; }
                let sample = joints.borrow_and_update().clone();
                let Some(sample) = sample else { continue };
                if sample.positions_rad.len() != N_JOINTS { continue; }
                let measured: Joints = std::array::from_fn(|i| sample.positions_rad[i]);
                last_sample_at = Some(sample.received_at);
                if let Some(r) = &running {
                    let t = sample.received_at.saturating_duration_since(r.started).as_secs_f64();
                    if let Some(breach) = r.watch.reading(t, &measured) {
                        let joint = match &breach {
                            super::monitor::Breach::Deviation { joint, .. } => JointNo::from_index(*joint),
                            _ => None,
                        };
                        let reason = breach.to_string();
                        let _ = link.stop().await;
                        estopped = true;
                        if let Some(r) = running.take() {
                            let _ = events.send(CellEvent::ExecutionStopped { plan_id: r.plan_id, reason });
                        }
                        if let Some(j) = joint {
                            suspected = Some(j);
                            let _ = events.send(CellEvent::FaultSuspected(j));
                        }
                    }
                }
                publish(&running, estopped, suspected, Some(measured));
            }
            _ = tick.tick() => {
                let outcome = running.as_ref().and_then(|r| ending(r, last_sample_at));
                match outcome {
                    Some(End::Done) => {
                        // Where the arm is, against the plan's end: a touch-up when it is off.
                        let here = joints.borrow().as_ref().filter(|s| s.positions_rad.len() == N_JOINTS).map(|s| -> Joints { std::array::from_fn(|i| s.positions_rad[i]) });
                        let touch_up = match (&running, here) {
                            (Some(r), Some(here)) if r.touch_ups < MAX_TOUCH_UPS => {
                                let off = (0..N_JOINTS).filter(|&i| Some(i) != r.dead).map(|i| (here[i] - r.end[i]).abs()).fold(0.0f64, f64::max);
                                (off > TOUCH_UP_RAD).then_some((here, off))
                            }
                            _ => None,
                        };
                        match (touch_up, running.take()) {
                            (Some((here, off)), Some(mut r)) => {
                                // Straight to the end in 1 s (at most 2 deg: the watch's own bound), then a hold.
                                let mut target = r.end;
                                if let Some(d) = r.dead { target[d] = here[d]; }
                                let times = vec![0.0, 1.0, 1.0 + FINAL_HOLD_SECS];
                                let qs = vec![here, target, target];
                                let positions: Vec<Vec<f64>> = qs.iter().map(|q| q.to_vec()).collect();
                                tracing::info!(plan = %r.plan_id, off_deg = off.to_degrees(), "the arm ended off the plan's end: a touch-up");
                                match link.execute(r.link_epoch, &times, &positions, None).await {
                                    Ok(goal) => {
                                        r.goal = goal;
                                        r.watch = Watch::new(times, qs, tolerance).ignoring(r.dead);
                                        r.started = Instant::now();
                                        r.touch_ups += 1;
                                        running = Some(r);
                                    }
                                    Err(e) => {
                                        let _ = events.send(CellEvent::ExecutionStopped { plan_id: r.plan_id, reason: format!("the driver did not take the end's touch-up: {e}") });
                                    }
                                }
                            }
                            (_, Some(r)) => {
                                let _ = events.send(CellEvent::ExecutionDone(r.plan_id));
                            }
                            (_, None) => {}
                        }
                    }
                    Some(End::Stopped { reason, stop }) => {
                        if stop {
                            let _ = link.stop().await;
                            estopped = true;
                        }
                        if let Some(r) = running.take() {
                            let _ = events.send(CellEvent::ExecutionStopped { plan_id: r.plan_id, reason });
                        }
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

/// Whether plan `r` has ended: joint states too long silent, or its goal terminal or lost.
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
    let state = r.goal.state();
    let name = state.name();
    match state {
        GoalState::Succeeded { .. } => Some(End::Done),
        GoalState::Aborted { text, result }
        | GoalState::Rejected { text, result }
        | GoalState::Preempted { text, result }
        | GoalState::Recalled { text, result } => {
            let said = result
                .map(|x| x.error_string)
                .filter(|s| !s.is_empty())
                .or(Some(text).filter(|s| !s.is_empty()));
            Some(End::Stopped {
                reason: match said {
                    Some(s) => format!("the driver {name} the goal: {s}"),
                    None => format!("the driver {name} the goal (it gave no reason)"),
                },
                stop: false,
            })
        }
        GoalState::Lost { reason } => Some(End::Stopped {
            reason: format!("the goal was lost ({reason}): the arm was stopped"),
            stop: true,
        }),
        _ => None,
    }
}
