//! `KinovaLink`: a Jaco2 (or any FollowJointTrajectory arm) through its ROS 1 driver.

use crate::actionlib::{ActionClient, ActionSettings};
use crate::actions::{
    FingerPositions, FollowJointTrajectory, SetFingersPosition, TrajectoryFeedback,
    TrajectoryResult,
};
use crate::error::LinkError;
use crate::goal::{BoxFuture, GoalHandle};
use crate::joint_state::{pick, JointSample};
use crate::msgs::{control_msgs, kinova_msgs, sensor_msgs};
use crate::session::{Connection, Session, SessionSettings, Wired, Wiring};
use crate::stamp::ros_duration;
use crate::trajectory::{self, VelocityConvention};
use roslibrust::ros1::{NodeHandle, ServiceClient};
use roslibrust::{RosMessageType, RosServiceType};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;

/// A trajectory goal: its state carries [`TrajectoryResult`] (error code and string) when
/// terminal, [`TrajectoryFeedback`] while active.
pub type TrajectoryGoal = GoalHandle<TrajectoryResult, TrajectoryFeedback>;
/// A finger goal (kinova_msgs/SetFingersPosition).
pub type FingerGoal = GoalHandle<FingerPositions, FingerPositions>;

/// How to reach the arm. [`LinkConfig::jaco2`] and [`LinkConfig::kinova`] fill in kinova-ros's
/// names; every name can be changed, so another FollowJointTrajectory arm is a matter of
/// configuration ([`LinkConfig::follow_joint_trajectory_arm`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    /// e.g. `http://127.0.0.1:11311`.
    pub master_uri: String,
    /// This process's node name (`vlink` -> `/vlink`).
    pub node_name: String,
    /// `/<robot>_driver/out/joint_state` (kinova_arm.cpp:197).
    pub joint_state_topic: String,
    /// The arm joints, in the order the trajectory action expects and the samples report.
    pub arm_joints: Vec<String>,
    /// Finger joints read from the joint state, if any (`<robot>_joint_finger_1..3`).
    pub finger_joints: Vec<String>,
    /// `/<robot>/follow_joint_trajectory` (joint_trajectory_action_server.cpp:19).
    pub trajectory_action: String,
    /// `/<robot>_driver/fingers_action/finger_positions` (kinova_fingers_action.cpp:55-56).
    pub finger_action: Option<String>,
    /// `/<robot>_driver/in/stop` (kinova_arm.cpp:166).
    pub stop_service: Option<String>,
    /// `/<robot>_driver/in/start` (kinova_arm.cpp:167).
    pub start_service: Option<String>,
    /// How the driver reads a point's velocities (Kinova: segment velocities).
    pub velocity_convention: VelocityConvention,
    /// The driver's joint state period: kinova-ros's `status_interval_seconds`, 0.1 s by
    /// default (kinova_arm.cpp:224).
    pub joint_state_period: Duration,
    /// Disconnected when no joint state arrived for this many periods.
    pub stale_after_periods: u32,
    /// The goal's `goal_time_tolerance`, seconds (Kinova's server reads its own parameter).
    pub goal_time_tolerance_s: f64,
    /// How often the master is asked whether it still knows this node.
    pub master_check_interval: Duration,
    /// Limit on each call to the master, a service or the node set-up.
    pub call_timeout: Duration,
    /// Pause between attempts to register with an unreachable master.
    pub retry_interval: Duration,
    /// The action clients' timing.
    pub action: ActionSettings,
}

impl LinkConfig {
    /// Kinova's Jaco2 6-DOF, 3 fingers (j2n6s300) through kinova-ros.
    pub fn jaco2(master_uri: &str) -> Self {
        Self::kinova(master_uri, "j2n6s300")
    }

