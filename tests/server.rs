//! Black-box tests of `vlink serve`: the real binary on a random port, real HTTP and WebSocket
//! clients, a real SQLite file.

mod common;

use common::serve::{
    add_user, approve, approve_and_execute, confirm_and_recover, lock_until_suspected, scratch,
    setup, start, start_with, users, Client, BIN,
};
use futures_util::StreamExt;
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// One server at a time: each runs a camera at 30 fps, and a 2-core machine running six of them
/// starves the camera that verifies an execution.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Waits for the execution's end and checks the camera verified it: the tag where the model
/// puts it, the tool through the virtual link where the model does, the arm on the plan's last
/// waypoint and the tool on its target.
async fn expect_verified(tech: &Client) {
    let end = tech.wait_phase(&["verified", "aborted"], 60).await;
    let st = tech.get("/api/state").await.1;
    assert_eq!(end, "verified", "{st}");
    let ver = &st["workflow"]["verification"];
    assert!(ver["reprojection_px"].as_f64().expect("px") < 3.0, "{ver}");
    assert!(
        ver["tool_vs_model_mm"].as_f64().expect("mm") <= 10.0,
        "{ver}"
    );
    assert!(
        ver["end_joint_error_deg"].as_f64().expect("deg") < 0.115,
        "{ver}"
    );
    assert!(ver["end_error_mm"].as_f64().expect("mm") <= 1.0, "{ver}");
    eprintln!("verification: {ver}");
}

/// Accepts the recovered angle, plans the paper's A to B at full speed (it must validate),
/// approves it and starts it.
async fn accept_and_run_a_to_b(tech: &Client) {
    let (s, v) = tech.post("/api/recovery/accept", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let (s, plan) = tech
        .post(
            "/api/plans",
            json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.25, 0.02], "speed_scale": 1.0}),
        )
        .await;
    assert_eq!(s, 201, "{plan}");
    assert_eq!(plan["ok"], true, "{}", plan["plans"]["adapted"]["report"]);
    approve_and_execute(tech, &plan).await;
}

fn assert_error(status: u16, body: &Value, want_status: u16, needle: &str) {
    assert_eq!(status, want_status, "{body}");
    assert!(body["error"].is_string(), "{body}");
    assert!(
        body["detail"].as_str().unwrap_or("").contains(needle),
        "{body} should mention {needle:?}"
    );
}

