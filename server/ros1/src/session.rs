//! One ROS node's life: registered, wired, watched, re-registered, rebuilt; and the connection
//! status with its epoch.
//!
//! Every `master_check_interval` the supervisor asks the master for its own node
//! (`lookupNode`):
//! * no answer (twice in a row): Disconnected. The node is kept: its TCP connections to the
//!   driver do not need the master, so joint states keep arriving and a stop still reaches the
//!   driver while the master is down.
//! * the master does not know the node (it restarted): the node's topics are registered again,
//!   in place, with the same XML-RPC URI, so existing connections survive; publishers the new
//!   master already knows are handed to the node with its own `publisherUpdate`. If that fails the
//!   node is rebuilt from scratch.
//! * the master names another URI for the node's name: another process took the name (the
//!   master then shuts this node down). Disconnected, and the name is not taken back.
//!
//! roslibrust itself does none of this: a roslibrust node never re-registers.

use crate::goal::BoxFuture;
use roslibrust::ros1::{MasterClient, NodeHandle, RosMasterError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// The link's connection: its state, and the epoch, which counts the connections made (0 before
/// the first). Anything approved in an earlier epoch was approved before a loss.
#[derive(Debug, Clone, PartialEq)]
pub struct Connection {
    pub epoch: u64,
    pub state: LinkState,
}

#[derive(Debug, Clone, PartialEq)]
pub enum LinkState {
    /// Not connected yet, first attempt under way.
    Connecting,
    Connected,
    Disconnected {
        reason: String,
    },
}

impl Connection {
    pub fn is_connected(&self) -> bool {
        self.state == LinkState::Connected
    }
}

#[derive(Debug, Clone)]
pub(crate) struct SessionSettings {
    pub master_uri: String,
    /// Global name, with its leading '/'.
    pub node_name: String,
    pub master_check_interval: Duration,
    pub call_timeout: Duration,
    pub retry_interval: Duration,
}

/// What a generation of wiring set up on a node.
#[derive(Default)]
pub(crate) struct Wired {
    pub tasks: Vec<JoinHandle<()>>,
    /// (topic, type) pairs subscribed and advertised, for re-registration.
    pub subscribed: Vec<(String, String)>,
    pub published: Vec<(String, String)>,
}

impl Wired {
    pub fn add(&mut self, other: Wired) {
        self.tasks.extend(other.tasks);
        self.subscribed.extend(other.subscribed);
        self.published.extend(other.published);
    }
}

/// What a session's owner provides: its subscriptions and advertisements on a fresh node, and
/// whether its data are flowing.
pub(crate) trait Wiring: Send + Sync + 'static {
    fn wire<'a>(&'a self, node: &'a NodeHandle) -> BoxFuture<'a, Result<Wired, String>>;
    /// `Err(reason)` when the data the owner needs are not flowing.
    fn health(&self, now: Instant) -> Result<(), String>;
    /// Told the new epoch at every connection.
    fn connected(&self, _epoch: u64) {}
}

struct Generation {
    node: NodeHandle,
    master: MasterClient,
    client_uri: String,
    wired: Wired,
}