    /// A Kinova arm through kinova-ros, named `robot` (kinova-ros's `kinova_robotName`, by
    /// default the robot type such as `j2n6s300`). A type code gives the joint and finger counts
    /// (`j2n6s300`: 6 joints, 3 fingers, kinova_arm.cpp:99-101); any other name means 6 and 3.
    pub fn kinova(master_uri: &str, robot: &str) -> Self {
        let b = robot.as_bytes();
        let digit = |i: usize, default: usize| {
            b.get(i)
                .filter(|c| c.is_ascii_digit())
                .map_or(default, |c| (c - b'0') as usize)
        };
        let is_type = b.len() >= 6 && matches!(b[0], b'j' | b'm');
        let (joints, fingers) = if is_type {
            (digit(3, 6), digit(5, 3))
        } else {
            (6, 3)
        };
        let driver = format!("/{robot}_driver");
        Self {
            master_uri: master_uri.to_owned(),
            node_name: "vlink".to_owned(),
            joint_state_topic: format!("{driver}/out/joint_state"),
            arm_joints: (1..=joints).map(|i| format!("{robot}_joint_{i}")).collect(),
            finger_joints: (1..=fingers)
                .map(|i| format!("{robot}_joint_finger_{i}"))
                .collect(),
            trajectory_action: format!("/{robot}/follow_joint_trajectory"),
            finger_action: (fingers > 0)
                .then(|| format!("{driver}/fingers_action/finger_positions")),
            stop_service: Some(format!("{driver}/in/stop")),
            start_service: Some(format!("{driver}/in/start")),
            velocity_convention: VelocityConvention::SegmentVelocity,
            joint_state_period: Duration::from_millis(100),
            stale_after_periods: 3,
            goal_time_tolerance_s: 0.0,
            master_check_interval: Duration::from_millis(250),
            call_timeout: Duration::from_secs(2),
            retry_interval: Duration::from_millis(500),
            action: ActionSettings::default(),
        }
    }

    /// Any arm with a sensor_msgs/JointState topic and a FollowJointTrajectory action (a UR's
    /// `/joint_states` and `/scaled_pos_joint_traj_controller/follow_joint_trajectory`, say):
    /// no fingers, no stop or start service, ros_control's waypoint velocities.
    pub fn follow_joint_trajectory_arm(
        master_uri: &str,
        joint_state_topic: &str,
        trajectory_action: &str,
        arm_joints: &[&str],
    ) -> Self {
        Self {
            joint_state_topic: joint_state_topic.to_owned(),
            arm_joints: arm_joints.iter().map(|s| s.to_string()).collect(),
            finger_joints: Vec::new(),
            trajectory_action: trajectory_action.to_owned(),
            finger_action: None,
            stop_service: None,
            start_service: None,
            velocity_convention: VelocityConvention::Waypoint,
            ..Self::jaco2(master_uri)
        }
    }

    /// When joint states are too old: `stale_after_periods` periods.
    pub fn stale_after(&self) -> Duration {
        self.joint_state_period * self.stale_after_periods
    }

    fn validate(&self) -> Result<(), LinkError> {
        let bad = |m: String| Err(LinkError::Config(m));
        if !(self.master_uri.starts_with("http://") || self.master_uri.starts_with("https://")) {
            return bad(format!(
                "master_uri {:?} is not an http:// URI (e.g. http://127.0.0.1:11311)",
                self.master_uri
            ));
        }
        if self.arm_joints.is_empty() {
            return bad("arm_joints is empty".into());
        }
        for (what, name) in [
            ("node_name", Some(&self.node_name)),
            ("joint_state_topic", Some(&self.joint_state_topic)),
            ("trajectory_action", Some(&self.trajectory_action)),
            ("finger_action", self.finger_action.as_ref()),
            ("stop_service", self.stop_service.as_ref()),
            ("start_service", self.start_service.as_ref()),
        ] {
            let Some(name) = name else { continue };
            let ok = !name.is_empty()
                && name.trim_start_matches('/').split('/').all(|part| {
                    part.chars().next().is_some_and(|c| c.is_ascii_alphabetic())
                        && part.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                });
            if !ok {
                return bad(format!("{what} {name:?} is not a valid ROS name"));
            }
        }
        for (what, name) in [
            ("joint_state_topic", &self.joint_state_topic),
            ("trajectory_action", &self.trajectory_action),
        ] {
            if !name.starts_with('/') {
                return bad(format!(
                    "{what} {name:?} must be a global name (start with '/')"
                ));
            }
        }
        if self.joint_state_period.is_zero() || self.stale_after_periods == 0 {
            return bad("joint_state_period and stale_after_periods must be positive".into());
        }
        if !self.goal_time_tolerance_s.is_finite() || self.goal_time_tolerance_s < 0.0 {
            return bad(format!(
                "goal_time_tolerance_s {} must be finite and non-negative",
                self.goal_time_tolerance_s
            ));
        }
        Ok(())
    }
}

