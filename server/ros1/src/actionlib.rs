//! An actionlib client over ROS 1 topics (`<action>/goal`, `cancel`, `status`, `feedback`,
//! `result`), generic over the action, written on roslibrust's plain publishers and subscribers
//! (roslibrust has no actionlib).
//!
//! The actionlib details it handles:
//! * A goal published before the server's goal subscriber has connected to us is silently lost
//!   (TCPROS does not queue for a subscriber that is not there yet), and roslibrust cannot say
//!   which subscribers are connected to a publisher. So a goal is sent only once the server's
//!   status has been heard on this connection, and then resent every `resend_interval` until the
//!   server's status array lists it. Resending is safe: actionlib servers ignore a goal whose id
//!   is already in their status list (actionlib's action_server.py `internal_goal_callback`,
//!   action_server_imp.h `goalCallback`). After `ack_deadline` (shorter than actionlib's 5 s
//!   `status_list_timeout`) the goal is Lost and a cancel for its id is sent, in case it arrives
//!   late.
//! * The status array carries every goal of every client: goals are matched by id, and a goal
//!   once listed that vanishes before it is terminal is Lost (the server restarted).
//! * Result and status come on different connections in either order: a terminal status waits
//!   `result_grace` for the result (with its error code and text) before the state is final
//!   without it.
//! * Cancels use a zero stamp: a stamped cancel would also cancel, on the server, every later goal
//!   stamped before it (actionlib's `last_cancel`), which clock skew between machines makes a trap.

use crate::error::LinkError;
use crate::goal::{BoxFuture, CancelGoal, GoalHandle, GoalState, StatusCode};
use crate::msgs::{actionlib_msgs, std_msgs};
use crate::stamp::ros_time;
use roslibrust::ros1::{NodeHandle, Publisher};
use roslibrust::RosMessageType;
use std::collections::HashMap;
use std::fmt::Debug;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::{watch, Notify};
use tokio::task::JoinHandle;

/// One action's types, and how its messages are put together and taken apart.
pub trait ActionSpec: Send + Sync + 'static {
    type ActionGoal: RosMessageType;
    type ActionResult: RosMessageType;
    type ActionFeedback: RosMessageType;
    /// What the caller gives (the `Goal` message or a plain value that becomes it).
    type Goal: Send + 'static;
    /// What the caller gets back (plain).
    type Result: Clone + Debug + Send + Sync + 'static;
    type Feedback: Clone + Debug + Send + Sync + 'static;

    fn goal_message(
        header: std_msgs::Header,
        goal_id: actionlib_msgs::GoalID,
        goal: Self::Goal,
    ) -> Self::ActionGoal;
    fn result_parts(msg: Self::ActionResult) -> (actionlib_msgs::GoalStatus, Self::Result);
    fn feedback_parts(msg: Self::ActionFeedback) -> (actionlib_msgs::GoalStatus, Self::Feedback);
}

/// The client's timing.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionSettings {
    /// How long `send_goal` waits for the server's status before refusing.
    pub server_wait: Duration,
    /// Status older than this means the server is gone (actionlib publishes it at 5 Hz).
    pub status_silence: Duration,
    /// Resend a goal the server's status does not list yet after this long.
    pub resend_interval: Duration,
    /// Give a goal up as Lost when the server has not listed it after this long.
    pub ack_deadline: Duration,
    /// After subscribing, how long to wait before the first goal even once the status is heard:
    /// the result and feedback connections are made in parallel with the status one, and a
    /// result sent before ours is up is lost (the state then ends without it, on the status).
    pub settle: Duration,
    /// How long a terminal status waits for its result message.
    pub result_grace: Duration,
}

impl Default for ActionSettings {
    fn default() -> Self {
        Self {
            server_wait: Duration::from_secs(2),
            status_silence: Duration::from_secs(2),
            resend_interval: Duration::from_millis(250),
            ack_deadline: Duration::from_secs(3),
            settle: Duration::from_millis(300),
            result_grace: Duration::from_millis(500),
        }
    }
}

type State<A> = GoalState<<A as ActionSpec>::Result, <A as ActionSpec>::Feedback>;

struct Tracker<A: ActionSpec> {
    tx: watch::Sender<State<A>>,
    message: Arc<A::ActionGoal>,
    sent_at: Instant,
    last_sent_at: Instant,
    sends: u32,
    seen: bool,
    terminal_status: Option<(Instant, StatusCode, String)>,
    /// A cancel was sent for it (its own, or a cancel-all): it is never sent again, and while
    /// the server does not report it terminal its cancel is repeated (a goal that reached the
    /// server after a cancel-all would otherwise run).
    cancelled: bool,
}

