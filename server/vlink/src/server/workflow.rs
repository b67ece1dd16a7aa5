//! The recovery workflow as a state machine: every phase change is a method here, with typed
//! input and result, and every refusal a [`Refused`] with a sentence. Handlers hold the
//! workflow's lock, call one method and answer; the methods that record something take the
//! recording as a closure, called after every check and before the change, so that a record that
//! cannot be written refuses the action and changes nothing.
//!
//! It knows nothing of HTTP, the database or the cell: unit tests drive it alone (below).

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

/// After an execution or before any fault: where a new fault may be staged and the healthy arm
/// calibrated.
const AT_REST: &[Phase] = &[Phase::Normal, Phase::Verified, Phase::Aborted];

/// Measuring again only reads the camera: allowed whenever a joint is confirmed and calibrated,
/// including after an execution (verified or aborted).
const RECOVERY_PHASES: &[Phase] = &[
    Phase::Calibrated,
    Phase::AngleRecovered,
    Phase::AngleAccepted,
    Phase::PlanPreviewed,
    Phase::Verified,
    Phase::Aborted,
];

/// After a verified execution the line's next cycle is planned the same way; after an e-stop
/// too, once released. A failed verification withdrew the angle's acceptance.
const PLANNING_PHASES: &[Phase] = &[
    Phase::AngleAccepted,
    Phase::PlanPreviewed,
    Phase::Verified,
    Phase::Aborted,
];

/// Why the workflow refused: not found (404) or not now (409), with a sentence for people.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refused {
    /// No such plan.
    NotFound(String),
    /// Not in this state, or not with these inputs.
    Conflict(String),
}