/// The whole workflow: calibrate the healthy arm, lock a joint, detect, confirm, reuse the
/// calibration, recover, accept, plan, approve, execute, verify.
async fn drive_to_preview(
    tech: &Client,
    train: &Client,
    joint: i64,
    angle: f64,
) -> (String, String, Value) {
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    lock_until_suspected(tech, train, joint, angle).await;
    let st = tech.get("/api/state").await.1;
    assert_eq!(st["workflow"]["suspected_joint"], joint, "{st}");
    let rec = confirm_and_recover(tech, joint, angle).await;
    assert_eq!(rec["ranking"][0]["joint"], joint);
    // The convergence (the paper's Fig. 4): more frames each step, ending at the estimate.
    let history = rec["history"].as_array().expect("history");
    assert!(history.len() >= 5, "{rec}");
    assert!(history
        .windows(2)
        .all(|w| w[0]["frames"].as_u64() < w[1]["frames"].as_u64()));
    let last = history.last().expect("last");
    assert_eq!(last["frames"], rec["frames_used"]);
    assert!(
        (last["angle_deg"].as_f64().expect("a") - rec["angle_deg"].as_f64().expect("b")).abs()
            < 1e-9
    );
    let (s, v) = tech.post("/api/recovery/accept", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let (s, plan) = tech
        .post("/api/plans", json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.50, 0.03], "speed_scale": 1.0}))
        .await;
    assert_eq!(s, 201, "{plan}");
    (
        plan["id"].as_str().expect("id").to_string(),
        plan["hash"].as_str().expect("hash").to_string(),
        plan,
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_workflow_from_fault_to_verified_execution() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("flow");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let view = Client::login(&server.base, "view").await;
    assert_eq!(tech.phase().await, "normal");
    let (id, hash, plan) = drive_to_preview(&tech, &train, 4, 200.0).await;
    assert_eq!(plan["ok"], true, "{}", plan["plans"]["adapted"]["report"]);
    assert_eq!(plan["plans"]["unadapted"]["ok"], false);
    // Refusals before approval.
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/execute"), json!({}))
        .await;
    assert_error(s, &v, 409, "not approved");
    let (s, v) = view
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": hash}))
        .await;
    assert_error(s, &v, 403, "technician");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": "0000"}))
        .await;
    assert_error(s, &v, 409, "hash");
    let (s, v) = tech
        .post("/api/plans/plan-999/approve", json!({"hash": hash}))
        .await;
    assert_error(s, &v, 404, "plan-999");
    // An approval can be withdrawn (by a technician, audited): the plan is previewed again and
    // cannot be executed until approved again.
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": hash}))
        .await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = view
        .post(&format!("/api/plans/{id}/withdraw"), json!({}))
        .await;
    assert_error(s, &v, 403, "withdrawing");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/withdraw"), json!({}))
        .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.phase().await, "plan_previewed");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/withdraw"), json!({}))
        .await;
    assert_error(s, &v, 409, "not approved");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/execute"), json!({}))
        .await;
    assert_error(s, &v, 409, "not approved");
    let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
    assert_eq!((s, p["status"].as_str()), (200, Some("previewed")), "{p}");
    let audit = tech.get("/api/audit").await.1;
    assert_eq!(
        audit["entries"][0]["action"], "plan_approval_withdrawn",
        "{audit}"
    );
    // Approve what was seen, execute, and the camera verifies.
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": hash}))
        .await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/execute"), json!({}))
        .await;
    assert_eq!(s, 200, "{v}");
    expect_verified(&tech).await;
    // The recovery's frames come out as a bundle that `vlink recover` reproduces off-line.
    let rec = tech.get("/api/recovery").await.1;
    let recording = tech.get("/api/audit").await.1["entries"]
        .as_array()
        .expect("entries")
        .iter()
        .find(|e| e["action"] == "angle_recovered")
        .and_then(|e| e["detail"].as_str())
        .and_then(|d| d.split('(').nth(1))
        .map(|d| d.trim_end_matches(')').to_string())
        .expect("recording id in the audit");
    let tarball = reqwest::Client::new()
        .get(format!("{}/api/recordings/{recording}", server.base))
        .bearer_auth(&tech.token)
        .send()
        .await
        .expect("download");
    assert_eq!(tarball.status(), 200);
    let bytes = tarball.bytes().await.expect("bytes");
    let out = server.data.join("export");
    tar::Archive::new(&bytes[..]).unpack(&out).expect("untar");
    let offline = Command::new(BIN)
        .args([
            "recover",
            &out.join(&recording).to_string_lossy(),
            "--joint",
            "4",
            "--json",
        ])
        .output()
        .expect("vlink recover");
    assert!(
        offline.status.success(),
        "{}",
        String::from_utf8_lossy(&offline.stderr)
    );
    let v: Value = serde_json::from_slice(&offline.stdout).expect("json");
    let d = ((v["angle_deg"].as_f64().expect("angle") - rec["angle_deg"].as_f64().expect("angle")
        + 540.0)
        .rem_euclid(360.0)
        - 180.0)
        .abs();
    assert!(
        d < 0.05,
        "off-line {} vs server {}",
        v["angle_deg"],
        rec["angle_deg"]
    );
    let (s, v) = tech.get("/api/recordings/rec-999").await;
    assert_error(s, &v, 404, "rec-999");
    let (s, v) = tech.get("/api/recordings/..%2Fetc").await;
    assert_eq!(s, 400, "{v}");
    // Everything is in the audit log, with who and the plan hash.
    let audit = tech.get("/api/audit").await.1;
    let actions: Vec<&str> = audit["entries"]
        .as_array()
        .expect("entries")
        .iter()
        .map(|e| e["action"].as_str().unwrap_or(""))
        .collect();
    for a in [
        "calibrated",
        "fault_staged",
        "fault_suspected",
        "joint_confirmed",
        "calibration_reused",
        "angle_recovered",
        "angle_accepted",
        "plan_previewed",
        "plan_approved",
        "plan_executing",
        "verified",
    ] {
        assert!(actions.contains(&a), "{a} missing from {actions:?}");
    }
    let approved = audit["entries"]
        .as_array()
        .expect("entries")
        .iter()
        .find(|e| e["action"] == "plan_approved")
        .expect("approval");
    assert_eq!(approved["user"], "tech");
    assert_eq!(approved["plan_hash"], hash.as_str());
    // The line's next cycle: planned again from where the arm stands, on the same angle, back to
    // the pick point, without a new recovery.
    let (s, next) = tech
        .post(
            "/api/plans",
            json!({"task": "point_to_point", "target_m": [0.16, -0.25, 0.12], "speed_scale": 1.0}),
        )
        .await;
    assert_eq!(s, 201, "{next}");
    assert_eq!(tech.phase().await, "plan_previewed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_papers_case_fails_closed_and_a_place_beyond_reach_gets_the_nearest_that_validates() {
    // The paper's Fig. 6: joint 3 stuck at 50 deg, pick at A, place at C. With the elbow fixed
    // there C is out of reach and the tool cannot point down above it (docs/KINEMATICS.md): the
    // plan fails closed, cannot be approved, and no place within 5 cm is offered.
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("paper");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let (id, hash, plan) = drive_to_preview(&tech, &train, 3, 50.0).await;
    assert_eq!(plan["ok"], false);
    let reason = plan["plans"]["adapted"]["report"]["reasons"][0]
        .as_str()
        .unwrap_or("");
    assert!(reason.contains("the place point"), "{reason}");
    assert!(plan["offer"].is_null(), "{plan}");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": hash}))
        .await;
    assert_error(s, &v, 409, "failed validation");

    // Joint 4 stuck at 200 deg, and a place at the far edge of the table, just beyond the locked
    // arm's reach: refused, with the nearest place that validates (toward the base, at the same
    // height), which the technician previews, approves and runs to verified.
    let (s, v) = train.delete("/api/faults").await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.wait_phase(&["normal"], 10).await, "normal");
    let (_, _, plan) = drive_to_preview(&tech, &train, 4, 200.0).await;
    assert_eq!(plan["ok"], true, "{}", plan["plans"]["adapted"]["report"]);
    let asked = [-0.23, -0.73, 0.03];
    let (s, far) = tech
        .post(
            "/api/plans",
            json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": asked, "speed_scale": 0.5}),
        )
        .await;
    assert_eq!(s, 201, "{far}");
    assert_eq!(far["ok"], false, "{}", far["plans"]["adapted"]["report"]);
    let offer = &far["offer"];
    assert_eq!(offer["task"], "pick_and_place", "{far}");
    assert_eq!(offer["direction"], "toward_base");
    assert_eq!(offer["pick_m"], json!([0.16, -0.25, 0.02]));
    assert_eq!(offer["speed_scale"], 0.5, "the refused plan's speed");
    let moved = offer["moved_mm"].as_f64().expect("moved_mm");
    assert!(moved > 2.9 && moved < 30.0, "{offer}");
    let place: Vec<f64> = offer["place_m"]
        .as_array()
        .expect("place_m")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    assert!(
        (place[2] - asked[2]).abs() < 1e-9,
        "at the asked height: {offer}"
    );
    assert!(
        (asked[0].hypot(asked[1]) - place[0].hypot(place[1]) - moved * 1e-3).abs() < 2e-4,
        "straight toward the base's axis: {offer}"
    );
    assert!(offer["detail"].as_str().unwrap_or("").contains("toward"));
    // The stored preview carries the offer too; nothing was planned or approved by itself.
    let far_id = far["id"].as_str().expect("id");
    let stored = tech.get(&format!("/api/plans/{far_id}")).await.1;
    assert_eq!(stored["plans"]["offer"], *offer);
    assert_eq!(tech.phase().await, "plan_previewed");
    let (s, near) = tech
        .post(
            "/api/plans",
            json!({"task": "pick_and_place", "pick_m": offer["pick_m"], "place_m": offer["place_m"], "speed_scale": offer["speed_scale"]}),
        )
        .await;
    assert_eq!(s, 201, "{near}");
    assert_eq!(near["ok"], true, "{}", near["plans"]["adapted"]["report"]);
    assert!(near["offer"].is_null());
    let report = &near["plans"]["adapted"]["report"];
    assert!(report["task_position_error_mm"].as_f64().expect("mm") <= 1.0);
    // The refused plan stays refused; the new one goes through.
    let (s, v) = approve(&tech, &far).await;
    assert_eq!(s, 409, "{v}");
    approve_and_execute(&tech, &near).await;
    expect_verified(&tech).await;
    // An e-stop after the preview makes any plan stale: preview again before approving.
    let (s, plan) = tech
        .post(
            "/api/plans",
            json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1]}),
        )
        .await;
    assert_eq!(s, 201, "{plan}");
    let (s, _) = tech.post("/api/estop", json!({})).await;
    assert_eq!(s, 200);
    let (s, v) = approve(&tech, &plan).await;
    assert_error(s, &v, 409, "stale");
}