struct Pubs<A: ActionSpec> {
    goal: Arc<Publisher<A::ActionGoal>>,
    cancel: Arc<Publisher<actionlib_msgs::GoalID>>,
}

impl<A: ActionSpec> Clone for Pubs<A> {
    fn clone(&self) -> Self {
        Self {
            goal: self.goal.clone(),
            cancel: self.cancel.clone(),
        }
    }
}

struct Inner<A: ActionSpec> {
    action: String,
    caller: String,
    settings: ActionSettings,
    pubs: Mutex<Option<Pubs<A>>>,
    last_status_at: Mutex<Option<Instant>>,
    wired_at: Mutex<Option<Instant>>,
    goals: Mutex<HashMap<String, Tracker<A>>>,
    counter: AtomicU64,
    status_heard: Notify,
    /// Set by a cancel-all (a stop): no goal is sent until [`ActionClient::accept_goals`], so a
    /// goal that was waiting for the server when the stop came is never sent after it.
    refusing: std::sync::atomic::AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding one of these locks leaves plain data behind: keep going.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A client of one action server.
pub struct ActionClient<A: ActionSpec> {
    inner: Arc<Inner<A>>,
    timer: JoinHandle<()>,
}

impl<A: ActionSpec> Drop for ActionClient<A> {
    fn drop(&mut self) {
        self.timer.abort();
    }
}

impl<A: ActionSpec> ActionClient<A> {
    /// A client of the action at namespace `action` (e.g. `/j2n6s300/follow_joint_trajectory`);
    /// `caller` (the node's name) prefixes goal ids. It does nothing until [`Self::wire`].
    pub fn new(action: &str, caller: &str, settings: ActionSettings) -> Self {
        let inner = Arc::new(Inner {
            action: action.trim_end_matches('/').to_owned(),
            caller: caller.to_owned(),
            settings,
            pubs: Mutex::new(None),
            last_status_at: Mutex::new(None),
            wired_at: Mutex::new(None),
            goals: Mutex::new(HashMap::new()),
            counter: AtomicU64::new(0),
            status_heard: Notify::new(),
            refusing: std::sync::atomic::AtomicBool::new(false),
        });
        let timer = tokio::spawn(timer_loop(Arc::downgrade(&inner)));
        Self { inner, timer }
    }

    pub fn action(&self) -> &str {
        &self.inner.action
    }

    /// Advertises goal and cancel and subscribes to status, result and feedback on `node`,
    /// replacing the previous node's; returns the tasks that read the subscriptions.
    pub async fn wire(&self, node: &NodeHandle) -> Result<Vec<JoinHandle<()>>, String> {
        let ns = &self.inner.action;
        let topic = |t: &str| format!("{ns}/{t}");
        let goal = node
            .advertise::<A::ActionGoal>(&topic("goal"), 10, false)
            .await
            .map_err(|e| format!("advertising {}: {e}", topic("goal")))?;
        let cancel = node
            .advertise::<actionlib_msgs::GoalID>(&topic("cancel"), 10, false)
            .await
            .map_err(|e| format!("advertising {}: {e}", topic("cancel")))?;
        let mut status = node
            .subscribe::<actionlib_msgs::GoalStatusArray>(&topic("status"), 10)
            .await
            .map_err(|e| format!("subscribing to {}: {e}", topic("status")))?;
        let mut result = node
            .subscribe::<A::ActionResult>(&topic("result"), 10)
            .await
            .map_err(|e| format!("subscribing to {}: {e}", topic("result")))?;
        let mut feedback = node
            .subscribe::<A::ActionFeedback>(&topic("feedback"), 10)
            .await
            .map_err(|e| format!("subscribing to {}: {e}", topic("feedback")))?;
        *lock(&self.inner.pubs) = Some(Pubs {
            goal: Arc::new(goal),
            cancel: Arc::new(cancel),
        });
        // Status heard through the previous node says nothing about this one's connections.
        *lock(&self.inner.last_status_at) = None;
        *lock(&self.inner.wired_at) = Some(Instant::now());

        let i = self.inner.clone();
        let t_status = tokio::spawn(async move {
            while let Some(m) = status.next().await {
                match m {
                    Ok(m) => i.on_status(m),
                    Err(e) => tracing::warn!(action = %i.action, "status: {e}"),
                }
            }
        });
        let i = self.inner.clone();
        let t_result = tokio::spawn(async move {
            while let Some(m) = result.next().await {
                match m {
                    Ok(m) => i.on_result(m),
                    Err(e) => tracing::warn!(action = %i.action, "result: {e}"),
                }
            }
        });
        let i = self.inner.clone();
        let t_feedback = tokio::spawn(async move {
            while let Some(m) = feedback.next().await {
                match m {
                    Ok(m) => i.on_feedback(m),
                    Err(e) => tracing::debug!(action = %i.action, "feedback: {e}"),
                }
            }
        });
        Ok(vec![t_status, t_result, t_feedback])
    }

