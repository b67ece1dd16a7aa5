//! What the workflow keeps and answers: its phases, the calibration, the recovery, plan records
//! and their status, the camera's verdict, the inputs a step needs, and its refusals.

use super::super::joint::JointNo;
use serde::Serialize;
use vlink_engine::camera::Intrinsics;
use vlink_engine::handeye::HandEye;
use vlink_engine::robot::Joints;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Normal,
    FaultSuspected,
    JointConfirmed,
    Calibrated,
    AngleRecovered,
    AngleAccepted,
    PlanPreviewed,
    Approved,
    Executing,
    Verified,
    Aborted,
}

/// Why the workflow refused: not found (404) or not now (409), with a sentence for people.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refused {
    /// No such plan.
    NotFound(String),
    /// Not in this state, or not with these inputs.
    Conflict(String),
}

impl Refused {
    pub(super) fn conflict(s: impl Into<String>) -> Self {
        Refused::Conflict(s.into())
    }

    pub fn sentence(&self) -> &str {
        match self {
            Refused::NotFound(s) | Refused::Conflict(s) => s,
        }
    }
}

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.sentence())
    }
}

impl std::error::Error for Refused {}

#[derive(Debug, Clone)]
pub struct Calibration {
    pub hand_eye: HandEye,
    pub intrinsics: Intrinsics,
    pub method: String,
    pub rms_px: f64,
    /// Its covariance, carried into the recovery's interval.
    pub uncertainty: Option<vlink_engine::handeye::Uncertainty>,
}

impl Calibration {
    /// A hand-eye calibration as it was solved: the method chosen, its residuals, its
    /// covariance.
    pub fn solved(cal: &vlink_vision::handeye::Calibration) -> Self {
        Self {
            hand_eye: cal.hand_eye,
            intrinsics: cal.intrinsics,
            method: cal.chosen.clone(),
            rms_px: cal.residuals.rms_px,
            uncertainty: cal.uncertainty.clone(),
        }
    }

    /// As the database keeps it (the bundle format's handeye.json).
    pub fn file(&self) -> vlink_vision::bundle::HandEyeFile {
        vlink_vision::bundle::HandEyeFile::new(
            &self.hand_eye,
            Some(self.method.clone()),
            Some(&self.intrinsics),
            self.uncertainty.as_ref(),
        )
        .with_rms_px(self.rms_px)
    }
}

/// A recovery: the locked joint's angle (rad, the engine's unit) with its 95 % interval, how it
/// came (the estimate as frames came, the joints ranked), and whether the technician accepted
/// it. Said in degrees on the wire and in the database (see [`RecoveryWire`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Recovery {
    pub joint: JointNo,
    pub angle_rad: f64,
    /// Half-width of the 95 % interval, rad.
    pub ci95_rad: f64,
    pub frames_used: usize,
    pub ranking: Vec<RankedJoint>,
    /// The estimate on the first frames, then more (the paper's Fig. 4), the last one the
    /// estimate itself.
    pub history: Vec<Estimate>,
    pub accepted: bool,
    /// Configurations of the arm the frames came from (1: where it stopped; more: a look
    /// motion's).
    pub configurations: usize,
}

/// One joint as the recovery ranked it: how well a lock there explains the frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RankedJoint {
    pub joint: Option<JointNo>,
    /// The reprojection error's RMS with the lock there, px.
    pub score: f64,
    pub angle_deg: f64,
}

/// The estimate after this many frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    pub frames: usize,
    pub angle_deg: f64,
    pub ci95_deg: f64,
}

/// A [`Recovery`] as people read it: actuator degrees.
#[derive(Serialize)]
pub struct RecoveryWire<'a> {
    pub joint: JointNo,
    pub angle_deg: f64,
    pub ci95_deg: f64,
    pub frames_used: usize,
    pub ranking: &'a [RankedJoint],
    pub history: &'a [Estimate],
    pub accepted: bool,
    pub configurations: usize,
    /// The interval is wider than a task wants ([`LOOK_ADVISED_CI95_DEG`]) and the recovery
    /// came from one configuration: a look motion (`POST /api/recovery/look`) narrows it.
    pub look_advised: bool,
}

/// A recovered angle's 95 % interval wider than this (deg) advises a look motion: 0.1 deg at
/// joint 2 or 3 moves the tool by about 1 mm at the Jaco2's reach.
pub const LOOK_ADVISED_CI95_DEG: f64 = 0.1;