/// What `stop()` did. The cancel has been handed to every connection's writer when `stop()`
/// returns; the stop service's answer comes later through `service`.
pub struct StopReport {
    pub called_at: Instant,
    /// When the cancel-all was handed to the trajectory action's `cancel` connections.
    pub cancel_queued_at: Instant,
    /// The trajectory action's cancel-all (every goal on the server, any client's).
    pub cancel: Result<(), LinkError>,
    /// The finger action's cancel-all, when there is one.
    pub finger_cancel: Option<Result<(), LinkError>>,
    /// The stop service's outcome, when one is configured.
    pub service: Option<ServiceOutcome>,
}

/// The answer of a service call made in the background.
pub struct ServiceOutcome {
    service: String,
    rx: oneshot::Receiver<Result<String, LinkError>>,
}

impl ServiceOutcome {
    /// The service's response text (kinova-ros: "Arm stopped"), or why it failed.
    pub async fn wait(self) -> Result<String, LinkError> {
        self.rx.await.unwrap_or_else(|_| {
            Err(LinkError::Closed(format!(
                "the call to {} was dropped before it finished",
                self.service
            )))
        })
    }
}

/// What the joint-state wiring and the action clients share with the session.
struct Shared {
    config: LinkConfig,
    trajectory: ActionClient<FollowJointTrajectory>,
    fingers: Option<ActionClient<SetFingersPosition>>,
    joints_tx: watch::Sender<Option<JointSample>>,
    last_sample_at: Mutex<Option<Instant>>,
    last_problem: Mutex<Option<String>>,
    samples: AtomicU64,
    epoch: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    fn on_joint_state(&self, msg: sensor_msgs::JointState) {
        let received_at = Instant::now();
        let c = &self.config;
        let seq = self.samples.load(Ordering::Relaxed) + 1;
        match pick(
            &msg,
            &c.arm_joints,
            &c.finger_joints,
            seq,
            self.epoch.load(Ordering::Relaxed),
            received_at,
        ) {
            Ok(sample) => {
                self.samples.store(seq, Ordering::Relaxed);
                *lock(&self.last_sample_at) = Some(received_at);
                *lock(&self.last_problem) = None;
                self.joints_tx.send_replace(Some(sample));
            }
            Err(problem) => {
                let mut last = lock(&self.last_problem);
                if last.is_none() {
                    tracing::warn!(topic = %c.joint_state_topic, "{problem}");
                }
                *last = Some(problem.to_string());
            }
        }
    }
}

/// Shared inside an Arc built with `new_cyclic`, so that the wiring's tasks can hold a weak
/// reference to it (the link's end ends them).
struct SharedCell {
    weak: Weak<SharedCell>,
    shared: Shared,
}

impl std::ops::Deref for SharedCell {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.shared
    }
}

