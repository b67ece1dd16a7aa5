//! The hand-eye calibration run in the simulated cell, in process: planned from what the camera
//! sees, approved by its hash, executed by the simulated arm, the calibration solved from the
//! camera's frames at the holds, and measured against the simulator's true camera and tag (the
//! test reads the truth; the server never does).

use super::routes_tests::{call, server};
use axum::http::{Method, StatusCode};
use serde_json::json;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_run_made_by_the_arm_finds_the_true_camera() {
    let s = server().await;
    let tech = s.tokens["tech"].as_str();
    // The camera needs a moment to see the tag.
    tokio::time::sleep(std::time::Duration::from_millis(800)).await;
    let (st, run) = call(
        &s.state,
        Method::POST,
        "/api/calibration/run",
        Some(tech),
        None,
    )
    .await;
    assert_eq!(st, StatusCode::CREATED, "{run}");
    assert_eq!(run["plans"]["kind"], "calibration");
    assert_eq!(run["ok"], true, "{}", run["plans"]["adapted"]["report"]);
    let poses = run["plans"]["poses_deg"].as_array().expect("poses").len();
    assert!(poses >= 10, "{poses} poses");
    let id = run["id"].as_str().expect("id").to_string();
    let hash = run["hash"].as_str().expect("hash").to_string();
    // Nothing moves before the approval.
    let (st, b) = call(
        &s.state,
        Method::POST,
        &format!("/api/plans/{id}/execute"),
        Some(tech),
        None,
    )
    .await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    let (st, b) = call(
        &s.state,
        Method::POST,
        &format!("/api/plans/{id}/approve"),
        Some(tech),
        Some(json!({ "hash": hash })),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let (st, b) = call(
        &s.state,
        Method::POST,
        &format!("/api/plans/{id}/execute"),
        Some(tech),
        None,
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let duration = b["duration_secs"].as_f64().expect("duration");
    // Until the run has ended and the calibration is stored (or the run aborted).
    let started = std::time::Instant::now();
    let doc = loop {
        let (_, doc) = call(&s.state, Method::GET, "/api/state", Some(tech), None).await;
        let phase = doc["workflow"]["phase"].as_str().unwrap_or("").to_string();
        if phase == "normal" || phase == "aborted" {
            break doc;
        }
        assert!(
            started.elapsed().as_secs_f64() < 30.0 + duration,
            "the run did not end: {doc}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(250)).await;
    };
    assert_eq!(
        doc["workflow"]["phase"], "normal",
        "{}",
        doc["workflow"]["abort_reason"]
    );
    let (_, plan) = call(
        &s.state,
        Method::GET,
        &format!("/api/plans/{id}"),
        Some(tech),
        None,
    )
    .await;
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
    assert!(camera_mm < 3.0, "camera {camera_mm:.3} mm from the truth");
    assert!(
        camera_deg < 0.5,
        "camera {camera_deg:.4} deg from the truth"
    );
    s.state.cell.shutdown();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_calibration_run_is_refused_blind_or_broken_and_an_estop_stores_nothing() {
    let s = server().await;
    let tech = s.tokens["tech"].as_str();
    let train = s.tokens["train"].as_str();
    let post = |path: String, token: &str, body: Option<serde_json::Value>| {
        let (state, token) = (s.state.clone(), token.to_string());
        async move { call(&state, Method::POST, &path, Some(&token), body).await }
    };
    // The camera covered: no view of the tag, no run.
    let (st, b) = post(
        "/api/sim/camera".into(),
        train,
        Some(json!({"covered": true})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    let (st, b) = post("/api/calibration/run".into(), tech, None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    assert!(
        b["detail"]
            .as_str()
            .unwrap_or("")
            .contains("does not see tag"),
        "{b}"
    );
    let (st, b) = post(
        "/api/sim/camera".into(),
        train,
        Some(json!({"covered": false})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    tokio::time::sleep(std::time::Duration::from_millis(800)).await;
    // An e-stop during the run: aborted, nothing stored.
    let (st, run) = post("/api/calibration/run".into(), tech, None).await;
    assert_eq!(st, StatusCode::CREATED, "{run}");
    let id = run["id"].as_str().expect("id").to_string();
    let (st, b) = post(
        format!("/api/plans/{id}/approve"),
        tech,
        Some(json!({"hash": run["hash"]})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let (st, b) = post(format!("/api/plans/{id}/execute"), tech, None).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    let (st, b) = post("/api/estop".into(), tech, Some(json!({}))).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let (_, doc) = call(&s.state, Method::GET, "/api/state", Some(tech), None).await;
    assert_eq!(doc["workflow"]["phase"], "aborted", "{doc}");
    assert!(doc["workflow"]["calibration"].is_null(), "{doc}");
    let (_, plan) = call(
        &s.state,
        Method::GET,
        &format!("/api/plans/{id}"),
        Some(tech),
        None,
    )
    .await;
    assert_eq!(plan["status"], "aborted", "{plan}");
    let (st, b) = post("/api/estop/release".into(), tech, Some(json!({}))).await;
    assert_eq!(st, StatusCode::OK, "{b}");
    // A fault suspected: the broken arm gets no calibration run.
    let (st, b) = post(
        "/api/faults".into(),
        train,
        Some(json!({"joint": 3, "kind": "locked", "angle_deg": 50})),
    )
    .await;
    assert_eq!(st, StatusCode::OK, "{b}");
    let started = std::time::Instant::now();
    loop {
        let (_, doc) = call(&s.state, Method::GET, "/api/state", Some(tech), None).await;
        if doc["workflow"]["phase"] == "fault_suspected" {
            break;
        }
        assert!(started.elapsed().as_secs() < 20, "no suspicion: {doc}");
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
    let (st, b) = post("/api/calibration/run".into(), tech, None).await;
    assert_eq!(st, StatusCode::CONFLICT, "{b}");
    s.state.cell.shutdown();
}