/// The recovery's look motion and the paper's acceptance case: joint 3 locked at 50 deg, the
/// angle recovered where the arm stopped, then over a look motion of the healthy joints
/// (previewed, approved by its hash, executed like any plan: the locked joint never commanded
/// to move), accepted, and pick at A, place at B through to verified.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_papers_fault_recovered_over_a_look_motion_then_a_to_b_verified() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("look");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    // No look before there is a confirmed joint and a calibration.
    let (s, v) = tech.post("/api/recovery/look", json!({})).await;
    assert_error(s, &v, 409, "recovering the angle");
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    lock_until_suspected(&tech, &train, 3, 50.0).await;
    let at_rest = confirm_and_recover(&tech, 3, 50.0).await;
    // Where it stopped (the frames may include the last of the stop).
    let at_rest_views = at_rest["configurations"].as_u64().expect("configurations");
    // Absurd asks and the wrong role.
    for (body, needle) in [
        (json!({"poses": 0}), "poses"),
        (json!({"poses": 9}), "poses"),
        (json!({"reach_deg": 90}), "reach_deg"),
        (json!({"hold_secs": -1}), "hold_secs"),
        (json!({"speed_scale": "fast"}), "speed_scale"),
        (json!({"joint": 2}), "unknown field"),
    ] {
        let (s, v) = tech.post("/api/recovery/look", body.clone()).await;
        assert_error(s, &v, 400, needle);
    }
    let (s, v) = train.post("/api/recovery/look", json!({})).await;
    assert_error(s, &v, 403, "");
    // The look: the start and 3 more configurations, joint 3 held at the estimate throughout.
    let (s, look) = tech.post("/api/recovery/look", json!({})).await;
    assert_eq!(s, 201, "{look}");
    let p = &look["plans"];
    assert_eq!(p["kind"], "look", "{p}");
    assert_eq!(look["ok"], true, "{}", p["adapted"]["report"]);
    assert_eq!(p["poses_deg"].as_array().map(Vec::len), Some(4), "{p}");
    let planned_with = p["planned_with_deg"].as_f64().expect("planned_with_deg");
    assert!(
        (planned_with - at_rest["angle_deg"].as_f64().expect("angle")).abs() < 1e-9,
        "{p}"
    );
    let waypoints = p["adapted"]["waypoints"].as_array().expect("waypoints");
    for w in waypoints {
        let q3 = w["q_deg"][2].as_f64().expect("q");
        assert!(
            (q3 - planned_with).abs() < 1e-9,
            "joint 3 commanded to {q3}"
        );
    }
    let first = &waypoints[0]["q_deg"];
    let last = &waypoints[waypoints.len() - 1]["q_deg"];
    assert_eq!(first, last, "the look ends where it started");
    approve_and_execute(&tech, &look).await;
    assert_eq!(
        tech.wait_phase(&["angle_recovered", "aborted"], 90).await,
        "angle_recovered",
        "{}",
        tech.get("/api/state").await.1
    );
    let (s, rec) = tech.get("/api/recovery").await;
    assert_eq!(s, 200, "{rec}");
    let views = rec["configurations"].as_u64().expect("configurations");
    assert_eq!(views, 4, "the start and 3 more: {rec}");
    assert!(views > at_rest_views, "{rec}");
    let err = (rec["angle_deg"].as_f64().expect("angle") - 50.0).abs();
    let ci = rec["ci95_deg"].as_f64().expect("ci");
    assert!(err < 0.15, "{rec}");
    // A 95 % interval misses 1 time in 20: twice it, about 1 in 10^5 for an honest one.
    assert!(
        err <= 2.0 * ci,
        "error {err} deg against an interval of +-{ci}: {rec}"
    );
    assert_eq!(rec["look_advised"], false, "{rec}");
    let (s, plan) = tech
        .get(&format!("/api/plans/{}", look["id"].as_str().expect("id")))
        .await;
    assert_eq!(s, 200, "{plan}");
    assert_eq!(plan["status"], "verified", "{plan}");
    let audit = tech.get("/api/audit").await.1.to_string();
    assert!(
        audit.contains("look_previewed") && audit.contains("look_done"),
        "{audit}"
    );
    // Accepted, A to B, verified.
    accept_and_run_a_to_b(&tech).await;
    // The fingers close at A while the arm carries the part, and open at B.
    let mut closed = false;
    for _ in 0..600 {
        let st = tech.get("/api/state").await.1;
        closed |= st["joints"]["fingers_closed_pct"].as_f64() == Some(100.0);
        if st["workflow"]["phase"] != "executing" {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert!(closed, "the fingers never closed");
    expect_verified(&tech).await;
    let st = tech.get("/api/state").await.1;
    assert_eq!(st["joints"]["fingers_closed_pct"], 0.0, "{}", st["joints"]);
    // The grip and the release: the arm held still at each (frames at rest there: the plan's
    // 0.5 s gripper hold, a few of this cell's frames); this simulated camera does not see the
    // tag there, and the verification says so.
    let grips = st["workflow"]["verification"]["grips"]
        .as_array()
        .expect("grips")
        .clone();
    let at: Vec<&str> = grips.iter().filter_map(|g| g["at"].as_str()).collect();
    assert_eq!(at, ["grip", "release"], "{grips:?}");
    for g in &grips {
        assert!(g["frames_at_rest"].as_u64().expect("n") >= 2, "{g}");
        assert!(g["camera_error_mm"].is_null(), "{g}");
    }
    assert_eq!(st["workflow"]["verification"]["grips_seen"], 0);
}

/// The front layout (`--sim-layout front`): the camera on a stand in front of the arm, the tag
/// on the side of the hand. The paper's fault, A to B, verified, and this time the camera sees
/// the tag at the grip and the release: the tool within 10 mm of the pick and place points by the
/// camera, not only by the encoders and the model.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_the_front_layout_the_grip_and_release_are_verified_by_the_camera() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("front");
    let server = start_with(&data, &["--time-scale", "5", "--sim-layout", "front"]);
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    lock_until_suspected(&tech, &train, 3, 50.0).await;
    confirm_and_recover(&tech, 3, 50.0).await;
    accept_and_run_a_to_b(&tech).await;
    expect_verified(&tech).await;
    let st = tech.get("/api/state").await.1;
    let ver = &st["workflow"]["verification"];
    assert_eq!(ver["grips_seen"], 2, "{ver}");
    let grips = ver["grips"].as_array().expect("grips");
    for (g, at) in grips.iter().zip(["grip", "release"]) {
        assert_eq!(g["at"], at, "{g}");
        let mm = g["camera_error_mm"]
            .as_f64()
            .unwrap_or_else(|| panic!("{g}"));
        assert!(
            mm <= 10.0,
            "{at}: the tool {mm} mm from its point by the camera: {g}"
        );
        eprintln!("{at}: {g}");
    }
    // The layout is the simulated camera's: with another camera it is refused at the start.
    let out = Command::new(BIN)
        .args(["serve", "--camera", "device:0", "--sim-layout", "front"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--sim-layout is the simulated camera's"),
        "{err}"
    );
    let out = Command::new(BIN)
        .args(["serve", "--sim-layout", "sideways"])
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown simulated cell layout \"sideways\""),
        "{err}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_halts_a_running_plan_for_any_role_and_stale_plans_are_refused() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("estop");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let view = Client::login(&server.base, "view").await;
    let (id, hash, _) = drive_to_preview(&tech, &train, 4, 200.0).await;
    // A second preview makes the first one not current.
    let (s, second) = tech
        .post(
            "/api/plans",
            json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": 0.05}),
        )
        .await;
    assert_eq!(s, 201, "{second}");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/approve"), json!({"hash": hash}))
        .await;
    assert_error(s, &v, 409, "not the plan being previewed");
    let id2 = second["id"].as_str().expect("id");
    approve_and_execute(&tech, &second).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    // The viewer can stop it.
    assert_eq!(tech.phase().await, "executing");
    let (s, v) = view.post("/api/estop", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["estopped"], true);
    assert_eq!(tech.wait_phase(&["aborted"], 5).await, "aborted");
    let st = tech.get("/api/state").await.1;
    assert_eq!(st["joints"]["estopped"], true);
    let q1 = st["joints"]["q_cmd_deg"].clone();
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(
        tech.get("/api/state").await.1["joints"]["q_cmd_deg"],
        q1,
        "the arm holds"
    );
    // Executing again is refused.
    let (s, v) = tech
        .post(&format!("/api/plans/{id2}/execute"), json!({}))
        .await;
    assert_error(s, &v, 409, "not approved");
    // Planning while the arm is e-stopped is refused; only a technician releases the e-stop,
    // and releasing moves nothing.
    let again =
        json!({"task": "point_to_point", "target_m": [0.16, -0.25, 0.12], "speed_scale": 1.0});
    let (s, v) = tech.post("/api/plans", again.clone()).await;
    assert_error(s, &v, 409, "release the e-stop");
    let (s, v) = view.post("/api/estop/release", json!({})).await;
    assert_error(s, &v, 403, "releasing");
    let (s, v) = tech.post("/api/estop/release", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["estopped"], false);
    let (s, v) = tech.post("/api/estop/release", json!({})).await;
    assert_error(s, &v, 409, "not e-stopped");
    tokio::time::sleep(Duration::from_millis(200)).await;
    let st = tech.get("/api/state").await.1;
    assert_eq!(st["joints"]["q_cmd_deg"], q1, "releasing moved the arm");
    assert_eq!(st["workflow"]["phase"], "aborted");
    // Then the technician plans from where the arm stopped, and it runs to the end.
    let (s, p3) = tech.post("/api/plans", again).await;
    assert_eq!(s, 201, "{p3}");
    approve_and_execute(&tech, &p3).await;
    let end = tech.wait_phase(&["verified", "aborted"], 60).await;
    assert!(end == "verified" || end == "aborted", "{end}");
    assert_ne!(
        tech.get("/api/state").await.1["joints"]["q_cmd_deg"],
        q1,
        "the new plan moved the arm"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_and_roles_get_clear_4xx() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("bad");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let view = Client::login(&server.base, "view").await;
    let http = reqwest::Client::new();
    let b = &server.base;
    // No session, wrong password, malformed JSON, oversized bodies.
    let r = http.get(format!("{b}/api/state")).send().await.expect("r");
    assert_eq!(r.status(), 401);
    let r = http
        .post(format!("{b}/api/session"))
        .json(&json!({"user": "tech", "password": "nope"}))
        .send()
        .await
        .expect("r");
    assert_eq!(r.status(), 401);
    let r = http
        .post(format!("{b}/api/session"))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .expect("r");
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.expect("json");
    assert_eq!(v["error"], "malformed_json");
    let big = "x".repeat(100_000);
    let r = http
        .post(format!("{b}/api/session"))
        .header("content-type", "application/json")
        .body(format!("{{\"user\": \"{big}\", \"password\": \"p\"}}"))
        .send()
        .await
        .expect("r");
    assert_eq!(r.status(), 413);
    // Wrong types, unknown joints, angles outside the limits, NaN, unknown fields.
    let (s, v) = train
        .post("/api/faults", json!({"joint": "three", "kind": "locked"}))
        .await;
    assert_error(s, &v, 400, "joint");
    let (s, v) = train
        .post(
            "/api/faults",
            json!({"joint": 9, "kind": "locked", "angle_deg": 10}),
        )
        .await;
    assert_error(s, &v, 400, "unknown joint 9");
    let (s, v) = train
        .post(
            "/api/faults",
            json!({"joint": 2, "kind": "locked", "angle_deg": 10}),
        )
        .await;
    assert_error(s, &v, 400, "outside its limits");
    let r = http
        .post(format!("{b}/api/faults"))
        .bearer_auth(&train.token)
        .header("content-type", "application/json")
        .body(r#"{"joint": 4, "kind": "locked", "angle_deg": 1e999}"#)
        .send()
        .await
        .expect("r");
    assert_eq!(r.status(), 400, "an infinite number is refused");
    let (s, v) = train
        .post("/api/faults", json!({"joint": 2, "kind": "melted"}))
        .await;
    assert_error(s, &v, 400, "melted");
    let (s, v) = train
        .post(
            "/api/faults",
            json!({"joint": 2, "kind": "locked", "angle_deg": 100, "extra": 1}),
        )
        .await;
    assert_error(s, &v, 400, "extra");
    let (s, v) = tech
        .post(
            "/api/plans",
            json!({"task": "pick_and_place", "pick_m": [0.1, 0.2], "place_m": [0, 0, 0]}),
        )
        .await;
    assert_error(s, &v, 400, "pick_m");
    // Roles.
    let (s, v) = view
        .post(
            "/api/faults",
            json!({"joint": 4, "kind": "locked", "angle_deg": 30}),
        )
        .await;
    assert_error(s, &v, 403, "trainer");
    let (s, v) = tech
        .post(
            "/api/faults",
            json!({"joint": 4, "kind": "locked", "angle_deg": 30}),
        )
        .await;
    assert_error(s, &v, 403, "trainer");
    let (s, v) = view.post("/api/calibration/hand-eye", json!({})).await;
    assert_error(s, &v, 403, "technician");
    // Out of order.
    let (s, v) = tech.post("/api/fault/confirm", json!({"joint": 4})).await;
    assert_error(s, &v, 409, "not possible in state Normal");
    let (s, v) = tech.post("/api/recovery/accept", json!({})).await;
    assert_error(s, &v, 409, "not possible");
    let (s, v) = tech.get("/api/plans/nope").await;
    assert_error(s, &v, 404, "nope");
    let (s, v) = tech.get("/api/no/such/thing").await;
    assert_error(s, &v, 404, "no such endpoint");
    // The server still serves, and logging out ends the session.
    assert_eq!(tech.get("/api/health").await.0, 200);
    let (s, _) = tech
        .call(reqwest::Method::DELETE, "/api/session", None)
        .await;
    assert_eq!(s, 204);
    assert_eq!(tech.get("/api/state").await.0, 401);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websockets_stream_state_and_camera_and_check_origin() {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Message;
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("ws");
    let tech = Client::login(&server.base, "tech").await;
    let ws_base = server.base.replacen("http://", "ws://", 1);
    // Without a token: refused.
    assert!(
        tokio_tungstenite::connect_async(format!("{ws_base}/ws/state"))
            .await
            .is_err()
    );
    // From another Origin: refused.
    let mut rq = format!("{ws_base}/ws/state?token={}", tech.token)
        .into_client_request()
        .expect("request");
    rq.headers_mut()
        .insert("origin", "http://evil.example".parse().expect("header"));
    assert!(tokio_tungstenite::connect_async(rq).await.is_err());
    // State at 20 Hz or more.
    let (mut ws, _) =
        tokio_tungstenite::connect_async(format!("{ws_base}/ws/state?token={}", tech.token))
            .await
            .expect("state socket");
    let start = Instant::now();
    let mut n = 0;
    while n < 20 {
        if let Message::Text(t) = ws.next().await.expect("message").expect("ok") {
            let v: Value = serde_json::from_str(&t).expect("json");
            assert_eq!(
                v["joints"]["q_measured_deg"]
                    .as_array()
                    .expect("joints")
                    .len(),
                6
            );
            n += 1;
        }
    }
    let rate = n as f64 / start.elapsed().as_secs_f64();
    assert!(rate >= 20.0, "{rate} Hz");
    // Camera: overlay then JPEG, frames that change.
    let (mut cam, _) =
        tokio_tungstenite::connect_async(format!("{ws_base}/ws/camera?token={}", tech.token))
            .await
            .expect("camera socket");
    let mut jpegs = Vec::new();
    let mut overlays = 0;
    while jpegs.len() < 3 {
        match cam.next().await.expect("message").expect("ok") {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(&t).expect("overlay");
                assert_eq!(v["width"], 640);
                overlays += 1;
            }
            Message::Binary(b) => {
                assert_eq!(&b[..2], &[0xFF, 0xD8], "a JPEG");
                jpegs.push(b);
            }
            _ => {}
        }
    }
    assert!(overlays >= 3);
    assert_ne!(jpegs[0], jpegs[2], "frames change (noise at least)");
    // A client that never reads does not slow the state stream of another.
    let (_stalled, _) =
        tokio_tungstenite::connect_async(format!("{ws_base}/ws/camera?token={}", tech.token))
            .await
            .expect("stalled socket");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let start = Instant::now();
    let mut n = 0;
    while n < 20 {
        if let Message::Text(_) = ws.next().await.expect("message").expect("ok") {
            n += 1;
        }
    }
    assert!(
        start.elapsed() < Duration::from_secs(3),
        "{:?}",
        start.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_mid_execution_restarts_stopped_with_history() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("kill");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let (_, _, _) = (
        train
            .post(
                "/api/faults",
                json!({"joint": 4, "kind": "locked", "angle_deg": 200}),
            )
            .await,
        (),
        (),
    );
    assert_eq!(
        tech.wait_phase(&["fault_suspected"], 10).await,
        "fault_suspected"
    );
    tech.post("/api/fault/confirm", json!({"joint": 4})).await;
    tech.post("/api/calibration/hand-eye", json!({})).await;
    tech.post("/api/recovery", json!({})).await;
    tech.post("/api/recovery/accept", json!({})).await;
    let (_, plan) = tech.post("/api/plans", json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.50, 0.03], "speed_scale": 0.1})).await;
    let id = plan["id"].as_str().expect("id").to_string();
    approve(&tech, &plan).await;
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/execute"), json!({}))
        .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.phase().await, "executing");
    // kill -9
    let data = server.data.clone();
    let mut server = server;
    server.child.kill().expect("kill");
    server.child.wait().expect("wait");
    let server = start(&data);
    let tech = Client::login(&server.base, "tech").await;
    assert_eq!(tech.phase().await, "normal", "comes up stopped");
    let st = tech.get("/api/state").await.1;
    assert_eq!(st["joints"]["moving"], false);
    let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(
        p["status"], "aborted",
        "the interrupted plan is recorded as aborted"
    );
    let audit = tech.get("/api/audit").await.1;
    let actions: Vec<&str> = audit["entries"]
        .as_array()
        .expect("entries")
        .iter()
        .map(|e| e["action"].as_str().unwrap_or(""))
        .collect();
    for a in ["plan_approved", "plan_executing", "restart"] {
        assert!(
            actions.contains(&a),
            "{a} missing after the restart: {actions:?}"
        );
    }
    // The healthy arm's calibration survived too: it can be reused.
    assert!(st["workflow"]["calibration"].is_object(), "{st}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_folder_replays_as_the_camera() {
    use tokio_tungstenite::tungstenite::Message;
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = scratch("folder");
    add_user(&data, "view", "viewer");
    let photos =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/testdata/dt-apriltags");
    let camera = format!("folder:{}", photos.display());
    let server = start_with(&data, &["--camera", &camera]);
    let view = Client::login(&server.base, "view").await;
    assert_eq!(view.get("/api/health").await.1["camera"], camera.as_str());
    let ws = server.base.replacen("http://", "ws://", 1);
    let (mut cam, _) =
        tokio_tungstenite::connect_async(format!("{ws}/ws/camera?token={}", view.token))
            .await
            .expect("socket");
    let mut ids = std::collections::BTreeSet::new();
    let mut sizes = std::collections::BTreeSet::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while ids.len() < 3 && Instant::now() < deadline {
        if let Message::Text(t) = cam.next().await.expect("message").expect("ok") {
            let v: Value = serde_json::from_str(&t).expect("overlay");
            sizes.insert(v["width"].as_u64().expect("width"));
            for tag in v["tags"].as_array().expect("tags") {
                ids.insert(tag["id"].as_u64().expect("id"));
            }
        }
    }
    assert!(ids.len() >= 3, "the photos' tags are seen: {ids:?}");
    assert!(sizes.contains(&640) || sizes.contains(&1056), "{sizes:?}");
    // A source that does not exist is refused at start, in one line.
    let out = Command::new(BIN)
        .args([
            "serve",
            "--camera",
            "folder:/nonexistent",
            "--data-dir",
            &data.to_string_lossy(),
        ])
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no directory /nonexistent"));
    let out = Command::new(BIN)
        .args([
            "serve",
            "--camera",
            "webcam",
            "--data-dir",
            &data.to_string_lossy(),
        ])
        .output()
        .expect("run");
    assert!(String::from_utf8_lossy(&out.stderr).contains("give sim, device:N"));
}

