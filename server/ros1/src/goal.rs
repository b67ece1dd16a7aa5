//! An action goal's life as the client sees it: actionlib's status codes, the goal's state, and
//! the handle a caller holds.

use crate::error::LinkError;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// actionlib_msgs/GoalStatus's `status` codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusCode {
    Pending,
    Active,
    Preempted,
    Succeeded,
    Aborted,
    Rejected,
    Preempting,
    Recalling,
    Recalled,
    Lost,
}

impl StatusCode {
    /// The code of a GoalStatus's `status` byte (actionlib_msgs/GoalStatus.msg), if known.
    pub fn from_u8(code: u8) -> Option<Self> {
        Some(match code {
            0 => Self::Pending,
            1 => Self::Active,
            2 => Self::Preempted,
            3 => Self::Succeeded,
            4 => Self::Aborted,
            5 => Self::Rejected,
            6 => Self::Preempting,
            7 => Self::Recalling,
            8 => Self::Recalled,
            9 => Self::Lost,
            _ => return None,
        })
    }

    /// A status the server will not change again (it sends the result with it).
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            Self::Preempted | Self::Succeeded | Self::Aborted | Self::Rejected | Self::Recalled
        )
    }
}

/// Where a goal is. `R` is the action's result, `F` its feedback (plain types).
///
/// Terminal states carry the result when it arrived (`None` when only the server's status array
/// said so, the result message having been missed) and the server's status text.
#[derive(Debug, Clone, PartialEq)]
pub enum GoalState<R, F> {
    /// Published; the server's status does not list it yet (it is resent until it does).
    Sent,
    /// The server has it and has not decided yet.
    Pending,
    /// Accepted and executing; the latest feedback, if the server sends any.
    Active {
        feedback: Option<F>,
    },
    /// A cancel reached the server (PREEMPTING or RECALLING); not yet stopped.
    CancelRequested {
        feedback: Option<F>,
    },
    Succeeded {
        result: Option<R>,
        text: String,
    },
    Aborted {
        result: Option<R>,
        text: String,
    },
    Rejected {
        result: Option<R>,
        text: String,
    },
    /// Cancelled while active.
    Preempted {
        result: Option<R>,
        text: String,
    },
    /// Cancelled before it became active.
    Recalled {
        result: Option<R>,
        text: String,
    },
    /// The client can no longer tell: the server never listed the goal, dropped it from its
    /// status, or fell silent. The arm may still be moving: stop it.
    Lost {
        reason: String,
    },
}

impl<R, F> GoalState<R, F> {
    pub fn is_terminal(&self) -> bool {
        self.rank() == 4
    }

    /// Progress order: a goal's state never moves back.
    pub(crate) fn rank(&self) -> u8 {
        match self {
            Self::Sent => 0,
            Self::Pending => 1,
            Self::Active { .. } => 2,
            Self::CancelRequested { .. } => 3,
            _ => 4,
        }
    }

    /// One word for logs and messages.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Sent => "sent",
            Self::Pending => "pending",
            Self::Active { .. } => "active",
            Self::CancelRequested { .. } => "cancel requested",
            Self::Succeeded { .. } => "succeeded",
            Self::Aborted { .. } => "aborted",
            Self::Rejected { .. } => "rejected",
            Self::Preempted { .. } => "preempted",
            Self::Recalled { .. } => "recalled",
            Self::Lost { .. } => "lost",
        }
    }

    /// The terminal state of a terminal status code; `None` for a code that is not terminal.
    pub(crate) fn terminal(code: StatusCode, result: Option<R>, text: String) -> Option<Self> {
        Some(match code {
            StatusCode::Succeeded => Self::Succeeded { result, text },
            StatusCode::Aborted => Self::Aborted { result, text },
            StatusCode::Rejected => Self::Rejected { result, text },
            StatusCode::Preempted => Self::Preempted { result, text },
            StatusCode::Recalled => Self::Recalled { result, text },
            _ => return None,
        })
    }

    /// The state a non-terminal status code moves `self` to (`None`: no move).
    pub(crate) fn advanced_by(&self, code: StatusCode) -> Option<Self>
    where
        F: Clone,
    {
        let feedback = match self {
            Self::Active { feedback } | Self::CancelRequested { feedback } => feedback.clone(),
            _ => None,
        };
        let next = match code {
            StatusCode::Pending => Self::Pending,
            StatusCode::Active => Self::Active { feedback },
            StatusCode::Preempting | StatusCode::Recalling => Self::CancelRequested { feedback },
            _ => return None,
        };
        (next.rank() > self.rank()).then_some(next)
    }
}

pub(crate) type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// What a goal handle needs of its action client: cancelling its goal.
pub(crate) trait CancelGoal: Send + Sync {
    fn cancel_goal(&self, id: String) -> BoxFuture<'_, Result<(), LinkError>>;
}

/// A sent goal: its id, its state as it changes, and a way to cancel it. Dropping the handle
/// does not cancel the goal.
pub struct GoalHandle<R, F> {
    pub(crate) id: String,
    pub(crate) action: String,
    pub(crate) state: watch::Receiver<GoalState<R, F>>,
    pub(crate) canceller: Arc<dyn CancelGoal>,
}

