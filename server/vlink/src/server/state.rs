//! What every handler shares: the configuration, the arm's model, the database, the cell, the
//! workflow (behind its lock), the sessions and the login throttle.

use super::{cell, config::ServeConfig, db, sessions, workflow};
use std::sync::{Arc, Mutex};
use vlink_engine::Robot;

pub struct AppState {
    pub config: ServeConfig,
    pub robot: Robot,
    pub db: Arc<db::Db>,
    pub cell: cell::CellHandle,
    /// Held only for short, IO-free sections: the e-stop takes it too.
    pub workflow: Mutex<workflow::Workflow>,
    /// The live sessions: every request's authentication reads them, never the database.
    pub sessions: sessions::Sessions,
    pub throttle: sessions::LoginThrottle,
    /// Password hashing is CPU work: off the async runtime, one at a time, so a flood of logins
    /// keeps a core free for the cell, the streams and the e-stop.
    pub hashing: tokio::sync::Semaphore,
    /// When this server process started (Unix s): a page that sees it change knows the server
    /// restarted, and that the fault, the angle and the plan it showed are gone.
    pub started_unix: f64,
    /// The state document's text for `/ws/state`, made once for all its sockets (ws.rs,
    /// `feed_state`): each socket sends the newest.
    pub state_feed: tokio::sync::watch::Sender<Arc<str>>,
    /// The cell on Foxglove's schemas: the live endpoint's channels and the executions'
    /// recordings (foxglove/).
    pub foxglove: super::foxglove::Foxglove,
}

impl AppState {
    /// The workflow, locked (briefly: never across the engine or a wait).
    pub fn lock_workflow(
        &self,
    ) -> Result<std::sync::MutexGuard<'_, workflow::Workflow>, super::error::AppError> {
        self.workflow
            .lock()
            .map_err(super::error::AppError::internal)
    }
}