impl Drop for Generation {
    fn drop(&mut self) {
        for t in &self.wired.tasks {
            t.abort();
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Verdict {
    Unknown,
    Ok,
    Unreachable(String),
    Forgotten,
    TakenBy(String),
}

/// A running session. Dropping it stops the supervisor and, with the last handle, the node.
pub(crate) struct Session {
    status: watch::Receiver<Connection>,
    node: Arc<Mutex<Option<NodeHandle>>>,
    task: JoinHandle<()>,
}

impl Drop for Session {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Session {
    pub fn start<W: Wiring>(settings: SessionSettings, wiring: Arc<W>) -> Self {
        let (tx, status) = watch::channel(Connection {
            epoch: 0,
            state: LinkState::Connecting,
        });
        let node = Arc::new(Mutex::new(None));
        let task = tokio::spawn(supervise(settings, wiring, tx, node.clone()));
        Self { status, node, task }
    }

    pub fn status(&self) -> watch::Receiver<Connection> {
        self.status.clone()
    }

    /// The current node, if one is registered.
    pub fn node(&self) -> Option<NodeHandle> {
        self.node.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

async fn timed<T, E: std::fmt::Display>(
    after: Duration,
    what: &str,
    f: impl std::future::Future<Output = Result<T, E>>,
) -> Result<T, String> {
    match tokio::time::timeout(after, f).await {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(format!("{what}: {e}")),
        Err(_) => Err(format!("{what}: no answer within {after:?}")),
    }
}

async fn build<W: Wiring>(s: &SessionSettings, wiring: &W) -> Result<Generation, String> {
    let node = timed(
        s.call_timeout,
        &format!(
            "registering node {} with the ROS master at {}",
            s.node_name, s.master_uri
        ),
        NodeHandle::new(&s.master_uri, &s.node_name),
    )
    .await?;
    let client_uri = timed(
        s.call_timeout,
        "reading the node's URI",
        node.get_client_uri(),
    )
    .await?;
    let master = timed(
        s.call_timeout,
        &format!("reaching the ROS master at {}", s.master_uri),
        MasterClient::new(&s.master_uri, &client_uri, &s.node_name),
    )
    .await?;
    let wired = match tokio::time::timeout(s.call_timeout, wiring.wire(&node)).await {
        Ok(Ok(w)) => w,
        Ok(Err(e)) => return Err(e),
        Err(_) => {
            return Err(format!(
                "subscribing and advertising: no answer within {:?}",
                s.call_timeout
            ))
        }
    };
    Ok(Generation {
        node,
        master,
        client_uri,
        wired,
    })
}

async fn check_master(
    master: MasterClient,
    node_name: String,
    our_uri: String,
    timeout: Duration,
) -> Verdict {
    let mut last = Verdict::Unknown;
    for _ in 0..2 {
        match tokio::time::timeout(timeout, master.lookup_node(&node_name)).await {
            Ok(Ok(uri)) if uri == our_uri => return Verdict::Ok,
            Ok(Ok(uri)) => return Verdict::TakenBy(uri),
            Ok(Err(RosMasterError::MasterError(_))) => return Verdict::Forgotten,
            Ok(Err(e)) => last = Verdict::Unreachable(e.to_string()),
            Err(_) => last = Verdict::Unreachable(format!("no answer within {timeout:?}")),
        }
    }
    last
}

/// Registers the generation's topics again with a master that has forgotten the node, and hands
/// the publishers it already knows to the node (its own XML-RPC `publisherUpdate`).
async fn reregister(g: &Generation, s: &SessionSettings) -> Result<(), String> {
    let t = s.call_timeout;
    for (topic, ty) in &g.wired.published {
        timed(
            t,
            &format!("re-registering publisher {topic}"),
            g.master.register_publisher(topic, ty),
        )
        .await?;
    }
    for (topic, ty) in &g.wired.subscribed {
        let publishers = timed(
            t,
            &format!("re-registering subscriber {topic}"),
            g.master.register_subscriber(topic, ty),
        )
        .await?;
        if !publishers.is_empty() {
            publisher_update(&g.client_uri, &s.node_name, topic, publishers, t).await?;
        }
    }
    Ok(())
}

async fn publisher_update(
    node_uri: &str,
    caller: &str,
    topic: &str,
    publishers: Vec<String>,
    timeout: Duration,
) -> Result<(), String> {
    let body = serde_xmlrpc::request_to_string(
        "publisherUpdate",
        vec![
            caller.into(),
            topic.into(),
            serde_xmlrpc::Value::Array(publishers.into_iter().map(Into::into).collect()),
        ],
    )
    .map_err(|e| format!("encoding publisherUpdate for {topic}: {e}"))?;
    let send = reqwest::Client::new().post(node_uri).body(body).send();
    let response = timed(
        timeout,
        &format!("publisherUpdate for {topic} to {node_uri}"),
        send,
    )
    .await?;
    if response.status().is_success() {
        Ok(())
    } else {
        Err(format!(
            "publisherUpdate for {topic} to {node_uri}: HTTP {}",
            response.status()
        ))
    }
}

/// Drops a generation off the async workers: roslibrust's node unregisters itself from the master
/// with blocking HTTP calls in its Drop.
async fn retire(g: Generation) {
    let _ = tokio::task::spawn_blocking(move || drop(g)).await;
}

async fn supervise<W: Wiring>(
    s: SessionSettings,
    wiring: Arc<W>,
    tx: watch::Sender<Connection>,
    slot: Arc<Mutex<Option<NodeHandle>>>,
) {
    let set_slot = |n: Option<NodeHandle>| *slot.lock().unwrap_or_else(|e| e.into_inner()) = n;
    let mut gen: Option<Generation> = None;
    let mut build_error: Option<String> = None;
    let mut next_build = Instant::now();
    let mut verdict = Verdict::Unknown;
    let mut check: Option<JoinHandle<Verdict>> = None;
    let mut next_check = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(10));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let now = Instant::now();
        if check.as_ref().is_some_and(JoinHandle::is_finished) {
            if let Some(h) = check.take() {
                verdict = h.await.unwrap_or(Verdict::Unknown);
            }
        }

        if verdict == Verdict::Forgotten {
            if let Some(g) = &gen {
                // Said before the re-registration's calls (seconds against a slow master): the
                // link is not connected while they run, and comes back under a new epoch.
                publish(&tx, &s, &*wiring, LinkState::Disconnected {
                    reason: format!(
                        "the ROS master at {} restarted and no longer knows node {}: registering again",
                        s.master_uri, s.node_name
                    ),
                });
                match reregister(g, &s).await {
                    Ok(()) => {
                        tracing::info!(node = %s.node_name, "re-registered with a restarted ROS master");
                        verdict = Verdict::Unknown;
                        next_check = Instant::now();
                    }
                    Err(e) => {
                        tracing::warn!(node = %s.node_name, "re-registration failed ({e}); rebuilding the node");
                        if let Some(old) = gen.take() {
                            set_slot(None);
                            retire(old).await;
                        }
                    }
                }
            }
        }

        let node_dead = gen.as_ref().is_some_and(|g| !g.node.is_ok());
        let taken = matches!(verdict, Verdict::TakenBy(_));
        if (gen.is_none() || (node_dead && !taken)) && now >= next_build {
            if let Some(old) = gen.take() {
                set_slot(None);
                retire(old).await;
            }
            if let Some(h) = check.take() {
                h.abort();
            }
            verdict = Verdict::Unknown;
            if tx.borrow().state == LinkState::Connected {
                publish(
                    &tx,
                    &s,
                    &*wiring,
                    LinkState::Disconnected {
                        reason: format!("the ROS node {} is being set up again", s.node_name),
                    },
                );
            }
            match build(&s, &*wiring).await {
                Ok(g) => {
                    set_slot(Some(g.node.clone()));
                    gen = Some(g);
                    build_error = None;
                    next_check = Instant::now() + s.master_check_interval;
                }
                Err(e) => {
                    tracing::debug!(node = %s.node_name, "{e}");
                    build_error = Some(e);
                    next_build = Instant::now() + s.retry_interval;
                }
            }
        }

        if check.is_none() && Instant::now() >= next_check {
            if let Some(g) = &gen {
                check = Some(tokio::spawn(check_master(
                    g.master.clone(),
                    s.node_name.clone(),
                    g.client_uri.clone(),
                    s.call_timeout.min(s.master_check_interval * 2),
                )));
                next_check = Instant::now() + s.master_check_interval;
            }
        }

        let state = match (&gen, &verdict) {
            (None, _) => match &build_error {
                None => LinkState::Connecting,
                Some(e) => LinkState::Disconnected { reason: e.clone() },
            },
            (Some(_), Verdict::Unreachable(e)) => LinkState::Disconnected {
                reason: format!("the ROS master at {} is unreachable: {e}", s.master_uri),
            },
            (Some(_), Verdict::TakenBy(uri)) => LinkState::Disconnected {
                reason: format!(
                    "node name {} is now registered by another process ({uri}); not taking it back",
                    s.node_name
                ),
            },
            (Some(_), Verdict::Forgotten) => LinkState::Disconnected {
                reason: format!(
                    "the ROS master at {} restarted and no longer knows node {}: registering again",
                    s.master_uri, s.node_name
                ),
            },
            (Some(_), _) => match wiring.health(Instant::now()) {
                Ok(()) => LinkState::Connected,
                Err(reason) => LinkState::Disconnected { reason },
            },
        };
        publish(&tx, &s, &*wiring, state);
    }
}

/// Publishes the link's `state` when it changed; a connection starts a new epoch.
fn publish<W: Wiring + ?Sized>(
    tx: &watch::Sender<Connection>,
    s: &SessionSettings,
    wiring: &W,
    state: LinkState,
) {
    let mut new_epoch = None;
    tx.send_if_modified(|c| {
        if c.state == state {
            return false;
        }
        if state == LinkState::Connected {
            c.epoch += 1;
            new_epoch = Some(c.epoch);
        }
        if let LinkState::Disconnected { reason } = &state {
            tracing::warn!(node = %s.node_name, "ROS link disconnected: {reason}");
        }
        c.state = state;
        true
    });
    if let Some(epoch) = new_epoch {
        tracing::info!(node = %s.node_name, epoch, "ROS link connected");
        wiring.connected(epoch);
    }
}