impl Wiring for SharedCell {
    fn wire<'a>(&'a self, node: &'a NodeHandle) -> BoxFuture<'a, Result<Wired, String>> {
        Box::pin(async move {
            let topic = self.config.joint_state_topic.clone();
            let mut sub = node
                .subscribe::<sensor_msgs::JointState>(&topic, 10)
                .await
                .map_err(|e| format!("subscribing to {topic}: {e}"))?;
            let mut wired = Wired {
                subscribed: vec![(
                    topic.clone(),
                    sensor_msgs::JointState::DESCRIPTION
                        .ros_type_name
                        .to_owned(),
                )],
                ..Wired::default()
            };
            let me = self.weak.clone();
            wired.tasks.push(tokio::spawn(async move {
                while let Some(m) = sub.next().await {
                    let Some(shared) = me.upgrade() else { return };
                    match m {
                        Ok(m) => shared.on_joint_state(m),
                        Err(e) => tracing::debug!(topic = %topic, "{e}"),
                    }
                }
            }));
            wired.add(action_wired(&self.trajectory, node).await?);
            if let Some(f) = &self.fingers {
                wired.add(action_wired(f, node).await?);
            }
            Ok(wired)
        })
    }

    fn health(&self, now: Instant) -> Result<(), String> {
        let c = &self.config;
        let problem = lock(&self.last_problem)
            .as_ref()
            .map(|p| format!("; the last message was refused: {p}"))
            .unwrap_or_default();
        match *lock(&self.last_sample_at) {
            None => Err(format!(
                "no joint state on {} yet{problem}",
                c.joint_state_topic
            )),
            Some(t) if now.duration_since(t) > c.stale_after() => Err(format!(
                "no joint state on {} for more than {:.2} s ({} periods of {:.2} s){problem}",
                c.joint_state_topic,
                c.stale_after().as_secs_f64(),
                c.stale_after_periods,
                c.joint_state_period.as_secs_f64()
            )),
            Some(_) => Ok(()),
        }
    }

    fn connected(&self, epoch: u64) {
        self.epoch.store(epoch, Ordering::Relaxed);
    }
}

async fn action_wired<A: crate::actionlib::ActionSpec>(
    client: &ActionClient<A>,
    node: &NodeHandle,
) -> Result<Wired, String> {
    let ns = client.action();
    let tasks = client.wire(node).await?;
    let ty = |t: &str| t.to_owned();
    Ok(Wired {
        tasks,
        published: vec![
            (
                format!("{ns}/goal"),
                ty(A::ActionGoal::DESCRIPTION.ros_type_name),
            ),
            (format!("{ns}/cancel"), ty("actionlib_msgs/GoalID")),
        ],
        subscribed: vec![
            (format!("{ns}/status"), ty("actionlib_msgs/GoalStatusArray")),
            (
                format!("{ns}/result"),
                ty(A::ActionResult::DESCRIPTION.ros_type_name),
            ),
            (
                format!("{ns}/feedback"),
                ty(A::ActionFeedback::DESCRIPTION.ros_type_name),
            ),
        ],
    })
}

struct LinkInner {
    shared: Arc<SharedCell>,
    session: Session,
    stopped: AtomicBool,
    /// Counts the calls to `stop()`: a `start()` releases the latch only when no stop came
    /// while its service call was under way.
    stops: AtomicU64,
    active_goal: Mutex<Option<String>>,
    stop_client: tokio::sync::Mutex<Option<ServiceClient<kinova_msgs::Stop>>>,
    start_client: tokio::sync::Mutex<Option<ServiceClient<kinova_msgs::Start>>>,
}

/// A connection to an arm's ROS 1 driver. See the crate's README for the interfaces.
pub struct KinovaLink {
    inner: Arc<LinkInner>,
    warmer: JoinHandle<()>,
}

impl Drop for KinovaLink {
    fn drop(&mut self) {
        self.warmer.abort();
    }
}