impl Serialize for Recovery {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        RecoveryWire {
            joint: self.joint,
            angle_deg: self.angle_rad.to_degrees(),
            ci95_deg: self.ci95_rad.to_degrees(),
            frames_used: self.frames_used,
            ranking: &self.ranking,
            history: &self.history,
            accepted: self.accepted,
            configurations: self.configurations,
            look_advised: self.configurations <= 1
                && self.ci95_rad.to_degrees() > LOOK_ADVISED_CI95_DEG,
        }
        .serialize(s)
    }
}

/// Where a plan is in its life. Stored as its name, one row per change (db.rs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanStatus {
    Previewed,
    Approved,
    Executing,
    Verified,
    Aborted,
}

impl PlanStatus {
    pub fn name(self) -> &'static str {
        match self {
            PlanStatus::Previewed => "previewed",
            PlanStatus::Approved => "approved",
            PlanStatus::Executing => "executing",
            PlanStatus::Verified => "verified",
            PlanStatus::Aborted => "aborted",
        }
    }
}

/// What a plan is for.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanKind {
    /// The technician's task (pick and place, point to point) with the locked joint fixed.
    Task,
    /// The hand-eye calibration run of the healthy arm: the poses it visits, in order, and when
    /// it holds still at each (the camera's frames then are the calibration's samples).
    Calibration {
        poses: Vec<Joints>,
        holds: Vec<vlink_engine::calibration_run::Hold>,
    },
    /// The recovery's look motion: the healthy joints visit `poses` (the start first), holding
    /// still at each, with `joint` locked at `estimate_rad` (what it was planned with); the
    /// recovery then fits the angle over every configuration seen.
    Look {
        joint: JointNo,
        estimate_rad: f64,
        poses: Vec<Joints>,
        holds: Vec<vlink_engine::calibration_run::Hold>,
    },
}

#[derive(Debug, Clone)]
pub struct PlanRecord {
    pub id: String,
    pub kind: PlanKind,
    pub hash: String,
    pub json: serde_json::Value,
    /// The adapted plan passed validation.
    pub ok: bool,
    pub times: Vec<f64>,
    pub qs: Vec<Joints>,
    /// Where the fingers close and open on the way (a pick and place; none for other motions).
    pub grips: Vec<crate::server::rig::GripStep>,
    pub target_m: [f64; 3],
    /// The workflow epoch it was planned in.
    pub epoch: u64,
    /// The arm's link epoch it was planned in: a plan from before a lost link never runs.
    pub link_epoch: u64,
    pub status: PlanStatus,
}

/// The camera's verdict on an execution: verified or not, why not, and its figures as the API
/// shows them.
#[derive(Debug, Clone)]
pub struct Verdict {
    pub verified: bool,
    pub reason: Option<String>,
    /// `{verified, reason?, frames, median_px, ...}` (docs/API.md).
    pub figures: serde_json::Value,
}

impl Verdict {
    /// Not verified, for `reason` (no figures beyond it).
    pub fn failed(reason: impl Into<String>) -> Self {
        let reason = reason.into();
        Self {
            verified: false,
            figures: serde_json::json!({"verified": false, "reason": reason}),
            reason: Some(reason),
        }
    }

    /// From the verification's figures (`verified` and `reason` read from them).
    pub fn from_figures(figures: serde_json::Value) -> Self {
        Self {
            verified: figures
                .get("verified")
                .and_then(serde_json::Value::as_bool)
                .unwrap_or(false),
            reason: figures
                .get("reason")
                .and_then(serde_json::Value::as_str)
                .map(str::to_string),
            figures,
        }
    }
}

/// What `POST /api/calibration/hand-eye` does in the phase it is asked in.
#[derive(Debug, Clone)]
pub enum CalibrationStep {
    /// Calibrate the healthy arm anew.
    Run,
    /// A joint is confirmed: reuse the healthy arm's calibration.
    Reuse(Box<Calibration>),
}

/// What a recovery needs: the confirmed joint (1-based) and the calibration.
#[derive(Debug, Clone)]
pub struct RecoveryInputs {
    pub joint: JointNo,
    pub calibration: Calibration,
}

/// What planning needs: the locked joint (1-based), its accepted angle (rad), the epoch.
#[derive(Debug, Clone, Copy)]
pub struct PlanningInputs {
    pub joint: JointNo,
    pub angle_rad: f64,
    pub epoch: u64,
}
