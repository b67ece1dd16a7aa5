//! The API's refusals in process (`app(state).oneshot(...)`, no socket): a table of requests by
//! role with the status and error code each must get, on a fresh server. The black-box suites
//! (tests/) keep the end-to-end paths against the real binary.

use super::{app, start, AppState};
use crate::server::config::{ServeConfig, ServeFlags};
use axum::body::Body;
use axum::http::{Method, Request, StatusCode};
use serde_json::{json, Value};
use std::sync::Arc;
use tower::ServiceExt;

const PASSWORD: &str = "correct horse";

pub(super) struct Server {
    pub(super) state: Arc<AppState>,
    pub(super) tokens: std::collections::HashMap<&'static str, String>,
    _dir: TempDir,
}

struct TempDir(std::path::PathBuf);
impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub(super) async fn call(
    state: &Arc<AppState>,
    method: Method,
    path: &str,
    token: Option<&str>,
    body: Option<Value>,
) -> (StatusCode, Value) {
    let mut req = Request::builder().method(method).uri(path);
    if let Some(t) = token {
        req = req.header("authorization", format!("Bearer {t}"));
    }
    let req = match body {
        Some(b) => req
            .header("content-type", "application/json")
            .body(Body::from(b.to_string())),
        None => req.body(Body::empty()),
    }
    .expect("request");
    let res = app(state.clone()).oneshot(req).await.expect("infallible");
    let status = res.status();
    assert!(
        res.headers().contains_key("x-request-id"),
        "{path}: no request id in the answer"
    );
    let bytes = axum::body::to_bytes(res.into_body(), 1 << 24)
        .await
        .expect("body");
    (
        status,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

pub(super) async fn server() -> Server {
    let dir = std::env::temp_dir().join(format!(
        "vlink-routes-{}-{}",
        std::process::id(),
        super::db::now_unix()
    ));
    for (user, role) in [
        ("view", "viewer"),
        ("tech", "technician"),
        ("train", "trainer"),
    ] {
        crate::server::add_user(&dir, user, role, PASSWORD).expect("user");
    }
    let config = ServeConfig::resolve(&ServeFlags {
        data_dir: Some(dir.clone()),
        web_dir: Some(dir.join("no-web")),
        time_scale: Some(10.0),
        ..ServeFlags::default()
    })
    .expect("config");
    let state = start(config).expect("start");
    let mut tokens = std::collections::HashMap::new();
    for user in ["view", "tech", "train"] {
        let (s, b) = call(
            &state,
            Method::POST,
            "/api/session",
            None,
            Some(json!({"user": user, "password": PASSWORD})),
        )
        .await;
        assert_eq!(s, StatusCode::OK, "login {user}: {b}");
        tokens.insert(user, b["token"].as_str().expect("token").to_string());
    }
    Server {
        state,
        tokens,
        _dir: TempDir(dir),
    }
}

/// Who asks (a user, or nobody), how, where, with what body; the status and error code wanted.
type Case = (
    Option<&'static str>,
    Method,
    &'static str,
    Option<Value>,
    u16,
    Option<&'static str>,
);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_refusal_by_role_and_state_has_its_status_and_code() {
    let s = server().await;
    let plan = json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.5, 0.03]});
    // (who, method, path, body, status, error code)
    let cases: Vec<Case> = vec![
        (None, Method::GET, "/api/state", None, 401, None),
        (Some("view"), Method::GET, "/api/state", None, 200, None),
        (Some("view"), Method::GET, "/api/audit", None, 200, None),
        (None, Method::GET, "/api/health", None, 200, None),
        (
            Some("view"),
            Method::GET,
            "/api/recovery",
            None,
            404,
            Some("not_found"),
        ),
        (
            Some("view"),
            Method::GET,
            "/api/plans/plan-77",
            None,
            404,
            Some("not_found"),
        ),
        (
            Some("view"),
            Method::GET,
            "/api/no-such-thing",
            None,
            404,
            Some("not_found"),
        ),
        // Roles.
        (
            Some("view"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 3, "kind": "locked", "angle_deg": 50})),
            403,
            Some("forbidden"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 3, "kind": "locked", "angle_deg": 50})),
            403,
            Some("forbidden"),
        ),
        (
            Some("tech"),
            Method::DELETE,
            "/api/faults",
            None,
            403,
            Some("forbidden"),
        ),
        (
            Some("view"),
            Method::POST,
            "/api/sim/camera",
            Some(json!({"covered": true})),
            403,
            Some("forbidden"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/fault/confirm",
            Some(json!({"joint": 3})),
            403,
            Some("forbidden"),
        ),
        (
            Some("view"),
            Method::POST,
            "/api/calibration/hand-eye",
            Some(json!({})),
            403,
            Some("forbidden"),
        ),
        (
            Some("view"),
            Method::POST,
            "/api/calibration/run",
            None,
            403,
            Some("forbidden"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/calibration/run",
            None,
            403,
            Some("forbidden"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/recovery",
            Some(json!({})),
            403,
            Some("forbidden"),
        ),
        (
            Some("view"),
            Method::POST,
            "/api/plans",
            Some(plan.clone()),
            403,
            Some("forbidden"),
        ),
        (
            Some("view"),
            Method::POST,
            "/api/sweep",
            Some(json!({})),
            403,
            Some("forbidden"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/estop/release",
            Some(json!({})),
            403,
            Some("forbidden"),
        ),
        // Bodies.
        (
            Some("train"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 9, "kind": "locked", "angle_deg": 50})),
            400,
            Some("unknown_joint"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 3, "kind": "locked"})),
            400,
            Some("missing_field"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 3, "kind": "melted", "angle_deg": 5})),
            400,
            Some("unknown_kind"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/faults",
            Some(json!({"joint": 3, "kind": "encoder_offset", "offset_deg": 91})),
            400,
            Some("out_of_range"),
        ),
        (
            Some("train"),
            Method::POST,
            "/api/sim/camera",
            Some(json!({"covered": "yes"})),
            400,
            None,
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans",
            Some(
                json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.5, 0.03], "speed_scale": 2}),
            ),
            400,
            Some("out_of_range"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans",
            Some(json!({"task": "fly", "target_m": [0.1, 0.1, 0.1]})),
            400,
            Some("unknown_task"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans",
            Some(json!({"task": "point_to_point", "target_m": [9.0, 0.0, 0.1]})),
            400,
            Some("out_of_range"),
        ),
        // The workflow's refusals on a fresh cell (normal: nothing to confirm, accept, plan).
        (
            Some("tech"),
            Method::POST,
            "/api/fault/confirm",
            Some(json!({"joint": 3})),
            409,
            Some("refused"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/recovery",
            Some(json!({})),
            409,
            Some("refused"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/recovery/accept",
            Some(json!({})),
            409,
            Some("refused"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans",
            Some(plan.clone()),
            409,
            Some("refused"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans/plan-77/approve",
            Some(json!({"hash": "00"})),
            404,
            Some("not_found"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans/plan-77/withdraw",
            Some(json!({})),
            404,
            Some("not_found"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/plans/plan-77/execute",
            Some(json!({})),
            404,
            Some("not_found"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/estop/release",
            Some(json!({})),
            409,
            Some("refused"),
        ),
        // Every role stops the arm; then a release is the technician's.
        (
            Some("view"),
            Method::POST,
            "/api/estop",
            Some(json!({})),
            200,
            None,
        ),
        (
            Some("view"),
            Method::POST,
            "/api/estop/release",
            Some(json!({})),
            403,
            Some("forbidden"),
        ),
        (
            Some("tech"),
            Method::POST,
            "/api/estop/release",
            Some(json!({})),
            200,
            None,
        ),
    ];
    let mut wrong = Vec::new();
    for (who, method, path, body, status, code) in cases {
        let token = who.map(|w| s.tokens[w].as_str());
        let (got, answer) = call(&s.state, method.clone(), path, token, body).await;
        let got_code = answer.get("error").and_then(Value::as_str);
        if got.as_u16() != status || (code.is_some() && got_code != code) {
            wrong.push(format!(
                "{who:?} {method} {path}: {got} {answer}, wanted {status} {code:?}"
            ));
        }
        if got.is_client_error() {
            assert!(
                answer
                    .get("detail")
                    .and_then(Value::as_str)
                    .is_some_and(|d| !d.is_empty()),
                "{path}: a refusal without words: {answer}"
            );
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    // Nothing refused changed the state, and each refusal left no audit row of an action.
    let (_, st) = call(
        &s.state,
        Method::GET,
        "/api/state",
        Some(&s.tokens["view"]),
        None,
    )
    .await;
    assert_eq!(st["workflow"]["phase"], "normal", "{st}");
    // With no recovery the arm is believed where its encoders read.
    let believed = st["believed_deg"].as_array().expect("believed_deg");
    let read = st["joints"]["q_measured_deg"].as_array().expect("readings");
    assert_eq!(believed.len(), 6);
    for (b, r) in believed.iter().zip(read) {
        assert!(
            (b.as_f64().unwrap() - r.as_f64().unwrap()).abs() < 1e-9,
            "{st}"
        );
    }
    let (_, audit) = call(
        &s.state,
        Method::GET,
        "/api/audit",
        Some(&s.tokens["view"]),
        None,
    )
    .await;
    let actions: Vec<&str> = audit["entries"]
        .as_array()
        .expect("entries")
        .iter()
        .filter_map(|e| e["action"].as_str())
        .collect();
    for refused in [
        "fault_staged",
        "joint_confirmed",
        "angle_accepted",
        "plan_previewed",
        "camera_covered",
    ] {
        assert!(
            !actions.contains(&refused),
            "{refused} audited for a refused request: {actions:?}"
        );
    }
    assert!(
        actions.contains(&"estop") && actions.contains(&"estop_released"),
        "{actions:?}"
    );
    // The cell's threads end before the test process does (none left inside OpenCV at exit).
    s.state.cell.shutdown();
}