impl KinovaLink {
    /// Starts the link: registers the node with the master (and keeps doing so after any loss).
    /// It returns at once; [`Self::connection`] tells when it is connected. Fails only on an
    /// invalid configuration. Needs a tokio runtime.
    pub async fn connect(config: LinkConfig) -> Result<Self, LinkError> {
        config.validate()?;
        let node_name = format!("/{}", config.node_name.trim_start_matches('/'));
        let settings = SessionSettings {
            master_uri: config.master_uri.clone(),
            node_name: node_name.clone(),
            master_check_interval: config.master_check_interval,
            call_timeout: config.call_timeout,
            retry_interval: config.retry_interval,
        };
        let trajectory =
            ActionClient::new(&config.trajectory_action, &node_name, config.action.clone());
        let fingers = config
            .finger_action
            .as_ref()
            .map(|a| ActionClient::new(a, &node_name, config.action.clone()));
        let (joints_tx, _) = watch::channel(None);
        let shared = Arc::new_cyclic(|weak| SharedCell {
            weak: weak.clone(),
            shared: Shared {
                config,
                trajectory,
                fingers,
                joints_tx,
                last_sample_at: Mutex::new(None),
                last_problem: Mutex::new(None),
                samples: AtomicU64::new(0),
                epoch: AtomicU64::new(0),
            },
        });
        let session = Session::start(settings, shared.clone());
        let inner = Arc::new(LinkInner {
            shared,
            session,
            stopped: AtomicBool::new(false),
            stops: AtomicU64::new(0),
            active_goal: Mutex::new(None),
            stop_client: tokio::sync::Mutex::new(None),
            start_client: tokio::sync::Mutex::new(None),
        });
        let warmer = tokio::spawn(warm_stop_client(Arc::downgrade(&inner)));
        Ok(Self { inner, warmer })
    }

    pub fn config(&self) -> &LinkConfig {
        &self.inner.shared.config
    }

    /// The connection's state and epoch.
    pub fn connection(&self) -> watch::Receiver<Connection> {
        self.inner.session.status()
    }

    /// Waits until connected, at most `timeout`; gives the connection (with its epoch).
    pub async fn wait_connected(&self, timeout: Duration) -> Result<Connection, LinkError> {
        let mut rx = self.connection();
        let waited = tokio::time::timeout(timeout, async {
            rx.wait_for(Connection::is_connected)
                .await
                .map(|c| c.clone())
        })
        .await;
        match waited {
            Ok(Ok(c)) => Ok(c),
            Ok(Err(_)) => Err(LinkError::Closed("the link's supervisor ended".into())),
            Err(_) => Err(LinkError::Timeout {
                what: format!(
                    "the ROS link to connect (it is {:?})",
                    self.connection().borrow().state
                ),
                after: timeout,
            }),
        }
    }

    /// The latest accepted joint state (`None` before the first).
    pub fn joint_states(&self) -> watch::Receiver<Option<JointSample>> {
        self.inner.shared.joints_tx.subscribe()
    }

    fn check_epoch(&self, approved: u64) -> Result<(), LinkError> {
        let c = self.connection().borrow().clone();
        if let crate::session::LinkState::Disconnected { reason } = &c.state {
            return Err(LinkError::NotConnected(reason.clone()));
        }
        if !c.is_connected() {
            return Err(LinkError::NotConnected("still connecting".into()));
        }
        if c.epoch != approved {
            return Err(LinkError::StaleEpoch {
                approved,
                current: c.epoch,
            });
        }
        if self.inner.stopped.load(Ordering::SeqCst) {
            return Err(LinkError::Stopped);
        }
        Ok(())
    }

