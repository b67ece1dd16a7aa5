//! The typed answers of the workflow's actions (what `POST` returns on success), with their
//! schemas in the OpenAPI document.

use crate::server::joint::JointNo;
use crate::server::workflow::Phase;
use serde::Serialize;

/// The workflow's phase after the action, and the plan or joint it was about.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct PhaseAnswer {
    /// The phase now (normal, joint_confirmed, angle_accepted, plan_previewed, approved,
    /// executing, ...).
    #[schema(value_type = String)]
    pub phase: Phase,
    /// The plan acted on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    /// The joint confirmed, 1 to 6.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<u8>)]
    pub joint: Option<JointNo>,
    /// How long the plan runs, s (execute).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub duration_secs: Option<f64>,
}

impl PhaseAnswer {
    pub fn new(phase: Phase) -> Self {
        Self {
            phase,
            id: None,
            joint: None,
            duration_secs: None,
        }
    }
    pub fn plan(phase: Phase, id: &str) -> Self {
        Self {
            id: Some(id.to_string()),
            ..Self::new(phase)
        }
    }
}

/// Whether the arm holds stopped (e-stop, release).
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct StopAnswer {
    pub estopped: bool,
}

/// Whether the simulated camera's lens is covered.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct LensAnswer {
    pub covered: bool,
}