    /// When the server's status was last heard on the current connection.
    pub fn last_status_at(&self) -> Option<Instant> {
        *lock(&self.inner.last_status_at)
    }

    /// Sends a goal once the server is heard (at most `server_wait`), and tracks it.
    pub async fn send_goal(
        &self,
        goal: A::Goal,
    ) -> Result<GoalHandle<A::Result, A::Feedback>, LinkError> {
        let inner = &self.inner;
        inner.wait_server().await?;
        // Checked after the wait and before the goal is tracked or sent: a stop during the wait
        // wins.
        if inner.refusing.load(Ordering::SeqCst) {
            return Err(LinkError::Stopped);
        }
        let pubs = inner.pubs()?;
        let now = SystemTime::now();
        let stamp = ros_time(now);
        let n = inner.counter.fetch_add(1, Ordering::Relaxed) + 1;
        let id = format!(
            "{}-{}-{n}-{}.{:09}",
            inner.caller,
            std::process::id(),
            stamp.secs,
            stamp.nsecs
        );
        let header = std_msgs::Header {
            seq: 0,
            stamp: stamp.clone(),
            frame_id: String::new(),
        };
        let goal_id = actionlib_msgs::GoalID {
            stamp,
            id: id.clone(),
        };
        let message = Arc::new(A::goal_message(header, goal_id, goal));
        let (tx, rx) = watch::channel(GoalState::Sent);
        let at = Instant::now();
        lock(&inner.goals).insert(
            id.clone(),
            Tracker {
                tx,
                message: message.clone(),
                sent_at: at,
                last_sent_at: at,
                sends: 1,
                seen: false,
                terminal_status: None,
                cancelled: false,
            },
        );
        if let Err(e) = pubs.goal.publish(&message).await {
            lock(&inner.goals).remove(&id);
            return Err(LinkError::Publish {
                topic: format!("{}/goal", inner.action),
                detail: e.to_string(),
            });
        }
        Ok(GoalHandle {
            id,
            action: inner.action.clone(),
            state: rx,
            canceller: self.inner.clone(),
        })
    }

    /// Cancels goal `id` (zero stamp).
    pub async fn cancel(&self, id: &str) -> Result<(), LinkError> {
        self.inner.publish_cancel(id).await
    }

    /// Cancels every goal on the server, any client's (empty id, zero stamp), and refuses new
    /// goals until [`Self::accept_goals`].
    pub async fn cancel_all(&self) -> Result<(), LinkError> {
        self.inner.refusing.store(true, Ordering::SeqCst);
        self.inner.publish_cancel("").await
    }

    /// Takes goals again after a [`Self::cancel_all`].
    pub fn accept_goals(&self) {
        self.inner.refusing.store(false, Ordering::SeqCst);
    }

    /// The ids of the goals this client still tracks (not yet terminal), oldest first.
    pub fn open_goals(&self) -> Vec<String> {
        let goals = lock(&self.inner.goals);
        let mut v: Vec<_> = goals
            .iter()
            .map(|(id, t)| (t.sent_at, id.clone()))
            .collect();
        v.sort();
        v.into_iter().map(|(_, id)| id).collect()
    }
}

impl<A: ActionSpec> CancelGoal for Inner<A> {
    fn cancel_goal(&self, id: String) -> BoxFuture<'_, Result<(), LinkError>> {
        Box::pin(async move { self.publish_cancel(&id).await })
    }
}

impl<A: ActionSpec> Inner<A> {
    fn pubs(&self) -> Result<Pubs<A>, LinkError> {
        lock(&self.pubs).clone().ok_or_else(|| {
            LinkError::NotConnected(format!(
                "no ROS node has been set up yet for action {}",
                self.action
            ))
        })
    }

