//! The recovery workflow as a state machine: every phase change is a method here, with typed
//! input and result, and every refusal a [`Refused`] with a sentence. Handlers hold the
//! workflow's lock, call one method and answer; the methods that record something take the
//! recording as a closure, called after every check and before the change, so that a record that
//! cannot be written refuses the action and changes nothing.
//!
//! It knows nothing of HTTP, the database or the cell: unit tests drive it alone (below).

use std::collections::HashMap;

mod records;
pub use super::joint::{believed, JointNo};
pub use records::*;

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

#[derive(Debug)]
pub struct Workflow {
    phase: Phase,
    /// Bumped whenever the fault, the angle or the arm's state changes: plans from an older
    /// epoch are stale.
    epoch: u64,
    suspected_joint: Option<JointNo>,
    confirmed_joint: Option<JointNo>,
    calibration: Option<Calibration>,
    recovery: Option<Recovery>,
    plans: HashMap<String, PlanRecord>,
    current_plan: Option<String>,
    next_plan: u64,
    verification: Option<serde_json::Value>,
    abort_reason: Option<String>,
    /// A rough camera placement from a calibration run that did not pass its gates: the next
    /// run chooses its poses with it (better than one view's guess with the nominal mount).
    rough_hand_eye: Option<vlink_engine::handeye::HandEye>,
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
            rough_hand_eye: None,
        }
    }

    /// The rough placement a failed calibration run left (see the field).
    pub fn rough_hand_eye(&self) -> Option<vlink_engine::handeye::HandEye> {
        self.rough_hand_eye
    }

    /// Keeps a failed run's rough placement for the next run (a stored calibration drops it).
    pub fn keep_rough_hand_eye(&mut self, he: vlink_engine::handeye::HandEye) {
        self.rough_hand_eye = Some(he);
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
    pub fn suspected_joint(&self) -> Option<JointNo> {
        self.suspected_joint
    }
    pub fn confirmed_joint(&self) -> Option<JointNo> {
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
    /// The locked joint (1-based) and its accepted angle (rad), if a recovery is accepted.
    pub fn accepted_angle(&self) -> Option<(JointNo, f64)> {
        self.recovery
            .as_ref()
            .filter(|r| r.accepted)
            .map(|r| (r.joint, r.angle_rad))
    }

    /// What the pipeline takes the locked joint to be: the confirmed joint at its recovered
    /// angle (rad), once there is a recovery of it (accepted or not: the overlay and the page
    /// show it; plans need it accepted, [`Self::accepted_angle`]).
    pub fn belief_lock(&self) -> Option<(JointNo, f64)> {
        self.recovery
            .as_ref()
            .filter(|r| Some(r.joint) == self.confirmed_joint)
            .map(|r| (r.joint, r.angle_rad))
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

    /// At rest, or only previewing a calibration run (which a new fault or calibration drops).
    fn expect_at_rest(&self, what: &str) -> Result<(), Refused> {
        if self.phase == Phase::PlanPreviewed && self.previewing_calibration() {
            return Ok(());
        }
        self.expect(AT_REST, what)
    }

    /// Whether the current plan is a calibration run.
    pub fn previewing_calibration(&self) -> bool {
        self.current_plan
            .as_ref()
            .and_then(|id| self.plans.get(id))
            .is_some_and(|p| matches!(p.kind, PlanKind::Calibration { .. }))
    }

    /// Whether plan `id` is the one executing now (not ended by an e-stop or a stop first).
    fn executing(&self, id: &str) -> bool {
        self.phase == Phase::Executing
            && self.current_plan.as_deref() == Some(id)
            && self
                .plans
                .get(id)
                .is_some_and(|p| p.status == PlanStatus::Executing)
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

    /// A trainer stages a fault (normal, verified or aborted): back to normal, the arm told by
    /// the caller. (What was staged is the simulator's: the workflow never knows it.)
    pub fn stage_fault<E: From<Refused>>(
        &mut self,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect_at_rest("staging a fault")?;
        record()?;
        self.reset();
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
        Ok(())
    }

    // ---------- the cell's events ----------

    /// The cell saw commanded and encoder angles disagree on `joint`. Returns whether
    /// the workflow took it (it does from normal, verified, approved or executing).
    pub fn suspect(&mut self, joint: JointNo) -> bool {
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

    /// A technician reports joint `joint` faulty (a real arm's own controller found it): at rest,
    /// -> fault suspected, as when the cell suspects it.
    pub fn report_fault<E: From<Refused>>(
        &mut self,
        joint: JointNo,
        record: impl FnOnce() -> Result<(), E>,
    ) -> Result<(), E> {
        self.expect(AT_REST, "reporting a faulty joint")?;
        record()?;
        self.phase = Phase::FaultSuspected;
        self.suspected_joint = Some(joint);
        self.confirmed_joint = None;
        self.recovery = None;
        self.current_plan = None;
        self.abort_reason = None;
        self.verification = None;
        self.bump();
        Ok(())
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

    /// A technician confirms `joint` broken, while a fault is suspected.
    pub fn confirm_joint<E: From<Refused>>(
        &mut self,
        joint: JointNo,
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
        if self.phase == Phase::PlanPreviewed && self.previewing_calibration() {
            return Ok(CalibrationStep::Run);
        }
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
        self.expect_at_rest("storing a calibration")?;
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

    /// A calibration run may be planned now: the healthy arm at rest (no fault suspected or
    /// confirmed). Returns the epoch to plan it in.
    pub fn calibration_run_epoch(&self) -> Result<u64, Refused> {
        self.expect_at_rest("a calibration run")?;
        if let Some(j) = self.confirmed_joint.or(self.suspected_joint) {
            return Err(Refused::conflict(format!(
                "a calibration run needs the healthy arm, and joint {j} is faulty: the healthy arm's calibration is reused once the joint is confirmed"
            )));
        }
        Ok(self.epoch)
    }

    /// The calibration run `id` ended: its calibration (stored by `record`, the phase back to
    /// normal) or why there is none (aborted with that reason). Returns whether this ended it
    /// (not when an e-stop or a stop had ended it first).
    pub fn calibration_run_finished<E: From<Refused>>(
        &mut self,
        id: &str,
        outcome: Result<Calibration, String>,
        record: impl FnOnce(&Result<Calibration, String>) -> Result<(), E>,
    ) -> Result<bool, E> {
        if !self.executing(id) {
            return Ok(false);
        }
        record(&outcome)?;
        match outcome {
            Ok(c) => {
                self.calibration = Some(c);
                self.rough_hand_eye = None;
                self.phase = Phase::Normal;
                self.abort_reason = None;
                self.set_status(id, PlanStatus::Verified);
            }
            Err(reason) => {
                self.phase = Phase::Aborted;
                self.abort_reason = Some(reason);
                self.set_status(id, PlanStatus::Aborted);
            }
        }
        self.bump();
        Ok(true)
    }

    /// A look motion may be planned now: whenever a recovery may be made. Returns what it
    /// needs, the epoch to plan it in, and the locked joint's latest estimate (rad) with its
    /// interval's half-width, when there is one.
    #[allow(clippy::type_complexity)]
    pub fn look_inputs(&self) -> Result<(RecoveryInputs, u64, Option<(f64, f64)>), Refused> {
        let inputs = self.recovery_inputs()?;
        let estimate = self
            .recovery
            .as_ref()
            .filter(|r| r.joint == inputs.joint)
            .map(|r| (r.angle_rad, r.ci95_rad));
        Ok((inputs, self.epoch, estimate))
    }

    /// The look motion `id` ended: the recovery over every configuration seen (stored by
    /// `record`, the phase angle recovered) or why there is none (aborted with that reason).
    /// Returns whether this ended it (not when an e-stop or a stop had ended it first).
    pub fn look_finished<E: From<Refused>>(
        &mut self,
        id: &str,
        outcome: Result<Recovery, String>,
        record: impl FnOnce(&Result<Recovery, String>) -> Result<(), E>,
    ) -> Result<bool, E> {
        if !self.executing(id) {
            return Ok(false);
        }
        let outcome = match outcome {
            Ok(r) if self.confirmed_joint != Some(r.joint) => {
                Err("the confirmed joint changed during the look motion: recover again".into())
            }
            o => o,
        };
        record(&outcome)?;
        match outcome {
            Ok(r) => {
                self.recovery = Some(r);
                self.phase = Phase::AngleRecovered;
                self.abort_reason = None;
                self.set_status(id, PlanStatus::Verified);
            }
            Err(reason) => {
                self.phase = Phase::Aborted;
                self.abort_reason = Some(reason);
                self.set_status(id, PlanStatus::Aborted);
            }
        }
        self.bump();
        Ok(true)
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
    /// angle (a task) or none (the healthy arm's calibration run). Returns the plan and the
    /// locked joint (1-based) with its angle (rad), for the caller's check that the arm is where
    /// the plan starts.
    #[allow(clippy::type_complexity)]
    pub fn ready_to_execute(
        &self,
        id: &str,
    ) -> Result<(PlanRecord, Option<(JointNo, f64)>), Refused> {
        let p = self.approved_plan(id)?;
        self.refuse_stale(&p)?;
        let lock = match p.kind {
            PlanKind::Calibration { .. } => None,
            // The look keeps the joint where it was planned: the latest recovery, when newer,
            // made the plan stale already (a recovery bumps the epoch).
            PlanKind::Look {
                joint,
                estimate_rad,
                ..
            } => Some((joint, estimate_rad)),
            PlanKind::Task => Some(
                self.recovery
                    .as_ref()
                    .map(|r| (r.joint, r.angle_rad))
                    .ok_or_else(|| Refused::conflict("no accepted angle"))?,
            ),
        };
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
        // A new run: the last one's end is no longer the news.
        self.abort_reason = None;
        self.verification = None;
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

    /// The arm's driver is lost: a plan approved or executing is aborted with `reason` (its id
    /// returned), and every plan from before is stale (after the reconnection too).
    pub fn link_lost(&mut self, reason: &str) -> Option<String> {
        self.estop(reason)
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
mod tests;