    /// Executes a joint trajectory: `times_s[i]` is point `i`'s time from the start,
    /// `positions_rad[i]` its arm joints in `config().arm_joints` order, `velocities_rad_s` the
    /// same (computed by the configured [`VelocityConvention`] when `None`).
    ///
    /// `epoch` is the connection epoch in which the motion was approved: refused if the link has
    /// reconnected since (or is disconnected, or stopped).
    pub async fn execute(
        &self,
        epoch: u64,
        times_s: &[f64],
        positions_rad: &[Vec<f64>],
        velocities_rad_s: Option<&[Vec<f64>]>,
    ) -> Result<TrajectoryGoal, LinkError> {
        self.check_epoch(epoch)?;
        let c = &self.inner.shared.config;
        trajectory::check(c.arm_joints.len(), times_s, positions_rad, velocities_rad_s)?;
        let velocities = match velocities_rad_s {
            Some(v) => v.to_vec(),
            None => {
                let start = self
                    .inner
                    .shared
                    .joints_tx
                    .borrow()
                    .as_ref()
                    .map(|s| s.positions_rad.clone());
                trajectory::velocities_rad_s(
                    c.velocity_convention,
                    times_s,
                    positions_rad,
                    start.as_deref(),
                )?
            }
        };
        let goal = control_msgs::FollowJointTrajectoryGoal {
            trajectory: trajectory::message(&c.arm_joints, times_s, positions_rad, &velocities),
            path_tolerance: Vec::new(),
            goal_tolerance: Vec::new(),
            goal_time_tolerance: ros_duration(c.goal_time_tolerance_s),
        };
        // A stop during the wait for the server is refused by the action client itself.
        let handle = self.inner.shared.trajectory.send_goal(goal).await?;
        *lock(&self.inner.active_goal) = Some(handle.id().to_owned());
        Ok(handle)
    }

    /// Cancels the last trajectory goal this link sent, if it is not finished; gives its id.
    pub async fn cancel(&self) -> Result<Option<String>, LinkError> {
        let id = lock(&self.inner.active_goal).clone();
        let t = &self.inner.shared.trajectory;
        match id {
            Some(id) if t.open_goals().contains(&id) => {
                t.cancel(&id).await?;
                Ok(Some(id))
            }
            _ => Ok(None),
        }
    }

    /// Stops the arm; never refused. Cancels every goal on the trajectory (and finger) action
    /// server and calls the stop service (kinova-ros: halts the arm and refuses motion until
    /// `in/start`) in the background; returns once the cancel is handed to the connections.
    /// Until [`Self::start`] succeeds, `execute` and `grip` are refused.
    pub async fn stop(&self) -> StopReport {
        let called_at = Instant::now();
        self.inner.stopped.store(true, Ordering::SeqCst);
        self.inner.stops.fetch_add(1, Ordering::SeqCst);
        let service = self.inner.shared.config.stop_service.clone().map(|name| {
            let (tx, rx) = oneshot::channel();
            let inner = self.inner.clone();
            let service = name.clone();
            tokio::spawn(async move {
                let r = call(
                    &inner,
                    &inner.stop_client,
                    &service,
                    kinova_msgs::StopRequest {},
                )
                .await
                .map(|r| r.stop_result);
                let _ = tx.send(r);
            });
            ServiceOutcome { service: name, rx }
        });
        let cancel = self.inner.shared.trajectory.cancel_all().await;
        let cancel_queued_at = Instant::now();
        let finger_cancel = match &self.inner.shared.fingers {
            Some(f) => Some(f.cancel_all().await),
            None => None,
        };
        StopReport {
            called_at,
            cancel_queued_at,
            cancel,
            finger_cancel,
            service,
        }
    }

    /// Calls the start service (kinova-ros: re-enables motion after a stop) and, if it answers,
    /// releases the stop latch. Without a start service it only releases the latch.
    pub async fn start(&self) -> Result<String, LinkError> {
        let stops = self.inner.stops.load(Ordering::SeqCst);
        let text = match &self.inner.shared.config.start_service {
            Some(name) => {
                call(
                    &self.inner,
                    &self.inner.start_client,
                    name,
                    kinova_msgs::StartRequest {},
                )
                .await?
                .start_result
            }
            None => "no start service configured: the local stop latch is released".to_owned(),
        };
        if self.inner.stops.load(Ordering::SeqCst) != stops {
            // A stop came while the driver was being started: which of the two it did last is
            // not known, so it is stopped again and the latch stays.
            let _ = self.stop().await;
            return Err(LinkError::Stopped);
        }
        self.inner.stopped.store(false, Ordering::SeqCst);
        self.inner.shared.trajectory.accept_goals();
        if let Some(f) = &self.inner.shared.fingers {
            f.accept_goals();
        }
        Ok(text)
    }