/// One camera overlay (the text message before a JPEG).
async fn next_overlay(base: &str, token: &str) -> Value {
    use tokio_tungstenite::tungstenite::Message;
    let ws_base = base.replacen("http://", "ws://", 1);
    let (mut cam, _) =
        tokio_tungstenite::connect_async(format!("{ws_base}/ws/camera?token={token}"))
            .await
            .expect("camera socket");
    loop {
        if let Message::Text(t) = cam.next().await.expect("message").expect("ok") {
            return serde_json::from_str(&t).expect("overlay");
        }
    }
}

fn px(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .expect("points")
        .iter()
        .map(|p| [p[0].as_f64().expect("x"), p[1].as_f64().expect("y")])
        .collect()
}

/// What the web console needs beyond the workflow: its page (with a strict CSP), who am I, the
/// arm's URDF, the paper's scenarios, the sweep, the trainer's reset, and an overlay whose
/// predicted tag lands on the seen one once the healthy arm is calibrated.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_console_page_and_what_it_reads() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("console");
    let web = data.join("web");
    std::fs::create_dir_all(&web).expect("web dir");
    std::fs::write(web.join("index.html"), "<h1>the console page</h1>").expect("index");
    let server = start_with(
        &data,
        &["--time-scale", "5", "--web-dir", &web.to_string_lossy()],
    );
    let http = reqwest::Client::new();
    // The page, with headers that keep it to its own server.
    let r = http
        .get(format!("{}/", server.base))
        .send()
        .await
        .expect("page");
    assert_eq!(r.status(), 200);
    let csp = r.headers()["content-security-policy"]
        .to_str()
        .expect("csp")
        .to_string();
    assert!(
        csp.contains("default-src 'self'") && csp.contains("connect-src 'self'"),
        "{csp}"
    );
    assert_eq!(r.headers()["x-content-type-options"], "nosniff");
    assert!(r.text().await.expect("text").contains("the console page"));
    // Not a page and not an endpoint: the API's JSON 404.
    let r = http
        .get(format!("{}/api/nothing", server.base))
        .send()
        .await
        .expect("404");
    assert_eq!(r.status(), 404);
    let v: Value = r.json().await.expect("json");
    assert_eq!(v["error"], "not_found");
    // Who am I: nobody without a session (an answer, not a 401), the user with one.
    let v: Value = http
        .get(format!("{}/api/session", server.base))
        .send()
        .await
        .expect("whoami")
        .json()
        .await
        .expect("json");
    assert_eq!(v, json!({"user": null, "role": null}));
    let view = Client::login(&server.base, "view").await;
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    assert_eq!(
        view.get("/api/session").await.1,
        json!({"user": "view", "role": "viewer"})
    );
    // The arm's URDF, for logged-in users only.
    let r = http
        .get(format!("{}/api/robot.urdf", server.base))
        .send()
        .await
        .expect("urdf");
    assert_eq!(r.status(), 401);
    let r = http
        .get(format!("{}/api/robot.urdf", server.base))
        .bearer_auth(&view.token)
        .send()
        .await
        .expect("urdf");
    assert_eq!(r.status(), 200);
    let urdf = r.text().await.expect("text");
    assert!(urdf.contains("<robot name=\"jaco2\">"), "{urdf}");
    let robot = vlink_engine::urdf::from_urdf(&urdf).expect("the served URDF parses");
    assert_eq!(robot.joints.len(), 6);
    // The paper's scenarios.
    let (s, v) = view.get("/api/scenarios").await;
    assert_eq!(s, 200);
    let fig6 = v["scenarios"]
        .as_array()
        .expect("list")
        .iter()
        .find(|x| x["id"] == "fig6")
        .expect("fig6")
        .clone();
    assert_eq!(
        fig6["fault"],
        json!({"joint": 3, "kind": "locked", "angle_deg": 50.0})
    );
    assert_eq!(v["points_m"]["C"], json!([-0.16, -0.5, 0.03]));
    // The sweep: planning only, for technicians and trainers.
    let (s, v) = view.post("/api/sweep", json!({})).await;
    assert_error(s, &v, 403, "sweep");
    let (s, v) = train.post("/api/sweep", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let cells = v["cells"].as_array().expect("cells");
    assert_eq!(cells.len(), 42);
    let j3_50 = cells
        .iter()
        .find(|c| c["joint"] == 3 && c["angle_deg"] == 50.0)
        .expect("cell");
    assert_eq!(j3_50["success"], false);
    assert_eq!(j3_50["paper_success"], true);
    assert!(cells.iter().filter(|c| c["success"] == true).count() >= 10);
    // The healthy arm, calibrated: the predicted tag lands on the seen one, and the pose axes
    // start at the tag's centre.
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    tokio::time::sleep(Duration::from_millis(400)).await;
    let o = next_overlay(&server.base, &view.token).await;
    let seen = px(&o["tags"][0]["corners_px"]);
    let predicted = px(&o["predicted_corners_px"]);
    assert_eq!(predicted.len(), 4, "{o}");
    for (a, b) in seen.iter().zip(&predicted) {
        let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        assert!(
            d < 3.0,
            "predicted corner {b:?} is {d:.2} px from the seen {a:?}"
        );
    }
    let axes = px(&o["axes_px"]);
    assert_eq!(axes.len(), 4);
    let centre = diagonal_centre(&seen);
    assert!(
        ((axes[0][0] - centre[0]).powi(2) + (axes[0][1] - centre[1]).powi(2)).sqrt() < 2.0,
        "{axes:?} vs {centre:?}"
    );
    // The trainer's reset puts the simulated arm back at home; nobody else may.
    let home = tech.get("/api/state").await.1["joints"]["q_cmd_deg"].clone();
    let (s, v) = tech.post("/api/sim/reset", json!({})).await;
    assert_error(s, &v, 403, "resetting");
    let (s, v) = train
        .post(
            "/api/faults",
            json!({"joint": 2, "kind": "locked", "angle_deg": 170.0}),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        tech.wait_phase(&["fault_suspected"], 10).await,
        "fault_suspected"
    );
    let moved = tech.get("/api/state").await.1["joints"]["q_cmd_deg"].clone();
    assert_ne!(moved, home, "the production cycle moved the arm");
    let (s, v) = train.post("/api/sim/reset", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.wait_phase(&["normal"], 5).await, "normal");
    tokio::time::sleep(Duration::from_millis(200)).await;
    let back = tech.get("/api/state").await.1["joints"]["q_cmd_deg"].clone();
    for (a, b) in px_row(&back).iter().zip(px_row(&home)) {
        assert!((a - b).abs() < 1e-6, "{back} vs home {home}");
    }
    let audit = tech.get("/api/audit").await.1;
    assert!(audit.to_string().contains("sim_reset"), "{audit}");
}

