//! The hand-eye calibration run in the simulated cell, in process: planned from what the camera
//! sees, approved by its hash, executed by the simulated arm, the calibration solved from the
//! camera's frames at the holds, and measured against the simulator's true camera and tag (the
//! test reads the truth; the server never does).

use super::routes_tests::{call, server, Server};
use axum::http::{Method, StatusCode};
use serde_json::{json, Value};
use std::time::{Duration, Instant};

/// `POST path` as `user`.
async fn post(s: &Server, path: &str, user: &str, body: Option<Value>) -> (StatusCode, Value) {
    call(&s.state, Method::POST, path, Some(&s.tokens[user]), body).await
}

/// `GET path` as the technician.
async fn get(s: &Server, path: &str) -> Value {
    call(&s.state, Method::GET, path, Some(&s.tokens["tech"]), None)
        .await
        .1
}

/// The state document once `done` holds of it, polled; fails after `secs` with `what`.
async fn wait_for(s: &Server, secs: f64, what: &str, done: impl Fn(&Value) -> bool) -> Value {
    let started = Instant::now();
    loop {
        let doc = get(s, "/api/state").await;
        if done(&doc) {
            return doc;
        }
        assert!(
            started.elapsed().as_secs_f64() < secs,
            "{what}: not within {secs} s: {doc}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Whether the camera's latest frame showed the tag.
fn sees_tag(doc: &Value) -> bool {
    doc["camera"]["tag_in_view"] == true
}

/// Approves plan `run` by its hash and executes it; its duration, s.
async fn approve_and_execute(s: &Server, run: &Value) -> f64 {
    let id = run["id"].as_str().expect("id");
    let (st, b) = post(
        s,
        &format!("/api/plans/{id}/approve"),
        "tech",
        Some(json!({ "hash": run["hash"] })),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let (st, b) = post(s, &format!("/api/plans/{id}/execute"), "tech", None).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    b["duration_secs"].as_f64().expect("duration")
}

/// The hold at each pose of the run measured against the truth, s of the simulated world.
const HOLD_SECS: f64 = 3.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_run_made_by_the_arm_finds_the_true_camera() {
    let s = server().await;
    wait_for(&s, 10.0, "the camera sees the tag", sees_tag).await;
    // The server runs 10 times faster than the world (`time_scale`), and the simulated world
    // waits for the camera: in a hold it runs at most 0.1 s ahead of its last frame, 10 frames a
    // simulated second where a real camera gives 30. A hold of 3 s gives about 30 frames, what a
    // real camera gives in 1 s: the run's own 12 a pose, and in the recording about 10 a pose at
    // rest (from 300 ms after the arm was told to hold; 249-256 over the run). The default 1.5 s
    // gave 70 over the run, 3 a pose, and 0.19 deg from the recording.
    let (st, run) = post(
        &s,
        "/api/calibration/run",
        "tech",
        Some(json!({ "hold_secs": HOLD_SECS })),
    )
    .await;
    assert_eq!(st, StatusCode::CREATED, "{run}");
    assert_eq!(run["plans"]["kind"], "calibration");
    assert_eq!(run["ok"], true, "{}", run["plans"]["adapted"]["report"]);
    let poses = run["plans"]["poses_deg"].as_array().expect("poses").len();
    assert!(poses >= 10, "{poses} poses");
    let id = run["id"].as_str().expect("id").to_string();
    // Nothing moves before the approval.
    let (st, b) = post(&s, &format!("/api/plans/{id}/execute"), "tech", None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    let duration = approve_and_execute(&s, &run).await;
    // Until the run has ended and the calibration is stored (or the run aborted).
    let doc = wait_for(&s, 30.0 + duration, "the run's end", |d| {
        d["workflow"]["phase"] == "normal" || d["workflow"]["phase"] == "aborted"
    })
    .await;
    assert_eq!(
        doc["workflow"]["phase"], "normal",
        "{}",
        doc["workflow"]["abort_reason"]
    );
    // The state says where the calibration puts the camera and the tag (m, by rows).
    let said = &doc["workflow"]["calibration"];
    let said_camera: Vec<f64> = (0..3)
        .map(|i| {
            said["base_from_camera"][i][3]
                .as_f64()
                .expect("a 4x4 transform")
        })
        .collect();
    let said_tag_z = said["tool_from_tag"][2][3]
        .as_f64()
        .expect("a 4x4 transform");
    let plan = get(&s, &format!("/api/plans/{id}")).await;
    assert_eq!(plan["status"], "verified", "{plan}");
    // Against the truth.
    let truth = s
        .state
        .cell
        .offline_calibration
        .as_ref()
        .expect("the simulated cell")
        .truth()
        .hand_eye;
    let found = s
        .state
        .workflow
        .lock()
        .expect("workflow")
        .calibration()
        .expect("a calibration")
        .clone();
    let d = found.hand_eye.base_from_camera.inverse() * truth.base_from_camera;
    let camera_mm = d.translation.vector.norm() * 1e3;
    let camera_deg = d.rotation.angle().to_degrees();
    eprintln!(
        "calibration run: {poses} poses, {:.1} s of motion; camera {camera_mm:.3} mm, {camera_deg:.4} deg from the truth; rms {:.3} px",
        duration, found.rms_px
    );
    // Issue 12's goal: 1 mm and 0.1 deg. With holds of 600 ms, eight runs gave 0.09-0.33 mm and
    // 0.025-0.063 deg, one of them on a machine loaded with two busy processes
    // (docs/BENCHMARKS.md). With the default hold here (2-10 frames a pose) it was 0.05-0.16 deg.
    let t = found.hand_eye.base_from_camera.translation.vector;
    assert!(
        (0..3).all(|i| (said_camera[i] - t[i]).abs() < 1e-12),
        "the state says the camera is at {said_camera:?}, the calibration {t:?}"
    );
    assert!((said_tag_z - found.hand_eye.tool_from_tag.translation.vector.z).abs() < 1e-12);
    assert!(camera_mm < 1.0, "camera {camera_mm:.3} mm from the truth");
    assert!(
        camera_deg < 0.1,
        "camera {camera_deg:.4} deg from the truth"
    );

    // The run was recorded (calibration runs are executions), and the recording calibrates
    // off-line: its frames at rest, as `vlink calibrate RECORDING.mcap` reads them.
    let dir = s.state.foxglove.recorder.dir.join(&id);
    let started = Instant::now();
    while !dir.join("recording.json").is_file() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "no recording of {id}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let listed = get(&s, "/api/recordings").await;
    let entry = listed["recordings"]
        .as_array()
        .expect("recordings")
        .iter()
        .find(|r| r["id"] == id.as_str())
        .unwrap_or_else(|| panic!("{id} not listed: {listed}"))
        .clone();
    assert_eq!(entry["execution"]["plan_kind"], "calibration", "{entry}");
    let mcap = dir.join("recording.mcap");
    let bundle_dir = dir.with_extension("offline-bundle");
    let _ = std::fs::remove_dir_all(&bundle_dir);
    let robot = s.state.robot.clone();
    let (stats, offline) = tokio::task::spawn_blocking(move || {
        let stats = vlink_vision::recording::read_mcap(&mcap, &bundle_dir).expect("a bundle");
        let bundle = vlink_vision::bundle::Bundle::read(&bundle_dir).expect("read");
        let det = vlink_vision::detect::TagDetector::spawn(
            &vlink_vision::detect::DetectorConfig::default(),
        )
        .expect("detector");
        let (cal, used) =
            vlink_vision::pipeline::calibrate_bundle(&robot, &bundle, &det, &[], true)
                .expect("calibrated from the recording");
        let _ = std::fs::remove_dir_all(&bundle_dir);
        (stats, (cal, used.used, used.frames))
    })
    .await
    .expect("join");
    let d = offline.0.hand_eye.base_from_camera.inverse() * truth.base_from_camera;
    let off_mm = d.translation.vector.norm() * 1e3;
    let off_deg = d.rotation.angle().to_degrees();
    eprintln!(
        "calibrated off-line from the run's recording ({} frames at rest, {} of them averaged into {} samples for its {poses} poses, JPEG): camera {off_mm:.3} mm, {off_deg:.4} deg from the truth; rms {:.3} px",
        stats.frames, offline.2, offline.1, offline.0.residuals.rms_px
    );
    assert!(stats.frames >= 10, "{} frames at rest", stats.frames);
    // Nearly every pose held is found at rest in the recording, besides the start's (a machine
    // slow enough to lose a pose's frames may lose a few).
    assert!(
        offline.1 * 5 >= (poses + 1) * 4,
        "{} samples from the recording of {poses} poses",
        offline.1
    );
    // The stream's JPEG, not the lossless frames the run calibrated from, but each pose's frames
    // averaged: 0.10-0.46 mm and 0.010-0.085 deg over the same eight runs.
    assert!(off_mm < 1.0, "camera {off_mm:.3} mm from the truth");
    assert!(off_deg < 0.2, "camera {off_deg:.4} deg from the truth");
    s.state.cell.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_run_is_refused_blind_or_broken_and_an_estop_stores_nothing() {
    let s = server().await;
    // The camera covered: no view of the tag, no run.
    let (st, b) = post(
        &s,
        "/api/sim/camera",
        "train",
        Some(json!({"covered": true})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    wait_for(&s, 10.0, "the covered camera loses the tag", |d| {
        d["camera"]["frames_without_tag"].as_u64().unwrap_or(0) > 30
    })
    .await;
    let (st, b) = post(&s, "/api/calibration/run", "tech", None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    assert!(
        b["detail"]
            .as_str()
            .unwrap_or("")
            .contains("does not see tag"),
        "{b}"
    );
    // Absurd settings are named, before any work.
    for (body, needle) in [
        (json!({"poses": 3}), "poses"),
        (json!({"hold_secs": 1e9}), "hold_secs"),
        (json!({"speed_scale": -1}), "speed_scale"),
        (json!({"poses": "many"}), "body"),
        (json!({"rate": 1}), "body"),
    ] {
        let (st, b) = post(&s, "/api/calibration/run", "tech", Some(body.clone())).await;
        assert_eq!(st, StatusCode::BAD_REQUEST, "{body}: {b}");
        assert!(
            b["detail"].as_str().unwrap_or("").contains(needle),
            "{body}: {b}"
        );
    }
    let (st, b) = post(
        &s,
        "/api/sim/camera",
        "train",
        Some(json!({"covered": false})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    wait_for(&s, 10.0, "the camera sees the tag again", sees_tag).await;
    // An e-stop during the run: aborted, nothing stored.
    let (st, run) = post(&s, "/api/calibration/run", "tech", None).await;
    assert_eq!(st, StatusCode::CREATED, "{run}");
    let id = run["id"].as_str().expect("id").to_string();
    approve_and_execute(&s, &run).await;
    wait_for(&s, 10.0, "the run under way", |d| {
        d["joints"]["executing"]["fraction"].as_f64().unwrap_or(0.0) > 0.0
    })
    .await;
    let (st, b) = post(&s, "/api/estop", "tech", Some(json!({}))).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let doc = get(&s, "/api/state").await;
    assert_eq!(doc["workflow"]["phase"], "aborted", "{doc}");
    assert!(doc["workflow"]["calibration"].is_null(), "{doc}");
    let plan = get(&s, &format!("/api/plans/{id}")).await;
    assert_eq!(plan["status"], "aborted", "{plan}");
    let (st, b) = post(&s, "/api/estop/release", "tech", Some(json!({}))).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    // A fault suspected: the broken arm gets no calibration run.
    let (st, b) = post(
        &s,
        "/api/faults",
        "train",
        Some(json!({"joint": 3, "kind": "locked", "angle_deg": 50})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    wait_for(&s, 20.0, "the fault suspected", |d| {
        d["workflow"]["phase"] == "fault_suspected"
    })
    .await;
    let (st, b) = post(&s, "/api/calibration/run", "tech", None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    assert!(
        b["detail"]
            .as_str()
            .unwrap_or("")
            .contains("FaultSuspected"),
        "{b}"
    );
    s.state.cell.shutdown();
}