    /// Whether stop() was called and start() has not succeeded since.
    pub fn is_stopped(&self) -> bool {
        self.inner.stopped.load(Ordering::SeqCst)
    }

    /// Moves the three fingers to `position_units` (Kinova API units: 0 open, about 6800
    /// closed) through the finger action. `epoch` as for [`Self::execute`].
    pub async fn grip(&self, epoch: u64, position_units: f32) -> Result<FingerGoal, LinkError> {
        self.check_epoch(epoch)?;
        let Some(f) = &self.inner.shared.fingers else {
            return Err(LinkError::NotConfigured("a finger action"));
        };
        if !position_units.is_finite() || position_units < 0.0 {
            return Err(LinkError::Config(format!(
                "finger position {position_units} units must be finite and non-negative"
            )));
        }
        f.send_goal(FingerPositions {
            finger_units: [position_units; 3],
        })
        .await
    }
}

/// Calls service `name` through a cached persistent connection (so that a stop still reaches
/// the driver while the master is down), looking it up again once if the connection failed.
async fn call<T: RosServiceType>(
    inner: &LinkInner,
    cache: &tokio::sync::Mutex<Option<ServiceClient<T>>>,
    name: &str,
    request: T::Request,
) -> Result<T::Response, LinkError> {
    let timeout = inner.shared.config.call_timeout;
    let err = |detail: String| LinkError::Service {
        service: name.to_owned(),
        detail,
    };
    let mut cached = cache.lock().await;
    let mut last = String::new();
    for _ in 0..2 {
        let from_cache = cached.is_some();
        let client = match cached.take() {
            Some(c) => c,
            None => {
                let node = inner.session.node().ok_or_else(|| {
                    err("no ROS node is registered (the master is unreachable)".into())
                })?;
                match tokio::time::timeout(timeout, node.service_client::<T>(name)).await {
                    Ok(Ok(c)) => c,
                    Ok(Err(e)) => return Err(err(format!("looking it up: {e}"))),
                    Err(_) => {
                        return Err(err(format!("looking it up: no answer within {timeout:?}")))
                    }
                }
            }
        };
        match tokio::time::timeout(timeout, client.call(&request)).await {
            Ok(Ok(response)) => {
                *cached = Some(client);
                return Ok(response);
            }
            // A persistent connection to a server that restarted fails: look it up again. A
            // client just looked up that fails reached the service, which may have run: no
            // second call.
            Ok(Err(e)) if from_cache => last = e.to_string(),
            Ok(Err(e)) => return Err(err(e.to_string())),
            // It may have run: do not call again.
            Err(_) => return Err(err(format!("no answer within {timeout:?}"))),
        }
    }
    Err(err(last))
}

