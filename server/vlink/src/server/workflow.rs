//! The recovery workflow as a server-side state machine. Every transition is checked here and
//! audited by the handler that asks for it.

use super::cell::Fault;
use serde::Serialize;
use std::collections::HashMap;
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

#[derive(Debug, Clone)]
pub struct Calibration {
    pub hand_eye: HandEye,
    pub intrinsics: Intrinsics,
    pub method: String,
    pub rms_px: f64,
    /// Its covariance, carried into the recovery's interval.
    pub uncertainty: Option<vlink_engine::handeye::Uncertainty>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Recovery {
    /// 1-based.
    pub joint: usize,
    pub angle_deg: f64,
    pub ci95_deg: f64,
    pub frames_used: usize,
    pub ranking: Vec<serde_json::Value>,
    /// The estimate on the first frames, then more (the paper's Fig. 4): `{frames, angle_deg,
    /// ci95_deg}`, the last one the estimate itself.
    pub history: Vec<serde_json::Value>,
    pub accepted: bool,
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

#[derive(Debug, Clone)]
pub struct PlanRecord {
    pub id: String,
    pub hash: String,
    pub json: serde_json::Value,
    /// The adapted plan passed validation.
    pub ok: bool,
    pub times: Vec<f64>,
    pub qs: Vec<Joints>,
    pub target_m: [f64; 3],
    /// The workflow epoch it was planned in.
    pub epoch: u64,
    pub status: PlanStatus,
}

#[derive(Debug)]
pub struct Workflow {
    pub phase: Phase,
    /// Bumped whenever the fault, the angle or the arm's state changes: plans from an older
    /// epoch are stale.
    pub epoch: u64,
    pub suspected_joint: Option<usize>,
    pub confirmed_joint: Option<usize>,
    pub calibration: Option<Calibration>,
    pub recovery: Option<Recovery>,
    pub plans: HashMap<String, PlanRecord>,
    pub current_plan: Option<String>,
    pub next_plan: u64,
    pub verification: Option<serde_json::Value>,
    pub abort_reason: Option<String>,
    /// What the trainer staged (simulation only; the pipeline never reads it).
    pub staged_fault: Option<Fault>,
}

impl Workflow {
    pub fn new() -> Self {
        Self {
            phase: Phase::Normal,
            epoch: 0,
            suspected_joint: None,
            confirmed_joint: None,
            calibration: None,
            recovery: None,
            plans: HashMap::new(),
            current_plan: None,
            next_plan: 1,
            verification: None,
            abort_reason: None,
            staged_fault: None,
        }
    }

    pub fn bump(&mut self) {
        self.epoch += 1;
    }

    /// Back to normal (fault cleared): the calibration stays, everything about the fault goes.
    pub fn reset(&mut self) {
        self.phase = Phase::Normal;
        self.suspected_joint = None;
        self.confirmed_joint = None;
        self.recovery = None;
        self.current_plan = None;
        self.verification = None;
        self.abort_reason = None;
        self.bump();
    }

    /// Refuses (409) unless the phase is one of `allowed`.
    pub fn expect(&self, allowed: &[Phase], what: &str) -> Result<(), super::error::AppError> {
        if allowed.contains(&self.phase) {
            Ok(())
        } else {
            let names: Vec<String> = allowed.iter().map(|p| format!("{p:?}")).collect();
            Err(super::error::AppError::conflict(format!(
                "{what} is not possible in state {:?} (needs {})",
                self.phase,
                names.join(" or ")
            )))
        }
    }
}