    async fn wait_server(&self) -> Result<(), LinkError> {
        let deadline = Instant::now() + self.settings.server_wait;
        loop {
            let heard = self.status_heard.notified();
            let last = *lock(&self.last_status_at);
            let settled = lock(&self.wired_at).is_some_and(|t| t.elapsed() >= self.settings.settle);
            if let Some(t) = last {
                if t.elapsed() < self.settings.status_silence && settled {
                    return Ok(());
                }
            }
            let now = Instant::now();
            if now >= deadline {
                let detail = match last {
                    None => format!(
                        "no message on {}/status within {:?}",
                        self.action, self.settings.server_wait
                    ),
                    Some(t) => format!(
                        "its last message on {}/status is {:.1} s old",
                        self.action,
                        t.elapsed().as_secs_f64()
                    ),
                };
                return Err(LinkError::ActionServerUnavailable {
                    action: self.action.clone(),
                    detail,
                });
            }
            let nap = if last.is_some() {
                Duration::from_millis(10)
            } else {
                deadline - now
            };
            let _ = tokio::time::timeout(nap.min(deadline - now), heard).await;
        }
    }

    async fn publish_cancel(&self, id: &str) -> Result<(), LinkError> {
        {
            let mut goals = lock(&self.goals);
            for (gid, t) in goals.iter_mut() {
                if id.is_empty() || gid == id {
                    t.cancelled = true;
                }
            }
        }
        let pubs = self.pubs()?;
        let msg = actionlib_msgs::GoalID {
            stamp: Default::default(),
            id: id.to_owned(),
        };
        pubs.cancel
            .publish(&msg)
            .await
            .map_err(|e| LinkError::Publish {
                topic: format!("{}/cancel", self.action),
                detail: e.to_string(),
            })
    }

    fn on_status(&self, msg: actionlib_msgs::GoalStatusArray) {
        let now = Instant::now();
        *lock(&self.last_status_at) = Some(now);
        self.status_heard.notify_waiters();
        let mut goals = lock(&self.goals);
        let mut finished = Vec::new();
        for (id, t) in goals.iter_mut() {
            match msg.status_list.iter().find(|s| s.goal_id.id == *id) {
                Some(s) => {
                    t.seen = true;
                    match StatusCode::from_u8(s.status) {
                        Some(c) if c.is_terminal() => {
                            if t.terminal_status.is_none() {
                                t.terminal_status = Some((now, c, s.text.clone()));
                            }
                        }
                        Some(StatusCode::Lost) => {
                            t.tx.send_replace(GoalState::Lost {
                                reason: format!(
                                    "{} reports goal {id} LOST: {}",
                                    self.action, s.text
                                ),
                            });
                            finished.push(id.clone());
                        }
                        Some(c) => {
                            t.tx.send_if_modified(|state| match state.advanced_by(c) {
                                Some(next) => {
                                    *state = next;
                                    true
                                }
                                None => false,
                            });
                        }
                        None => tracing::warn!(
                            action = %self.action,
                            "unknown status code {} for goal {id}",
                            s.status
                        ),
                    }
                }
                None => {
                    if t.seen && t.terminal_status.is_none() {
                        t.tx.send_replace(GoalState::Lost {
                            reason: format!(
                                "goal {id} vanished from {}/status before it finished (the server \
                                 restarted?)",
                                self.action
                            ),
                        });
                        finished.push(id.clone());
                    }
                }
            }
        }
        for id in finished {
            goals.remove(&id);
        }
    }

    fn on_result(&self, msg: A::ActionResult) {
        let (status, result) = A::result_parts(msg);
        let Some(t) = lock(&self.goals).remove(&status.goal_id.id) else {
            return; // another client's goal, or one already finished
        };
        let state = StatusCode::from_u8(status.status)
            .and_then(|c| GoalState::terminal(c, Some(result), status.text.clone()))
            .unwrap_or_else(|| GoalState::Lost {
                reason: format!(
                    "{}/result for goal {} carries the non-terminal status {}",
                    self.action, status.goal_id.id, status.status
                ),
            });
        t.tx.send_replace(state);
    }

