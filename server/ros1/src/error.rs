//! The crate's one error type: every variant says what was asked and what went wrong.

use std::time::Duration;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinkError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("not connected: {0}")]
    NotConnected(String),
    #[error(
        "approved in connection epoch {approved}, but the link is now in epoch {current} (the \
         connection was lost in between): approve it again"
    )]
    StaleEpoch { approved: u64, current: u64 },
    #[error("the arm is stopped (stop() was called): call start() before moving it")]
    Stopped,
    #[error("invalid trajectory: {0}")]
    Trajectory(#[from] crate::trajectory::TrajectoryError),
    #[error("action server {action} is not available: {detail}")]
    ActionServerUnavailable { action: String, detail: String },
    #[error("{0} is not configured for this arm")]
    NotConfigured(&'static str),
    #[error("publishing on {topic}: {detail}")]
    Publish { topic: String, detail: String },
    #[error("service {service}: {detail}")]
    Service { service: String, detail: String },
    #[error("timed out after {after:?} waiting for {what}")]
    Timeout { what: String, after: Duration },
    #[error("the link was shut down: {0}")]
    Closed(String),
}