impl Refused {
    fn conflict(s: impl Into<String>) -> Self {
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

impl Recovery {
    /// The recovered angle, rad (the engine's unit).
    pub fn angle_rad(&self) -> f64 {
        self.angle_deg.to_radians()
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
    pub joint: usize,
    pub calibration: Calibration,
}

/// What planning needs: the locked joint (1-based), its accepted angle (rad), the epoch.
#[derive(Debug, Clone, Copy)]
pub struct PlanningInputs {
    pub joint: usize,
    pub angle_rad: f64,
    pub epoch: u64,
}

#[derive(Debug)]
pub struct Workflow {
    phase: Phase,
    /// Bumped whenever the fault, the angle or the arm's state changes: plans from an older
    /// epoch are stale.
    epoch: u64,
    suspected_joint: Option<usize>,
    confirmed_joint: Option<usize>,
    calibration: Option<Calibration>,
    recovery: Option<Recovery>,
    plans: HashMap<String, PlanRecord>,
    current_plan: Option<String>,
    next_plan: u64,
    verification: Option<serde_json::Value>,
    abort_reason: Option<String>,
    /// What the trainer staged (simulation only; the pipeline never reads it).
    staged_fault: Option<Fault>,
}

impl Default for Workflow {
    fn default() -> Self {
        Self::new()
    }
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

    /// The workflow a server starts with: normal, its plan ids going on after `last_plan_number`
    /// (an id is never given to two plans), and the latest stored calibration if any. (Plans a
    /// previous run left approved or executing are recorded aborted by the database's
    /// `abort_interrupted`, before this.)
    pub fn restore(last_plan_number: u64, calibration: Option<Calibration>) -> Self {
        Self {
            next_plan: last_plan_number + 1,
            calibration,
            ..Self::new()
        }
    }

    // ---------- reading ----------

    pub fn phase(&self) -> Phase {
        self.phase
    }
    pub fn epoch(&self) -> u64 {
        self.epoch
    }
    pub fn suspected_joint(&self) -> Option<usize> {
        self.suspected_joint
    }
    pub fn confirmed_joint(&self) -> Option<usize> {
        self.confirmed_joint
    }
    pub fn calibration(&self) -> Option<&Calibration> {
        self.calibration.as_ref()
    }
    pub fn recovery(&self) -> Option<&Recovery> {
        self.recovery.as_ref()
    }
    pub fn plan(&self, id: &str) -> Option<&PlanRecord> {
        self.plans.get(id)
    }
    pub fn current_plan(&self) -> Option<&str> {
        self.current_plan.as_deref()
    }
    pub fn verification(&self) -> Option<&serde_json::Value> {
        self.verification.as_ref()
    }
    pub fn abort_reason(&self) -> Option<&str> {
        self.abort_reason.as_deref()
    }
    /// What the trainer staged (for tests: the pipeline never reads it).
    #[cfg(test)]
    pub fn staged_fault(&self) -> Option<Fault> {
        self.staged_fault
    }
    /// The locked joint (1-based) and its accepted angle (rad), if a recovery is accepted.
    pub fn accepted_angle(&self) -> Option<(usize, f64)> {
        self.recovery
            .as_ref()
            .filter(|r| r.accepted)
            .map(|r| (r.joint, r.angle_rad()))
    }

    /// Refuses unless the phase is one of `allowed`.
    pub fn expect(&self, allowed: &[Phase], what: &str) -> Result<(), Refused> {
        if allowed.contains(&self.phase) {
            Ok(())
        } else {
            let names: Vec<String> = allowed.iter().map(|p| format!("{p:?}")).collect();
            Err(Refused::conflict(format!(
                "{what} is not possible in state {:?} (needs {})",
                self.phase,
                names.join(" or ")
            )))
        }
    }

    fn bump(&mut self) {
        self.epoch += 1;
    }

    /// Back to normal (fault cleared): the calibration stays, everything about the fault goes.
    fn reset(&mut self) {
        self.phase = Phase::Normal;
        self.suspected_joint = None;
        self.confirmed_joint = None;
        self.recovery = None;
        self.current_plan = None;
        self.verification = None;
        self.abort_reason = None;
        self.bump();
    }

    // ---------- the trainer's faults (simulation) ----------

    /// A trainer stages `fault` (normal, verified or aborted): back to normal with it staged.
    pub fn stage_fault<E: From<Refused>>(
        &mut self,
        fault: Fault,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(AT_REST, "staging a fault")?;
        record()?;
        self.reset();
        self.staged_fault = Some(fault);
        Ok(())
    }

    /// A trainer clears the fault: back to normal. Refused while a plan executes.
    pub fn clear_fault<E: From<Refused>>(
        &mut self,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(
            &[
                Phase::Normal,
                Phase::FaultSuspected,
                Phase::JointConfirmed,
                Phase::Calibrated,
                Phase::AngleRecovered,
                Phase::AngleAccepted,
                Phase::PlanPreviewed,
                Phase::Approved,
                Phase::Verified,
                Phase::Aborted,
            ],
            "clearing the fault",
        )?;
        record()?;
        self.reset();
        self.staged_fault = None;
        Ok(())
    }

    /// A trainer resets the simulation (no fault, the arm at home). Refused while a plan is
    /// approved or executing.
    pub fn reset_sim<E: From<Refused>>(
        &mut self,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        if matches!(self.phase, Phase::Approved | Phase::Executing) {
            return Err(Refused::conflict(
                "a plan is approved or executing: e-stop or let it finish first",
            )
            .into());
        }
        record()?;
        self.reset();
        self.staged_fault = None;
        Ok(())
    }

    // ---------- the cell's events ----------

    /// The cell saw commanded and encoder angles disagree on `joint` (1-based). Returns whether
    /// the workflow took it (it does from normal, verified, approved or executing).
    pub fn suspect(&mut self, joint: usize) -> bool {
        if matches!(
            self.phase,
            Phase::Normal | Phase::Verified | Phase::Executing | Phase::Approved
        ) {
            self.phase = Phase::FaultSuspected;
            self.suspected_joint = Some(joint);
            self.bump();
            true
        } else {
            false
        }
    }

    /// The cell stopped plan `id` before its end. Returns whether this aborted it (not when the
    /// e-stop already had).
    pub fn execution_stopped(&mut self, id: &str, reason: &str) -> bool {
        if self.phase == Phase::Executing {
            self.phase = Phase::Aborted;
            self.abort_reason.get_or_insert_with(|| reason.into());
        }
        match self.plans.get_mut(id) {
            Some(p) if p.status == PlanStatus::Executing => {
                p.status = PlanStatus::Aborted;
                true
            }
            _ => false,
        }
    }

    /// The camera's verdict on plan `id`'s execution. The workflow ends verified or aborted (a
    /// failed verification withdraws the angle's acceptance: the camera disagrees with the
    /// model). Returns the plan's new status when this verdict set it (not when an e-stop or
    /// a stop had ended it first).
    pub fn finish(&mut self, id: &str, verdict: &Verdict) -> Option<PlanStatus> {
        if self.phase == Phase::Executing && self.current_plan.as_deref() == Some(id) {
            self.phase = if verdict.verified {
                Phase::Verified
            } else {
                Phase::Aborted
            };
            if !verdict.verified {
                self.abort_reason = verdict.reason.clone();
                if let Some(r) = self.recovery.as_mut() {
                    r.accepted = false;
                }
            }
            self.verification = Some(verdict.figures.clone());
        }
        let status = if verdict.verified {
            PlanStatus::Verified
        } else {
            PlanStatus::Aborted
        };
        match self.plans.get_mut(id) {
            Some(p) if p.status == PlanStatus::Executing => {
                p.status = status;
                Some(status)
            }
            _ => None,
        }
    }

    // ---------- the technician's steps ----------

    /// A technician confirms `joint` (1-based) broken, while a fault is suspected.
    pub fn confirm_joint<E: From<Refused>>(
        &mut self,
        joint: usize,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(&[Phase::FaultSuspected], "confirming a joint")?;
        record()?;
        self.confirmed_joint = Some(joint);
        self.phase = Phase::JointConfirmed;
        self.bump();
        Ok(())
    }

    /// What a hand-eye calibration asked now does: run anew (healthy arm) or reuse.
    pub fn calibration_step(&self) -> Result<CalibrationStep, Refused> {
        match self.phase {
            Phase::Normal | Phase::Verified | Phase::Aborted => Ok(CalibrationStep::Run),
            Phase::JointConfirmed => match &self.calibration {
                Some(c) => Ok(CalibrationStep::Reuse(Box::new(c.clone()))),
                None => Err(Refused::conflict("no calibration of the healthy arm to reuse: clear the fault, calibrate, then stage it again")),
            },
            other => Err(Refused::conflict(format!(
                "hand-eye calibration is not possible in state {other:?}"
            ))),
        }
    }

    /// A new calibration of the healthy arm is stored (still at rest: the phase may have moved
    /// on while it ran, and this calibration is of the healthy arm only).
    pub fn calibrated<E: From<Refused>>(
        &mut self,
        calibration: Calibration,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(AT_REST, "storing a calibration")?;
        record()?;
        self.calibration = Some(calibration);
        Ok(())
    }

    /// A joint is confirmed: the healthy arm's calibration is reused. Returns it.
    pub fn reuse_calibration<E: From<Refused>>(
        &mut self,
        record: impl FnOnce(&Calibration) -> Result<(), E>,
    ) -> Result<Calibration, E> {
        let CalibrationStep::Reuse(c) = self.calibration_step()? else {
            return Err(Refused::conflict(format!(
                "reusing the calibration is not possible in state {:?}",
                self.phase
            ))
            .into());
        };
        record(&c)?;
        self.phase = Phase::Calibrated;
        Ok(*c)
    }

    /// What a recovery needs, when one may be made now.
    pub fn recovery_inputs(&self) -> Result<RecoveryInputs, Refused> {
        self.expect(RECOVERY_PHASES, "recovering the angle")?;
        Ok(RecoveryInputs {
            joint: self
                .confirmed_joint
                .ok_or_else(|| Refused::conflict("no confirmed joint"))?,
            calibration: self
                .calibration
                .clone()
                .ok_or_else(|| Refused::conflict("no calibration"))?,
        })
    }

    /// A recovery of `joint` is stored (refused when the confirmed joint changed meanwhile).
    pub fn recovered<T, E: From<Refused>>(
        &mut self,
        recovery: Recovery,
        record: impl FnOnce(&Recovery) -> Result<T, E>,
    ) -> Result<T, E> {
        // The state may have moved on while the fit ran (the fault cleared, another joint).
        self.expect(RECOVERY_PHASES, "recovering the angle")?;
        if self.confirmed_joint != Some(recovery.joint) {
            return Err(Refused::conflict(
                "the confirmed joint changed while recovering: recover again",
            )
            .into());
        }
        let t = record(&recovery)?;
        self.recovery = Some(recovery);
        self.phase = Phase::AngleRecovered;
        self.bump();
        Ok(t)
    }

    /// A technician accepts the recovered angle.
    pub fn accept<E: From<Refused>>(
        &mut self,
        record: impl FnOnce(&Recovery) -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(&[Phase::AngleRecovered], "accepting the angle")?;
        let r = self
            .recovery
            .as_ref()
            .ok_or_else(|| Refused::conflict("no recovery"))?;
        record(r)?;
        if let Some(r) = self.recovery.as_mut() {
            r.accepted = true;
        }
        self.phase = Phase::AngleAccepted;
        self.bump();
        Ok(())
    }

    /// What planning needs, when a plan may be made now.
    pub fn planning_inputs(&self) -> Result<PlanningInputs, Refused> {
        self.expect(PLANNING_PHASES, "planning")?;
        let (joint, angle_rad) = self.accepted_angle().ok_or_else(|| {
            Refused::conflict("no accepted angle: recover the angle and accept it first")
        })?;
        Ok(PlanningInputs {
            joint,
            angle_rad,
            epoch: self.epoch,
        })
    }

    /// A plan planned in `epoch` becomes the one previewed, under the next id: `make` gets the
    /// id and returns the record (and stores it). Refused when the state changed meanwhile.
    pub fn preview<E: From<Refused>>(
        &mut self,
        epoch: u64,
        make: impl FnOnce(&str) -> Result<PlanRecord, E>,
    ) -> Result<String, E> {
        if self.epoch != epoch {
            return Err(Refused::conflict("the state changed while planning: plan again").into());
        }
        let id = format!("plan-{}", self.next_plan);
        let mut record = make(&id)?;
        record.id = id.clone();
        record.epoch = epoch;
        record.status = PlanStatus::Previewed;
        self.next_plan += 1;
        self.plans.insert(id.clone(), record);
        self.current_plan = Some(id.clone());
        self.phase = Phase::PlanPreviewed;
        Ok(id)
    }

    fn plan_or_404(&self, id: &str) -> Result<&PlanRecord, Refused> {
        self.plans
            .get(id)
            .ok_or_else(|| Refused::NotFound(format!("no plan {id}")))
    }

    fn not_current(&self, id: &str, what: &str) -> Refused {
        Refused::conflict(format!("{id} is not {what} (state {:?})", self.phase))
    }

    fn refuse_stale(&self, p: &PlanRecord) -> Result<(), Refused> {
        if p.epoch != self.epoch {
            return Err(Refused::conflict(format!(
                "{} is stale: the fault, the angle or the arm changed since it was previewed",
                p.id
            )));
        }
        Ok(())
    }

    /// Plan `id` when it is the current one and approved (a copy), else why not.
    pub fn approved_plan(&self, id: &str) -> Result<PlanRecord, Refused> {
        let p = self.plan_or_404(id)?;
        if self.phase != Phase::Approved
            || self.current_plan.as_deref() != Some(id)
            || p.status != PlanStatus::Approved
        {
            return Err(self.not_current(id, "approved"));
        }
        Ok(p.clone())
    }

    /// A technician approves the previewed plan `id` by its content `hash`: it must be the
    /// current plan, of this epoch, that hash, and valid. `record` gets the plan.
    pub fn approve<E: From<Refused>>(
        &mut self,
        id: &str,
        hash: &str,
        record: impl FnOnce(&PlanRecord) -> Result<(), E>,
    ) -> Result<(), E> {
        let p = self.plan_or_404(id)?;
        if self.current_plan.as_deref() != Some(id) || self.phase != Phase::PlanPreviewed {
            return Err(self.not_current(id, "the plan being previewed").into());
        }
        self.refuse_stale(p)?;
        if p.hash != hash {
            return Err(Refused::conflict(format!(
                "{id}'s content hash is {}, not the {hash} you approved: preview it again",
                p.hash
            ))
            .into());
        }
        if !p.ok {
            return Err(Refused::conflict(format!(
                "{id} failed validation; it cannot be approved"
            ))
            .into());
        }
        record(p)?;
        self.phase = Phase::Approved;
        self.set_status(id, PlanStatus::Approved);
        Ok(())
    }

    /// A technician withdraws the approval of plan `id`: it is previewed again.
    pub fn withdraw<E: From<Refused>>(
        &mut self,
        id: &str,
        record: impl FnOnce(&PlanRecord) -> Result<(), E>,
    ) -> Result<(), E> {
        let p = self.approved_plan(id)?;
        record(&p)?;
        self.phase = Phase::PlanPreviewed;
        self.set_status(id, PlanStatus::Previewed);
        Ok(())
    }

    /// Plan `id` may start now: the approved current plan, of this epoch, with an accepted
    /// angle. Returns the plan and the locked joint (1-based) with its angle (rad), for the
    /// caller's check that the arm is where the plan starts.
    pub fn ready_to_execute(&self, id: &str) -> Result<(PlanRecord, (usize, f64)), Refused> {
        let p = self.approved_plan(id)?;
        self.refuse_stale(&p)?;
        let lock = self
            .recovery
            .as_ref()
            .map(|r| (r.joint, r.angle_rad()))
            .ok_or_else(|| Refused::conflict("no accepted angle"))?;
        Ok((p, lock))
    }

    /// Plan `id` starts executing (after [`Self::ready_to_execute`] and the caller's checks).
    pub fn begin_execution<E: From<Refused>>(
        &mut self,
        id: &str,
        record: impl FnOnce(&PlanRecord) -> Result<(), E>,
    ) -> Result<PlanRecord, E> {
        let (p, _) = self.ready_to_execute(id)?;
        record(&p)?;
        self.phase = Phase::Executing;
        self.set_status(id, PlanStatus::Executing);
        Ok(p)
    }

    fn set_status(&mut self, id: &str, status: PlanStatus) {
        if let Some(p) = self.plans.get_mut(id) {
            p.status = status;
        }
    }

    // ---------- the e-stop ----------

    /// The e-stop: an approved or executing plan is aborted (its id returned), and every plan
    /// previewed before it is stale.
    pub fn estop(&mut self, reason: &str) -> Option<String> {
        let mut aborted = None;
        if self.phase == Phase::Executing || self.phase == Phase::Approved {
            self.phase = Phase::Aborted;
            self.abort_reason = Some(reason.to_string());
            if let Some(id) = self.current_plan.clone() {
                if let Some(p) = self.plans.get_mut(&id) {
                    p.status = PlanStatus::Aborted;
                    aborted = Some(id);
                }
            }
        }
        self.bump();
        aborted
    }

    /// A technician releases the e-stop: nothing moves, and plans from before are stale.
    pub fn release<E: From<Refused>>(
        &mut self,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        record()?;
        self.bump();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    type R = Result<(), Refused>;
    fn ok() -> R {
        Ok(())
    }

    fn calibration() -> Calibration {
        Calibration {
            hand_eye: HandEye {
                base_from_camera: Isometry3::identity(),
                tool_from_tag: Isometry3::identity(),
            },
            intrinsics: Intrinsics::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0),
            method: "test".into(),
            rms_px: 0.5,
            uncertainty: None,
        }
    }

    fn recovery(joint: usize) -> Recovery {
        Recovery {
            joint,
            angle_deg: 50.0,
            ci95_deg: 0.1,
            frames_used: 30,
            ranking: Vec::new(),
            history: Vec::new(),
            accepted: false,
        }
    }

    fn plan(ok: bool) -> PlanRecord {
        PlanRecord {
            id: String::new(),
            hash: "h".into(),
            json: serde_json::Value::Null,
            ok,
            times: vec![0.0, 1.0],
            qs: vec![[0.0; 6]; 2],
            target_m: [0.0; 3],
            epoch: 0,
            status: PlanStatus::Previewed,
        }
    }

    const FAULT: Fault = Fault {
        joint: 2,
        locked_at: Some(0.87),
        offset: None,
    };

    /// To a previewed plan on joint 3: staged, suspected, confirmed, calibrated, recovered,
    /// accepted, previewed.
    fn previewed(valid: bool) -> (Workflow, String) {
        let mut w = Workflow::restore(0, Some(calibration()));
        w.stage_fault(FAULT, ok).unwrap();
        assert!(w.suspect(3));
        w.confirm_joint(3, ok).unwrap();
        w.reuse_calibration(|_| ok()).unwrap();
        w.recovered(recovery(3), |_| ok()).unwrap();
        w.accept(|_| ok()).unwrap();
        let epoch = w.planning_inputs().unwrap().epoch;
        let id = w.preview(epoch, |_| Ok::<_, Refused>(plan(valid))).unwrap();
        (w, id)
    }

    #[test]
    fn the_whole_path_to_verified() {
        let (mut w, id) = previewed(true);
        assert_eq!(id, "plan-1");
        assert_eq!(w.phase(), Phase::PlanPreviewed);
        w.approve(&id, "h", |_| ok()).unwrap();
        assert_eq!(w.phase(), Phase::Approved);
        let (_, (joint, angle)) = w.ready_to_execute(&id).unwrap();
        assert_eq!(joint, 3);
        assert!((angle - 50f64.to_radians()).abs() < 1e-12);
        w.begin_execution(&id, |_| ok()).unwrap();
        assert_eq!(w.phase(), Phase::Executing);
        let verdict = Verdict::from_figures(serde_json::json!({"verified": true, "frames": 40}));
        assert_eq!(w.finish(&id, &verdict), Some(PlanStatus::Verified));
        assert_eq!(w.phase(), Phase::Verified);
        assert_eq!(w.plan(&id).unwrap().status, PlanStatus::Verified);
        assert!(
            w.accepted_angle().is_some(),
            "a verified run keeps the angle accepted"
        );
        // The next cycle is planned the same way, from verified.
        assert!(w.planning_inputs().is_ok());
    }

    #[test]
    fn a_failed_verification_aborts_and_withdraws_the_angle() {
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        w.begin_execution(&id, |_| ok()).unwrap();
        assert_eq!(
            w.finish(&id, &Verdict::failed("the camera saw the tag in 0 frames")),
            Some(PlanStatus::Aborted)
        );
        assert_eq!(w.phase(), Phase::Aborted);
        assert_eq!(w.abort_reason(), Some("the camera saw the tag in 0 frames"));
        assert!(w.accepted_angle().is_none());
        assert!(
            matches!(w.planning_inputs(), Err(Refused::Conflict(s)) if s.contains("no accepted angle"))
        );
        // Measuring again is allowed.
        assert!(w.recovery_inputs().is_ok());
    }

    #[test]
    fn every_step_refuses_out_of_its_phase() {
        let mut w = Workflow::new();
        assert!(w.confirm_joint(3, ok).is_err());
        assert!(w.accept(|_| ok()).is_err());
        assert!(w.recovery_inputs().is_err());
        assert!(w.planning_inputs().is_err());
        assert!(matches!(w.calibration_step(), Ok(CalibrationStep::Run)));
        assert!(w.reuse_calibration(|_| ok()).is_err());
        assert!(matches!(
            w.approve("plan-1", "h", |_| ok()),
            Err(Refused::NotFound(_))
        ));
        assert!(matches!(
            w.begin_execution("plan-1", |_| ok()),
            Err(Refused::NotFound(_))
        ));
        assert!(w
            .preview(w.epoch() + 1, |_| Ok::<_, Refused>(plan(true)))
            .is_err());
        // From a suspected fault: confirm only.
        w.stage_fault(FAULT, ok).unwrap();
        w.suspect(3);
        assert!(w.stage_fault(FAULT, ok).is_err());
        assert!(w.calibration_step().is_err());
        assert!(w.recovery_inputs().is_err());
        assert_eq!(w.phase(), Phase::FaultSuspected);
        // Confirmed without a calibration: reuse names who can fix it.
        w.confirm_joint(3, ok).unwrap();
        let e = w.calibration_step().unwrap_err();
        assert!(e.sentence().contains("clear the fault, calibrate"), "{e}");
        assert_eq!(w.phase(), Phase::JointConfirmed);
    }

    #[test]
    fn a_record_that_fails_changes_nothing() {
        let (mut w, id) = previewed(true);
        let before = (w.phase(), w.epoch());
        let failing = |_: &PlanRecord| Err(Refused::conflict("the audit could not be written"));
        assert!(w.approve(&id, "h", failing).is_err());
        assert_eq!((w.phase(), w.epoch()), before);
        assert_eq!(w.plan(&id).unwrap().status, PlanStatus::Previewed);
        let epoch = w.epoch();
        assert!(w
            .preview(epoch, |_| Err::<PlanRecord, _>(Refused::conflict(
                "disk full"
            )))
            .is_err());
        assert_eq!(w.current_plan(), Some(id.as_str()));
        assert!(w.plan("plan-2").is_none());
        // The next plan still gets plan-2: an id is given once it is stored.
        let id2 = w.preview(epoch, |_| Ok::<_, Refused>(plan(true))).unwrap();
        assert_eq!(id2, "plan-2");
        assert!(w.clear_fault(|| Err(Refused::conflict("no"))).is_err());
        assert_eq!(w.phase(), Phase::PlanPreviewed);
    }

    #[test]
    fn approval_needs_the_current_valid_plan_with_its_hash_and_epoch() {
        let (mut w, id) = previewed(false);
        let e = w.approve(&id, "h", |_| ok()).unwrap_err();
        assert!(e.sentence().contains("failed validation"), "{e}");
        let (mut w, id) = previewed(true);
        let e = w.approve(&id, "other", |_| ok()).unwrap_err();
        assert!(e.sentence().contains("content hash is h"), "{e}");
        // An e-stop makes every earlier plan stale.
        assert_eq!(w.estop("e-stop by t"), None);
        let e = w.approve(&id, "h", |_| ok()).unwrap_err();
        assert!(e.sentence().contains("is stale"), "{e}");
        // Approving twice: the second is not "the plan being previewed".
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        let e = w.approve(&id, "h", |_| ok()).unwrap_err();
        assert!(
            e.sentence().contains("is not the plan being previewed"),
            "{e}"
        );
    }

    #[test]
    fn withdraw_makes_it_a_preview_again_and_execute_then_refuses() {
        let (mut w, id) = previewed(true);
        assert!(
            w.withdraw(&id, |_| ok()).is_err(),
            "withdraw before approval"
        );
        w.approve(&id, "h", |_| ok()).unwrap();
        w.withdraw(&id, |_| ok()).unwrap();
        assert_eq!(w.phase(), Phase::PlanPreviewed);
        assert_eq!(w.plan(&id).unwrap().status, PlanStatus::Previewed);
        let e = w.begin_execution(&id, |_| ok()).unwrap_err();
        assert!(e.sentence().contains("is not approved"), "{e}");
    }

    #[test]
    fn the_estop_aborts_an_approved_or_executing_plan_once() {
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        w.begin_execution(&id, |_| ok()).unwrap();
        let epoch = w.epoch();
        assert_eq!(w.estop("e-stop by t").as_deref(), Some(id.as_str()));
        assert_eq!(w.phase(), Phase::Aborted);
        assert!(w.epoch() > epoch);
        // The cell's own stop and the verdict that follow change nothing more.
        assert!(!w.execution_stopped(&id, "the cell stopped the plan"));
        assert_eq!(w.finish(&id, &Verdict::failed("late")), None);
        assert_eq!(w.abort_reason(), Some("e-stop by t"));
        // Released: nothing moves, the state stays; a second e-stop aborts nothing.
        w.release(ok).unwrap();
        assert_eq!(w.phase(), Phase::Aborted);
        assert_eq!(w.estop("again"), None);
        // Planning again from where it stopped is allowed (the angle is still accepted).
        assert!(w.planning_inputs().is_ok());
    }

    #[test]
    fn the_cell_stopping_a_plan_aborts_it() {
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        w.begin_execution(&id, |_| ok()).unwrap();
        assert!(w.execution_stopped(&id, "the cell stopped the plan"));
        assert_eq!(w.phase(), Phase::Aborted);
        assert_eq!(w.plan(&id).unwrap().status, PlanStatus::Aborted);
    }

    #[test]
    fn a_fault_suspected_during_a_run_takes_over() {
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        assert!(w.suspect(5));
        assert_eq!(w.phase(), Phase::FaultSuspected);
        assert_eq!(w.suspected_joint(), Some(5));
        // Not from a phase where the joint is already being handled.
        let (mut w, _) = previewed(true);
        assert!(!w.suspect(5));
        assert_eq!(w.phase(), Phase::PlanPreviewed);
    }

    #[test]
    fn reset_and_clear_keep_the_calibration_and_drop_the_fault() {
        let (mut w, _) = previewed(true);
        w.clear_fault(ok).unwrap();
        assert_eq!(w.phase(), Phase::Normal);
        assert!(w.calibration().is_some());
        assert!(w.recovery().is_none() && w.current_plan().is_none() && w.staged_fault().is_none());
        let (mut w, id) = previewed(true);
        w.approve(&id, "h", |_| ok()).unwrap();
        assert!(w.reset_sim(ok).is_err(), "reset while approved");
        w.begin_execution(&id, |_| ok()).unwrap();
        assert!(w.clear_fault(ok).is_err(), "clear while executing");
    }

    #[test]
    fn restore_continues_the_plan_ids() {
        let mut w = Workflow::restore(41, Some(calibration()));
        assert_eq!(w.phase(), Phase::Normal);
        w.stage_fault(FAULT, ok).unwrap();
        w.suspect(3);
        w.confirm_joint(3, ok).unwrap();
        w.reuse_calibration(|_| ok()).unwrap();
        w.recovered(recovery(3), |_| ok()).unwrap();
        w.accept(|_| ok()).unwrap();
        let epoch = w.epoch();
        assert_eq!(
            w.preview(epoch, |_| Ok::<_, Refused>(plan(true))).unwrap(),
            "plan-42"
        );
    }

    #[test]
    fn a_recovery_of_another_joint_than_the_confirmed_one_is_refused() {
        let mut w = Workflow::restore(0, Some(calibration()));
        w.stage_fault(FAULT, ok).unwrap();
        w.suspect(3);
        w.confirm_joint(3, ok).unwrap();
        w.reuse_calibration(|_| ok()).unwrap();
        let e = w.recovered(recovery(2), |_| ok()).unwrap_err();
        assert!(e.sentence().contains("confirmed joint changed"), "{e}");
        assert_eq!(w.phase(), Phase::Calibrated);
    }
}