    fn on_feedback(&self, msg: A::ActionFeedback) {
        let (status, feedback) = A::feedback_parts(msg);
        let mut goals = lock(&self.goals);
        let Some(t) = goals.get_mut(&status.goal_id.id) else {
            return;
        };
        // Only a status listing makes a goal `seen`: feedback comes on another connection, and
        // a status array sent before the listing may still arrive after it.
        t.tx.send_if_modified(|state| match state {
            GoalState::Sent | GoalState::Pending | GoalState::Active { .. } => {
                *state = GoalState::Active {
                    feedback: Some(feedback),
                };
                true
            }
            GoalState::CancelRequested { feedback: f } => {
                *f = Some(feedback);
                true
            }
            _ => false,
        });
    }

    /// Resends unlisted goals, gives up on goals never listed, finishes goals whose terminal
    /// status has waited long enough for its result, and loses goals whose server fell silent.
    async fn tick(&self) {
        let now = Instant::now();
        let s = &self.settings;
        // Silent: no status for `status_silence`, counted from the wiring when none came yet on
        // this connection (a rebuilt node has not heard one; that is not yet silence).
        let silent = match *lock(&self.last_status_at) {
            Some(t) => now - t > s.status_silence,
            None => lock(&self.wired_at).is_none_or(|w| now - w > s.status_silence),
        };
        let mut resend = Vec::new();
        let mut give_up = Vec::new();
        let mut recancel = Vec::new();
        {
            let mut goals = lock(&self.goals);
            let mut finished = Vec::new();
            for (id, t) in goals.iter_mut() {
                if let Some((at, code, text)) = &t.terminal_status {
                    if now - *at >= s.result_grace {
                        if let Some(state) = GoalState::terminal(*code, None, text.clone()) {
                            t.tx.send_replace(state);
                        }
                        finished.push(id.clone());
                    }
                } else if t.cancelled {
                    // Not terminal yet: cancel it again now and then, never resend it; past the
                    // deadline without a word, or its server silent, it is lost (and cancelled
                    // once more).
                    if t.seen && silent {
                        t.tx.send_replace(GoalState::Lost {
                            reason: format!(
                                "no status from {} for more than {:?} after goal {id} was \
                                 cancelled: its outcome is unknown",
                                self.action, s.status_silence
                            ),
                        });
                        finished.push(id.clone());
                    } else if !t.seen && now - t.sent_at >= s.ack_deadline {
                        t.tx.send_replace(GoalState::Lost {
                            reason: format!(
                                "{} never listed goal {id} in its status within {:?}; it was \
                                 cancelled",
                                self.action, s.ack_deadline
                            ),
                        });
                        finished.push(id.clone());
                        give_up.push(id.clone());
                    } else if now - t.last_sent_at >= s.resend_interval {
                        t.last_sent_at = now;
                        recancel.push(id.clone());
                    }
                } else if !t.seen {
                    if now - t.sent_at >= s.ack_deadline {
                        t.tx.send_replace(GoalState::Lost {
                            reason: format!(
                                "{} never listed goal {id} in its status within {:?} (sent {} \
                                 times); a cancel for it was sent",
                                self.action, s.ack_deadline, t.sends
                            ),
                        });
                        finished.push(id.clone());
                        give_up.push(id.clone());
                    } else if now - t.last_sent_at >= s.resend_interval {
                        t.last_sent_at = now;
                        t.sends += 1;
                        resend.push(t.message.clone());
                    }
                } else if silent {
                    t.tx.send_replace(GoalState::Lost {
                        reason: format!(
                            "no status from {} for more than {:?} while goal {id} was {}: its \
                             outcome is unknown",
                            self.action,
                            s.status_silence,
                            t.tx.borrow().name()
                        ),
                    });
                    finished.push(id.clone());
                }
            }
            for id in finished {
                goals.remove(&id);
            }
        }
        if resend.is_empty() && give_up.is_empty() && recancel.is_empty() {
            return;
        }
        let Ok(pubs) = self.pubs() else { return };
        for m in resend {
            if let Err(e) = pubs.goal.publish(&m).await {
                tracing::warn!(action = %self.action, "resending a goal: {e}");
            }
        }
        for id in give_up.into_iter().chain(recancel) {
            if let Err(e) = self.publish_cancel(&id).await {
                tracing::warn!(action = %self.action, "cancelling lost goal {id}: {e}");
            }
        }
    }
}

async fn timer_loop<A: ActionSpec>(inner: Weak<Inner<A>>) {
    let mut every = tokio::time::interval(Duration::from_millis(20));
    every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        every.tick().await;
        let Some(inner) = inner.upgrade() else { return };
        inner.tick().await;
    }
}