impl<R: Clone, F: Clone> GoalHandle<R, F> {
    /// The GoalID's `id`, unique to this goal.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The action's namespace, e.g. `/j2n6s300/follow_joint_trajectory`.
    pub fn action(&self) -> &str {
        &self.action
    }

    /// The current state.
    pub fn state(&self) -> GoalState<R, F> {
        self.state.borrow().clone()
    }

    /// A receiver of every state change.
    pub fn watch(&self) -> watch::Receiver<GoalState<R, F>> {
        self.state.clone()
    }

    /// Waits until the goal is terminal (succeeded, aborted, rejected, preempted, recalled or
    /// lost), at most `timeout`.
    pub async fn wait_terminal(&mut self, timeout: Duration) -> Result<GoalState<R, F>, LinkError> {
        let wait = async {
            loop {
                {
                    let s = self.state.borrow_and_update();
                    if s.is_terminal() {
                        return Ok(s.clone());
                    }
                }
                if self.state.changed().await.is_err() {
                    let s = self.state.borrow().clone();
                    return if s.is_terminal() {
                        Ok(s)
                    } else {
                        Err(LinkError::Closed(format!(
                            "goal {} was {} when its client went away",
                            self.id,
                            s.name()
                        )))
                    };
                }
            }
        };
        match tokio::time::timeout(timeout, wait).await {
            Ok(r) => r,
            Err(_) => Err(LinkError::Timeout {
                what: format!(
                    "goal {} on {} to finish (it is {})",
                    self.id,
                    self.action,
                    self.state.borrow().name()
                ),
                after: timeout,
            }),
        }
    }

    /// Asks the server to cancel this goal (a GoalID with this id and a zero stamp on
    /// `<action>/cancel`); the state then moves to CancelRequested and Preempted or Recalled.
    pub async fn cancel(&self) -> Result<(), LinkError> {
        self.canceller.cancel_goal(self.id.clone()).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type S = GoalState<(), u32>;

    #[test]
    fn status_codes_decode_as_actionlib_defines_them() {
        let codes: Vec<_> = (0..=10).map(StatusCode::from_u8).collect();
        assert_eq!(codes[0], Some(StatusCode::Pending));
        assert_eq!(codes[1], Some(StatusCode::Active));
        assert_eq!(codes[2], Some(StatusCode::Preempted));
        assert_eq!(codes[3], Some(StatusCode::Succeeded));
        assert_eq!(codes[4], Some(StatusCode::Aborted));
        assert_eq!(codes[5], Some(StatusCode::Rejected));
        assert_eq!(codes[6], Some(StatusCode::Preempting));
        assert_eq!(codes[7], Some(StatusCode::Recalling));
        assert_eq!(codes[8], Some(StatusCode::Recalled));
        assert_eq!(codes[9], Some(StatusCode::Lost));
        assert_eq!(codes[10], None);
        let terminal: Vec<u8> = (0..=9)
            .filter(|&c| StatusCode::from_u8(c).is_some_and(StatusCode::is_terminal))
            .collect();
        assert_eq!(terminal, vec![2, 3, 4, 5, 8]);
        // The generated constants agree with the decoding.
        use crate::msgs::actionlib_msgs::GoalStatus as G;
        assert_eq!(
            StatusCode::from_u8(G::SUCCEEDED),
            Some(StatusCode::Succeeded)
        );
        assert_eq!(
            StatusCode::from_u8(G::RECALLING),
            Some(StatusCode::Recalling)
        );
    }

    #[test]
    fn states_only_move_forward() {
        let active = S::Active { feedback: Some(3) };
        // A late PENDING (status and feedback travel on different connections) does not undo ACTIVE.
        assert_eq!(active.advanced_by(StatusCode::Pending), None);
        assert_eq!(active.advanced_by(StatusCode::Active), None);
        // PREEMPTING keeps the last feedback.
        assert_eq!(
            active.advanced_by(StatusCode::Preempting),
            Some(S::CancelRequested { feedback: Some(3) })
        );
        assert_eq!(S::Sent.advanced_by(StatusCode::Pending), Some(S::Pending));
        assert_eq!(
            S::Sent.advanced_by(StatusCode::Active),
            Some(S::Active { feedback: None })
        );
        assert_eq!(
            S::Sent.advanced_by(StatusCode::Succeeded),
            None,
            "terminal codes are not advances"
        );
    }

    #[test]
    fn terminal_codes_map_to_terminal_states_with_their_text() {
        let s = S::terminal(StatusCode::Rejected, None, "bad joints".into()).unwrap();
        assert_eq!(
            s,
            S::Rejected {
                result: None,
                text: "bad joints".into()
            }
        );
        assert!(s.is_terminal());
        assert!(S::terminal(StatusCode::Active, None, String::new()).is_none());
        assert!(S::Lost { reason: "x".into() }.is_terminal());
        assert!(!S::CancelRequested { feedback: None }.is_terminal());
    }
}