/// Keeps a stop-service connection to the driver of the current connection ready, so that a
/// stop reaches it while the master is down: looked up when there is none, and again in every
/// new connection epoch, since a reconnection may be a relaunched driver that the old connection
/// no longer reaches. A lookup that fails keeps the connection there is (a master that restarted
/// does not know a driver that kept running, whose old connection still works) and is tried
/// again every second.
async fn warm_stop_client(inner: Weak<LinkInner>) {
    let Some(mut status) = inner.upgrade().map(|i| i.session.status()) else {
        return;
    };
    // The epoch in which the cached connection was looked up.
    let mut looked_up_in: Option<u64> = None;
    loop {
        // At once on a change of the connection, else every second.
        if let Ok(Err(_)) = tokio::time::timeout(Duration::from_secs(1), status.changed()).await {
            return; // the session ended
        }
        let Some(inner) = inner.upgrade() else { return };
        let Some(name) = inner.shared.config.stop_service.clone() else {
            return;
        };
        let connection = status.borrow_and_update().clone();
        if !connection.is_connected() {
            continue;
        }
        if looked_up_in == Some(connection.epoch) && inner.stop_client.lock().await.is_some() {
            continue;
        }
        // Looked up without holding the cache, so that a stop() meanwhile is not kept waiting.
        let Some(node) = inner.session.node() else {
            continue;
        };
        let t = inner.shared.config.call_timeout;
        let lookup = node.service_client::<kinova_msgs::Stop>(&name);
        if let Ok(Ok(c)) = tokio::time::timeout(t, lookup).await {
            *inner.stop_client.lock().await = Some(c);
            looked_up_in = Some(connection.epoch);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinova_names_follow_kinova_ros() {
        let c = LinkConfig::jaco2("http://127.0.0.1:11311");
        assert_eq!(c.joint_state_topic, "/j2n6s300_driver/out/joint_state");
        assert_eq!(c.trajectory_action, "/j2n6s300/follow_joint_trajectory");
        assert_eq!(
            c.finger_action.as_deref(),
            Some("/j2n6s300_driver/fingers_action/finger_positions")
        );
        assert_eq!(c.stop_service.as_deref(), Some("/j2n6s300_driver/in/stop"));
        assert_eq!(
            c.start_service.as_deref(),
            Some("/j2n6s300_driver/in/start")
        );
        assert_eq!(c.arm_joints.len(), 6);
        assert_eq!(c.arm_joints[5], "j2n6s300_joint_6");
        assert_eq!(c.finger_joints[2], "j2n6s300_joint_finger_3");
        assert_eq!(c.stale_after(), Duration::from_millis(300));
        assert_eq!(c.velocity_convention, VelocityConvention::SegmentVelocity);
        assert!(c.validate().is_ok());

        let c = LinkConfig::kinova("http://h:11311", "j2s7s300");
        assert_eq!(c.arm_joints.len(), 7);
        let c = LinkConfig::kinova("http://h:11311", "m1n4s200");
        assert_eq!((c.arm_joints.len(), c.finger_joints.len()), (4, 2));
        let c = LinkConfig::kinova("http://h:11311", "left_arm");
        assert_eq!((c.arm_joints.len(), c.finger_joints.len()), (6, 3));
        assert_eq!(c.arm_joints[0], "left_arm_joint_1");
    }

    #[test]
    fn a_generic_arm_has_no_kinova_extras() {
        let c = LinkConfig::follow_joint_trajectory_arm(
            "http://127.0.0.1:11311",
            "/joint_states",
            "/scaled_pos_joint_traj_controller/follow_joint_trajectory",
            &["shoulder_pan_joint", "shoulder_lift_joint"],
        );
        assert_eq!(c.finger_action, None);
        assert_eq!(c.stop_service, None);
        assert!(c.finger_joints.is_empty());
        assert_eq!(c.velocity_convention, VelocityConvention::Waypoint);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn invalid_configurations_are_named() {
        let mut c = LinkConfig::jaco2("http://127.0.0.1:11311");
        c.stop_service = Some("/j2n6s300_driver/in/st op".into());
        assert_eq!(
            c.validate().unwrap_err().to_string(),
            "invalid configuration: stop_service \"/j2n6s300_driver/in/st op\" is not a valid ROS name"
        );
        let mut c = LinkConfig::jaco2("http://127.0.0.1:11311");
        c.arm_joints.clear();
        assert!(c.validate().is_err());
        let mut c = LinkConfig::jaco2("http://127.0.0.1:11311");
        c.goal_time_tolerance_s = f64::NAN;
        assert!(c.validate().is_err());
        let mut c = LinkConfig::jaco2("http://127.0.0.1:11311");
        c.stale_after_periods = 0;
        assert!(c.validate().is_err());
    }
}
