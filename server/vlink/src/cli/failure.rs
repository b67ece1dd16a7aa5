//! How a command ends when it does not finish.

/// A command that did not finish: what to say, and how to exit.
pub(crate) enum Failure {
    /// One line on standard error, exit code 2.
    Message(String),
    /// Standard output was closed by its reader: stop, say nothing, exit 0.
    Closed,
}

impl From<String> for Failure {
    fn from(s: String) -> Self {
        Failure::Message(s)
    }
}