fn px_row(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("row")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

/// A real camera (here a folder of real photos) with its camera_info: its tag gets a pose, and the
/// overlay's axes start at the tag's centre. Without camera_info, or with the simulated camera,
/// the flags are refused or leave the pose out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_real_camera_with_its_camera_info_gets_poses() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = scratch("camera-info");
    add_user(&data, "view", "viewer");
    let photos = data.join("photos");
    std::fs::create_dir_all(&photos).expect("dir");
    let testdata =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/testdata/dt-apriltags");
    for deg in [0, 30, -30] {
        let name = format!("test_image_rotation_{deg}.png");
        std::fs::copy(testdata.join(&name), photos.join(&name)).expect("copy");
    }
    // test_info.yaml's rotation set: K for 1056x792, rectified, a 0.065 m tag (id 76).
    let info = data.join("camera_info.yaml");
    std::fs::write(
        &info,
        "image_width: 1056\nimage_height: 792\ncamera_name: rig\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [329.8729619143081, 0.0, 528.0, 0.0, 332.94611303946357, 396.0, 0.0, 0.0, 1.0]\ndistortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n",
    )
    .expect("camera_info");
    let camera = format!("folder:{}", photos.display());
    let server = start_with(
        &data,
        &[
            "--camera",
            &camera,
            "--camera-info",
            &info.to_string_lossy(),
            "--tag-size-m",
            "0.065",
            "--tag-id",
            "76",
        ],
    );
    let view = Client::login(&server.base, "view").await;
    let mut posed = 0;
    let deadline = Instant::now() + Duration::from_secs(10);
    while posed < 3 && Instant::now() < deadline {
        let o = next_overlay(&server.base, &view.token).await;
        let Some(rows) = o["camera_from_tag"].as_array() else {
            continue;
        };
        // The pose puts the tag in front of the camera and reprojects onto the seen corners.
        // (Not checked: the rig's nominal 0.30 m. With test_info.yaml's K the tag comes out at
        // 0.21 m, as if K belonged to a 1.5 times smaller image; the yaw, which the vision
        // tests check, does not depend on that scale.)
        let m: Vec<Vec<f64>> = rows
            .iter()
            .map(|r| {
                r.as_array()
                    .expect("row")
                    .iter()
                    .map(|x| x.as_f64().expect("x"))
                    .collect()
            })
            .collect();
        assert!(m[2][3] > 0.0, "{m:?}");
        let k = vlink_engine::camera::Intrinsics::pinhole(
            1056,
            792,
            329.8729619143081,
            332.94611303946357,
            528.0,
            396.0,
        );
        let seen_px = px(&o["tags"][0]["corners_px"]);
        for (c, s) in vlink_engine::camera::tag_corners(0.065)
            .iter()
            .zip(&seen_px)
        {
            let p_in_camera = nalgebra::Vector3::new(
                m[0][0] * c.x + m[0][1] * c.y + m[0][2] * c.z + m[0][3],
                m[1][0] * c.x + m[1][1] * c.y + m[1][2] * c.z + m[1][3],
                m[2][0] * c.x + m[2][1] * c.y + m[2][2] * c.z + m[2][3],
            );
            let q = k.project(&p_in_camera).expect("in front");
            let d = ((q.x - s[0]).powi(2) + (q.y - s[1]).powi(2)).sqrt();
            assert!(d < 2.0, "corner {s:?} reprojects at {q:?}");
        }
        let seen = px(&o["tags"][0]["corners_px"]);
        let centre = diagonal_centre(&seen);
        let axes = px(&o["axes_px"]);
        let d = ((axes[0][0] - centre[0]).powi(2) + (axes[0][1] - centre[1]).powi(2)).sqrt();
        assert!(
            d < 3.0,
            "axes origin {:?} vs tag centre {centre:?}",
            axes[0]
        );
        posed += 1;
    }
    assert_eq!(posed, 3, "poses from the real photos");
    drop(server);
    // camera_info makes no sense for the simulated camera, and a bad file is named at start.
    for (args, needle) in [
        (
            vec!["--camera-info", &info.to_string_lossy() as &str],
            "simulated camera",
        ),
        (
            vec![
                "--camera",
                &camera as &str,
                "--camera-info",
                "/nonexistent.yaml",
            ],
            "/nonexistent.yaml",
        ),
        (
            vec!["--camera", &camera as &str, "--tag-size-m", "5"],
            "tag size",
        ),
        // An arm driver vlink does not have is named, with the ones it has.
        (vec!["--arm", "kuka"], "arm 'kuka' is not one of"),
    ] {
        let out = Command::new(BIN)
            .args([
                "serve",
                "--addr",
                "127.0.0.1:0",
                "--data-dir",
                &data.to_string_lossy(),
            ])
            .args(&args)
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(needle) && err.trim().lines().count() == 1,
            "{args:?}: {err}"
        );
    }
}

/// Where a square's centre appears in a picture: the crossing of its diagonals (perspective keeps
/// it, unlike the mean of the corners).
fn diagonal_centre(c: &[[f64; 2]]) -> [f64; 2] {
    let (p, r) = (c[0], [c[2][0] - c[0][0], c[2][1] - c[0][1]]);
    let (q, t) = (c[1], [c[3][0] - c[1][0], c[3][1] - c[1][1]]);
    let cross = r[0] * t[1] - r[1] * t[0];
    let u = ((q[0] - p[0]) * t[1] - (q[1] - p[1]) * t[0]) / cross;
    [p[0] + u * r[0], p[1] + u * r[1]]
}
