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

/// `GET /api/health`: the server is up, with what it drives.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct HealthAnswer {
    /// "ok".
    pub status: &'static str,
    pub version: &'static str,
    /// The camera ("sim", "device:0", ...).
    pub camera: String,
    /// The arm's model (its URDF's name).
    pub arm: String,
    /// The arm's driver ("simulated jaco2", ...).
    pub driver: String,
    #[schema(value_type = Object)]
    pub capabilities: crate::server::rig::ArmCapabilities,
    /// Whether the arm's driver answers (`connected`, `epoch`, `reason`).
    #[schema(value_type = Object)]
    pub link: crate::server::rig::Link,
}

/// `POST /api/login`: the session's token (also set as an HttpOnly cookie), who and what role.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct LoginAnswer {
    pub token: String,
    pub user: String,
    pub role: String,
}

/// `GET /api/session`: who this session is; nulls without one.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SessionAnswer {
    pub user: Option<String>,
    pub role: Option<String>,
}

/// `POST /api/calibration/hand-eye`: a calibration run, or the healthy arm's reused.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct CalibrationAnswer {
    /// Whether a calibration ran (false: the last one was reused).
    pub ran: bool,
    /// The method chosen, when one ran.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// The method of the calibration reused.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reused: Option<String>,
    /// Its reprojection error, RMS px (unknown for a calibration restored from the database).
    pub rms_px: Option<f64>,
    #[schema(value_type = String)]
    pub phase: Phase,
}

/// `POST /api/faults`: the fault staged.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct StagedAnswer {
    pub staged: StagedFault,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct StagedFault {
    #[schema(value_type = u8)]
    pub joint: JointNo,
    pub kind: String,
}

/// `GET /api/audit`: the latest entries, newest first.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct AuditAnswer {
    #[schema(value_type = Vec<Object>)]
    pub entries: Vec<crate::server::db::AuditRow>,
}

/// A plan as `POST /api/plans` and `GET /api/plans/{id}` give it.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct PlanAnswer {
    pub id: String,
    /// Its content hash: approve with it.
    pub hash: String,
    /// Whether the adapted plan passed validation.
    pub ok: Option<bool>,
    /// previewed, approved, executing, verified or aborted (not in `POST`'s answer).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub status: Option<String>,
    /// Why it ended as it did (a plan of an earlier run).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub status_reason: Option<String>,
    /// The three plans (healthy, naive, adapted), the validation report, the request.
    #[schema(value_type = Object)]
    pub plans: serde_json::Value,
    /// The reachable task offered instead, when the asked one is refused (`POST` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub offer: Option<serde_json::Value>,
}

/// `GET /api/state` and each message of `/ws/state`: the workflow, the joints, the camera, the
/// server.
#[derive(Debug, Serialize)]
pub struct StateDoc {
    /// Null when the workflow cannot be read (its lock poisoned).
    pub workflow: Option<WorkflowView>,
    /// The arm as the pipeline believes it (actuator deg): the readings, the locked joint at its
    /// accepted angle. What the console draws.
    pub believed_deg: [f64; 6],
    pub joints: crate::server::rig::JointState,
    /// Whether the arm's driver answers.
    pub link: crate::server::rig::Link,
    pub camera: CameraView,
    pub server: ServerView,
}

#[derive(Debug, Serialize)]
pub struct WorkflowView {
    pub phase: Phase,
    pub epoch: u64,
    pub suspected_joint: Option<JointNo>,
    pub confirmed_joint: Option<JointNo>,
    pub calibration: Option<CalibrationView>,
    pub recovery: Option<crate::server::workflow::Recovery>,
    pub current_plan: Option<String>,
    pub verification: Option<serde_json::Value>,
    pub abort_reason: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct CalibrationView {
    pub method: String,
    /// RMS reprojection error, px (null for a calibration restored from the database).
    pub rms_px: Option<f64>,
    /// Where the calibration puts the camera: its optical frame (z out of the lens, x right, y
    /// down the image) in the arm's base frame, a 4x4 transform by rows, m.
    pub base_from_camera: [[f64; 4]; 4],
    /// The tag's frame in the tool's, a 4x4 transform by rows, m.
    pub tool_from_tag: [[f64; 4]; 4],
}

#[derive(Debug, Serialize)]
pub struct CameraView {
    /// Frames the camera has given since the server started (0: none yet).
    pub frames: u64,
    /// Whether it sees the tag now: its latest frame showed it and is at most 1 s old (false
    /// before its first frame).
    pub tag_in_view: bool,
    /// How long ago its last frame came, s (null before the first): over 1 s, it has stopped.
    pub frame_age_secs: Option<f64>,
    /// The latest frames in a row without the tag.
    pub frames_without_tag: usize,
    pub lens_covered: bool,
}

#[derive(Debug, Serialize)]
pub struct ServerView {
    pub started_unix: f64,
    /// Database writes since the start: the audit changed when this did.
    pub records: u64,
}
