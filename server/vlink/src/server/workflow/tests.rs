//! The workflow driven alone: every allowed and refused transition.

use super::*;
use nalgebra::Isometry3;
use vlink_engine::camera::Intrinsics;
use vlink_engine::handeye::HandEye;

type R = Result<(), Refused>;

fn j(n: i64) -> JointNo {
    JointNo::new(n).expect("a joint")
}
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

fn recovery(joint: JointNo) -> Recovery {
    Recovery {
        joint,
        angle_rad: 50f64.to_radians(),
        ci95_rad: 0.1f64.to_radians(),
        frames_used: 30,
        ranking: Vec::new(),
        history: Vec::new(),
        accepted: false,
        configurations: 1,
    }
}

fn plan(ok: bool) -> PlanRecord {
    PlanRecord {
        id: String::new(),
        kind: PlanKind::Task,
        link_epoch: 1,
        hash: "h".into(),
        json: serde_json::Value::Null,
        ok,
        times: vec![0.0, 1.0],
        qs: vec![[0.0; 6]; 2],
        grips: Vec::new(),
        target_m: [0.0; 3],
        epoch: 0,
        status: PlanStatus::Previewed,
    }
}

/// To a previewed plan on joint 3: staged, suspected, confirmed, calibrated, recovered,
/// accepted, previewed.
fn previewed(valid: bool) -> (Workflow, String) {
    let mut w = Workflow::restore(0, Some(calibration()));
    w.stage_fault(ok).unwrap();
    assert!(w.suspect(j(3)));
    w.confirm_joint(j(3), ok).unwrap();
    w.reuse_calibration(|_| ok()).unwrap();
    w.recovered(recovery(j(3)), |_| ok()).unwrap();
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
    let (_, lock) = w.ready_to_execute(&id).unwrap();
    let (joint, angle) = lock.expect("a task plan has its lock");
    assert_eq!(joint, j(3));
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
    assert!(w.confirm_joint(j(3), ok).is_err());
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
    w.stage_fault(ok).unwrap();
    w.suspect(j(3));
    assert!(w.stage_fault(ok).is_err());
    assert!(w.calibration_step().is_err());
    assert!(w.recovery_inputs().is_err());
    assert_eq!(w.phase(), Phase::FaultSuspected);
    // Confirmed without a calibration: reuse names who can fix it.
    w.confirm_joint(j(3), ok).unwrap();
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
    // (A later run that the arm stops says its own reason, not the e-stop's: see below.)
    w.release(ok).unwrap();
    assert_eq!(w.phase(), Phase::Aborted);
    assert_eq!(w.estop("again"), None);
    // Planning again from where it stopped is allowed (the angle is still accepted).
    assert!(w.planning_inputs().is_ok());
}

#[test]
fn a_lost_driver_aborts_the_approved_plan_and_its_approval_does_not_survive() {
    let (mut w, id) = previewed(true);
    w.approve(&id, "h", |_| ok()).unwrap();
    let epoch = w.epoch();
    assert_eq!(
        w.link_lost("the arm's driver was lost: no joint state for 0.3 s")
            .as_deref(),
        Some(id.as_str())
    );
    assert_eq!(w.phase(), Phase::Aborted);
    assert_eq!(w.plan(&id).unwrap().status, PlanStatus::Aborted);
    assert!(w.epoch() > epoch);
    // Once the driver is back, the old plan cannot run or be approved again.
    assert!(w.ready_to_execute(&id).is_err());
    assert!(w.approve(&id, "h", |_| ok()).is_err());
    // A new plan from the current state can be made (the angle stays accepted).
    assert!(w.planning_inputs().is_ok());
}

#[test]
fn a_run_after_an_abort_says_its_own_reason() {
    let (mut w, id) = previewed(true);
    w.approve(&id, "h", |_| ok()).unwrap();
    w.begin_execution(&id, |_| ok()).unwrap();
    w.estop("e-stop by t");
    w.release(ok).unwrap();
    let epoch = w.planning_inputs().unwrap().epoch;
    let id2 = w.preview(epoch, |_| Ok::<_, Refused>(plan(true))).unwrap();
    w.approve(&id2, "h", |_| ok()).unwrap();
    w.begin_execution(&id2, |_| ok()).unwrap();
    assert_eq!(w.abort_reason(), None);
    assert!(w.execution_stopped(&id2, "the driver rejected the goal"));
    assert_eq!(w.abort_reason(), Some("the driver rejected the goal"));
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
    assert!(w.suspect(j(5)));
    assert_eq!(w.phase(), Phase::FaultSuspected);
    assert_eq!(w.suspected_joint(), Some(j(5)));
    // Not from a phase where the joint is already being handled.
    let (mut w, _) = previewed(true);
    assert!(!w.suspect(j(5)));
    assert_eq!(w.phase(), Phase::PlanPreviewed);
}

#[test]
fn reset_and_clear_keep_the_calibration_and_drop_the_fault() {
    let (mut w, _) = previewed(true);
    w.clear_fault(ok).unwrap();
    assert_eq!(w.phase(), Phase::Normal);
    assert!(w.calibration().is_some());
    assert!(w.recovery().is_none() && w.current_plan().is_none());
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
    w.stage_fault(ok).unwrap();
    w.suspect(j(3));
    w.confirm_joint(j(3), ok).unwrap();
    w.reuse_calibration(|_| ok()).unwrap();
    w.recovered(recovery(j(3)), |_| ok()).unwrap();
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
    w.stage_fault(ok).unwrap();
    w.suspect(j(3));
    w.confirm_joint(j(3), ok).unwrap();
    w.reuse_calibration(|_| ok()).unwrap();
    let e = w.recovered(recovery(j(2)), |_| ok()).unwrap_err();
    assert!(e.sentence().contains("confirmed joint changed"), "{e}");
    assert_eq!(w.phase(), Phase::Calibrated);
}

#[test]
fn joint_numbers_are_one_based_with_one_conversion_to_the_engine() {
    assert_eq!(JointNo::new(0), None);
    assert_eq!(JointNo::new(7), None);
    assert_eq!(JointNo::new(-1), None);
    let three = j(3);
    assert_eq!((three.get(), three.index()), (3, 2));
    assert_eq!(JointNo::from_index(2), Some(three));
    assert_eq!(JointNo::from_index(6), None);
    assert_eq!(serde_json::to_value(three).unwrap(), serde_json::json!(3));
    assert_eq!(three.to_string(), "3");
}

#[test]
fn the_arm_is_believed_at_the_recovered_angle_of_the_confirmed_joint() {
    let mut w = Workflow::restore(0, Some(calibration()));
    w.stage_fault(ok).unwrap();
    w.suspect(j(3));
    w.confirm_joint(j(3), ok).unwrap();
    assert_eq!(
        w.belief_lock(),
        None,
        "no recovery yet: the readings are believed"
    );
    w.reuse_calibration(|_| ok()).unwrap();
    w.recovered(recovery(j(3)), |_| ok()).unwrap();
    let (joint, angle) = w.belief_lock().expect("a recovery");
    assert_eq!(joint, j(3));
    assert!((angle - 50f64.to_radians()).abs() < 1e-12);
    assert!(w.accepted_angle().is_none(), "believed is not accepted");
    let reading = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let q = believed(&reading, w.belief_lock());
    assert_eq!(q[2], angle);
    assert_eq!([q[0], q[1], q[3], q[4], q[5]], [0.1, 0.2, 0.4, 0.5, 0.6]);
    assert_eq!(believed(&reading, None), reading);
}
