//! Black-box hardening tests of `vlink serve` (issue 9): the real binary, real clients.
//!
//! Each test names the contract item it checks (issue 9's numbered findings). One server runs at
//! a time (each runs a 30 fps camera); short limits come from the serve flags, motion runs at
//! `--time-scale 5`. Every client stays on loopback (127.0.0.0/8: other client addresses are
//! other loopback addresses), and every request loop is bounded in count and in time.

mod common;

use common::serve::{
    add_user, approve_and_execute, confirm_and_recover, http, http_from, lock_until_suspected,
    loopback, scratch, setup, start_full, start_with, try_login, users, Client, PASSWORD,
};
use futures_util::StreamExt;
use serde_json::{json, Value};
use sha2::Digest;
use std::net::{IpAddr, SocketAddr};
use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;

/// One server at a time: each runs a camera at 30 fps on a 2-core machine.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn assert_error(status: u16, body: &Value, want_status: u16, code: &str) {
    assert_eq!(status, want_status, "{body}");
    assert_eq!(body["error"], code, "{body}");
    assert!(body["detail"].is_string(), "{body}");
}

/// Problems found by a test that checks many things: all are reported at once.
#[derive(Default)]
struct Problems(Vec<String>);

impl Problems {
    fn check(&mut self, ok: bool, what: impl Into<String>) {
        if !ok {
            self.0.push(what.into());
        }
    }

    /// `status` and `body` are the JSON error `want_status`/`code`.
    fn error(&mut self, what: &str, status: u16, body: &Value, want_status: u16, code: &str) {
        self.check(
            status == want_status && body["error"] == code && body["detail"].is_string(),
            format!("{what}: want {want_status} {code}, got {status} {body}"),
        );
    }

    fn assert_none(self, title: &str) {
        assert!(
            self.0.is_empty(),
            "{title}: {} problem(s):\n- {}",
            self.0.len(),
            self.0.join("\n- ")
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Driving the workflow (its shared steps are in tests/common/serve.rs).

/// Calibrates the healthy arm (unless `calibrate` is false: the stored calibration is reused),
/// locks `joint` at `angle` as the trainer, waits for the suspicion, confirms the joint, reuses the
/// calibration, recovers the angle and accepts it: the workflow at `angle_accepted`.
async fn drive_to_accepted(tech: &Client, train: &Client, joint: i64, angle: f64, calibrate: bool) {
    if calibrate {
        let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
        assert_eq!(s, 200, "{v}");
    }
    lock_until_suspected(tech, train, joint, angle).await;
    confirm_and_recover(tech, joint, angle).await;
    let (s, v) = tech.post("/api/recovery/accept", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.phase().await, "angle_accepted");
}

/// The paper's pick at A and place at C at full speed (joint 4 at 200 deg: it validates).
fn pick_and_place() -> Value {
    json!({"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02], "place_m": [-0.16, -0.50, 0.03], "speed_scale": 1.0})
}

async fn make_plan(tech: &Client, body: Value) -> Value {
    let (s, plan) = tech.post("/api/plans", body).await;
    assert_eq!(s, 201, "{plan}");
    plan
}

fn plan_number(id: &str) -> u64 {
    id.strip_prefix("plan-")
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{id} is not plan-N"))
}

/// Where two JSON documents first differ (None: equal), with the numbers' difference.
fn first_difference(a: &Value, b: &Value, at: &str) -> Option<String> {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for k in x.keys().chain(y.keys()) {
                let d = first_difference(&a[k.as_str()], &b[k.as_str()], &format!("{at}.{k}"));
                if d.is_some() {
                    return d;
                }
            }
            None
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x
            .iter()
            .zip(y)
            .enumerate()
            .find_map(|(i, (p, q))| first_difference(p, q, &format!("{at}[{i}]"))),
        (Value::Number(x), Value::Number(y)) if a != b => Some(format!(
            "{at}: {x} vs {y} (difference {:e})",
            x.as_f64().unwrap_or(f64::NAN) - y.as_f64().unwrap_or(f64::NAN)
        )),
        _ if a != b => Some(format!("{at}: {a} vs {b}")),
        _ => None,
    }
}

/// The database, read-only, while the server may be running.
fn db(data: &Path) -> rusqlite::Connection {
    let c = rusqlite::Connection::open_with_flags(
        data.join("vlink.sqlite3"),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .expect("open vlink.sqlite3 read-only");
    c.busy_timeout(Duration::from_secs(5))
        .expect("busy timeout");
    c
}

/// `plan_status` rows of a plan, oldest first: (status, reason).
fn status_rows(data: &Path, id: &str) -> Result<Vec<(String, Option<String>)>, String> {
    let c = db(data);
    let mut st = c
        .prepare("SELECT status, reason FROM plan_status WHERE plan_id = ?1 ORDER BY t, rowid")
        .map_err(|e| format!("plan_status: {e}"))?;
    let rows = st
        .query_map([id], |r| Ok((r.get(0)?, r.get(1)?)))
        .map_err(|e| format!("plan_status: {e}"))?;
    rows.collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("plan_status: {e}"))
}

// ---------------------------------------------------------------------------------------------
// Raw TCP.

/// A TCP connection to `to` from the loopback address `ip`.
async fn connect_from(ip: IpAddr, to: SocketAddr) -> TcpStream {
    let s = tokio::net::TcpSocket::new_v4().expect("socket");
    s.bind(SocketAddr::new(ip, 0)).expect("bind");
    s.connect(to).await.expect("connect")
}

/// An HTTP response read off a raw connection.
#[derive(Debug, Default)]
struct Raw {
    /// 0: no response.
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Raw {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }

    fn describe(&self) -> String {
        format!(
            "{} {:?} {}",
            self.status,
            self.headers,
            String::from_utf8_lossy(&self.body)
        )
    }
}

/// Parses one complete response (skipping 1xx) from `buf`; None while incomplete.
fn parse_response(buf: &[u8]) -> Option<Raw> {
    let mut at = 0;
    loop {
        let rest = &buf[at..];
        let end = rest.windows(4).position(|w| w == b"\r\n\r\n")?;
        let head = String::from_utf8_lossy(&rest[..end]).to_string();
        let mut lines = head.split("\r\n");
        let status: u16 = lines.next()?.split(' ').nth(1)?.parse().ok()?;
        let headers: Vec<(String, String)> = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
            .collect();
        let body_at = at + end + 4;
        if (100..200).contains(&status) {
            at = body_at;
            continue;
        }
        let find = |n: &str| headers.iter().find(|(k, _)| k == n).map(|(_, v)| v.clone());
        let body = if let Some(n) = find("content-length") {
            let n: usize = n.parse().ok()?;
            if buf.len() < body_at + n {
                return None;
            }
            buf[body_at..body_at + n].to_vec()
        } else if find("transfer-encoding").is_some_and(|t| t.contains("chunked")) {
            let mut body = Vec::new();
            let mut p = body_at;
            loop {
                let line_end = buf[p..].windows(2).position(|w| w == b"\r\n")? + p;
                let size = usize::from_str_radix(
                    String::from_utf8_lossy(&buf[p..line_end])
                        .split(';')
                        .next()?
                        .trim(),
                    16,
                )
                .ok()?;
                p = line_end + 2;
                if size == 0 {
                    break;
                }
                if buf.len() < p + size + 2 {
                    return None;
                }
                body.extend_from_slice(&buf[p..p + size]);
                p += size + 2;
            }
            body
        } else if status == 204 || status == 304 {
            Vec::new()
        } else {
            // Until the server closes.
            return None;
        };
        return Some(Raw {
            status,
            headers,
            body,
        });
    }
}

/// Reads from `s` until a whole response came, the server closed, or `within` passed: the
/// response (status 0 if none) and whether the connection was closed (EOF or reset).
async fn read_response(s: &mut TcpStream, within: Duration) -> (Raw, bool) {
    let deadline = tokio::time::Instant::now() + within;
    let mut buf = Vec::new();
    let mut chunk = vec![0u8; 65536];
    loop {
        match tokio::time::timeout_at(deadline, s.read(&mut chunk)).await {
            Ok(Ok(0)) | Ok(Err(_)) => {
                let raw = parse_response(&buf).unwrap_or_else(|| until_close(&buf));
                return (raw, true);
            }
            Ok(Ok(n)) => {
                buf.extend_from_slice(&chunk[..n]);
                if let Some(r) = parse_response(&buf) {
                    return (r, false);
                }
            }
            Err(_) => return (parse_response(&buf).unwrap_or_default(), false),
        }
    }
}

/// A response whose body ends with the connection (or nothing).
fn until_close(buf: &[u8]) -> Raw {
    let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") else {
        return Raw::default();
    };
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    let mut lines = head.split("\r\n");
    let status = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    Raw {
        status,
        headers: lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
            .collect(),
        body: buf[end + 4..].to_vec(),
    }
}

/// One request on a new raw connection from 127.0.0.1: `head` (the request line and headers,
/// ending with the blank line) then `body`, written while the answer is read (an early answer
/// to a large body is seen). Retries up to 3 times when the connection was reset before a whole
/// response came.
async fn raw_request(addr: SocketAddr, head: &str, body: &[u8]) -> Raw {
    let mut last = Raw::default();
    for _ in 0..3 {
        let s = connect_from(loopback(1), addr).await;
        let (mut rd, mut wr) = s.into_split();
        let (head, body) = (head.as_bytes().to_vec(), body.to_vec());
        let writer = tokio::spawn(async move {
            if wr.write_all(&head).await.is_err() {
                return Some(wr);
            }
            for c in body.chunks(4096) {
                if wr.write_all(c).await.is_err() {
                    break;
                }
            }
            let _ = wr.flush().await;
            // Keep the write side open until the answer is read.
            tokio::time::sleep(Duration::from_secs(15)).await;
            Some(wr)
        });
        let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
        let mut buf = Vec::new();
        let mut chunk = vec![0u8; 65536];
        let mut complete = None;
        loop {
            match tokio::time::timeout_at(deadline, rd.read(&mut chunk)).await {
                Ok(Ok(0)) | Ok(Err(_)) | Err(_) => break,
                Ok(Ok(n)) => {
                    buf.extend_from_slice(&chunk[..n]);
                    if let Some(r) = parse_response(&buf) {
                        complete = Some(r);
                        break;
                    }
                }
            }
        }
        writer.abort();
        if let Some(r) = complete {
            return r;
        }
        last = until_close(&buf);
        if last.status != 0 {
            return last;
        }
    }
    last
}

// ---------------------------------------------------------------------------------------------
// WebSockets.

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

async fn ws_connect(base: &str, path: &str, token: &str) -> Ws {
    let url = format!(
        "{}{path}?token={token}",
        base.replacen("http://", "ws://", 1)
    );
    let (ws, _) = tokio_tungstenite::connect_async(url)
        .await
        .expect("websocket");
    ws
}

/// Reads until the socket ends (a Close frame, the end of the stream or an error): how long that
/// took, or None if it was still open after `within`.
async fn ws_end(ws: &mut Ws, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, ws.next()).await {
            Err(_) => return None,
            Ok(None) | Ok(Some(Err(_))) | Ok(Some(Ok(Message::Close(_)))) => {
                return Some(start.elapsed())
            }
            Ok(Some(Ok(_))) => {}
        }
    }
}

/// The socket still streams: a data message within `within`.
async fn ws_alive(ws: &mut Ws, within: Duration) -> bool {
    let deadline = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(deadline, ws.next()).await {
            Ok(Some(Ok(Message::Text(_)))) | Ok(Some(Ok(Message::Binary(_)))) => return true,
            Ok(Some(Ok(_))) => {}
            _ => return false,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 1/9. Inputs bounded before any work.

/// Bad plan bodies are 400 in any phase (before the phase check), far or non-finite points and
/// speeds outside [0.01, 1] are `out_of_range` naming the field, fields of the other task are
/// `unexpected_field`; at `angle_accepted` (where the planner would run) the far points are
/// refused the same way and the server stays up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_bodies_are_bounded_before_any_work() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("inputs");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let c = [-0.16, -0.50, 0.03];
    let a = [0.16, -0.25, 0.02];
    let far: Vec<(Value, &str)> = vec![
        (
            json!({"task": "pick_and_place", "pick_m": [1e7, 0.0, 0.3], "place_m": c}),
            "pick_m",
        ),
        (
            json!({"task": "pick_and_place", "pick_m": a, "place_m": [1e308, 0.0, 0.3]}),
            "place_m",
        ),
        (
            json!({"task": "point_to_point", "target_m": [1e7, 0.0, 0.3]}),
            "target_m",
        ),
        (
            json!({"task": "point_to_point", "target_m": [1e308, 0.0, 0.3]}),
            "target_m",
        ),
        // Within the reach sphere's radius of the shoulder but below the floor of -0.5 m.
        (
            json!({"task": "point_to_point", "target_m": [0.1, 0.0, -0.6]}),
            "target_m",
        ),
        (
            json!({"task": "pick_and_place", "pick_m": [0.0, -0.3, 2.2], "place_m": c}),
            "pick_m",
        ),
    ];
    let mut bad: Vec<(Value, &str, &str)> = far
        .iter()
        .map(|(b, f)| (b.clone(), "out_of_range", *f))
        .collect();
    for s in [1e-9, 0.0, -1.0, 1.5] {
        bad.push((
            json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": s}),
            "out_of_range",
            "speed_scale",
        ));
    }
    bad.push((
        json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "pick_m": a}),
        "unexpected_field",
        "pick_m",
    ));
    bad.push((
        json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "place_m": c}),
        "unexpected_field",
        "place_m",
    ));
    bad.push((
        json!({"task": "pick_and_place", "pick_m": a, "place_m": c, "target_m": [0.2, -0.45, 0.1]}),
        "unexpected_field",
        "target_m",
    ));
    bad.push((
        json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed": 1}),
        "invalid_body",
        "speed",
    ));
    let check_bad = |phase: &'static str| {
        let tech = &tech;
        let bad = &bad;
        async move {
            for (body, code, field) in bad {
                let (s, v) = tech.post("/api/plans", body.clone()).await;
                assert_error(s, &v, 400, code);
                assert!(
                    v["detail"].as_str().unwrap_or("").contains(field),
                    "in {phase}: {body} -> {v} should name {field}"
                );
                assert_eq!(tech.get("/api/health").await.0, 200, "after {body}");
            }
            // JSON cannot carry infinities: 1e999 is a 400 of some kind.
            let r = tech
                .http
                .post(format!("{}/api/plans", tech.base))
                .bearer_auth(&tech.token)
                .header("content-type", "application/json")
                .body(r#"{"task": "point_to_point", "target_m": [1e999, 0, 0.3]}"#)
                .send()
                .await
                .expect("request");
            assert_eq!(r.status(), 400, "in {phase}: 1e999");
        }
    };
    // In `normal`: a bad body is a 400 before the workflow's phase is looked at.
    assert_eq!(tech.phase().await, "normal");
    check_bad("normal").await;
    // The bounds themselves are accepted (in `normal`, the phase refuses them, not the body).
    for s in [0.01, 1.0] {
        let (st, v) = tech
            .post(
                "/api/plans",
                json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": s}),
            )
            .await;
        assert_eq!(st, 409, "speed_scale {s} in normal: {v}");
    }
    // At `angle_accepted` the planner would run: the same bodies are refused, nothing hangs.
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    check_bad("angle_accepted").await;
    assert_eq!(tech.phase().await, "angle_accepted");
    for s in [0.01, 1.0] {
        let plan = make_plan(
            &tech,
            json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": s}),
        )
        .await;
        assert!(plan["hash"].is_string(), "{plan}");
    }
    assert_eq!(tech.get("/api/health").await.0, 200);
}

// ---------------------------------------------------------------------------------------------
// 2. History is append-only.

/// Plans made before a kill -9 keep their hash and body; new plans after the restart continue the
/// numbering; status changes are rows of `plan_status`; a plan left approved gets an `aborted`
/// row with the restart as its reason.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_ids_continue_after_a_restart_and_history_is_append_only() {
    let _one = ONE_AT_A_TIME.lock().await;
    let mut server = setup("history");
    let data = server.data.clone();
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    let p1 = make_plan(&tech, pick_and_place()).await;
    let p2 = make_plan(
        &tech,
        json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": 0.05}),
    )
    .await;
    let p3 = make_plan(
        &tech,
        json!({"task": "point_to_point", "target_m": [0.16, -0.25, 0.12], "speed_scale": 1.0}),
    )
    .await;
    let ids: Vec<String> = [&p1, &p2, &p3]
        .iter()
        .map(|p| p["id"].as_str().expect("id").to_string())
        .collect();
    let numbers: Vec<u64> = ids.iter().map(|i| plan_number(i)).collect();
    assert!(numbers.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
    // plan-3 left approved when the server dies.
    let (s, v) = tech
        .post(
            &format!("/api/plans/{}/approve", ids[2]),
            json!({"hash": p3["hash"]}),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    let before: Vec<Value> = {
        let mut out = Vec::new();
        for id in &ids {
            let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
            assert_eq!(s, 200, "{p}");
            out.push(p);
        }
        out
    };
    let mut problems = Problems::default();
    problems.check(
        before[0]["hash"] == p1["hash"] && before[0]["plans"] == p1["plans"],
        "GET plan-1 is what POST answered",
    );
    match status_rows(&data, &ids[2]) {
        Ok(rows) => problems.check(
            rows.iter().any(|(s, _)| s == "approved"),
            format!("plan_status of {} has no 'approved' row: {rows:?}", ids[2]),
        ),
        Err(e) => problems.check(false, e),
    }
    server.kill();
    let server = start_with(&data, &["--time-scale", "5"]);
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let same = |p: &Value, b: &Value| p["hash"] == b["hash"] && p["plans"] == b["plans"];
    for (id, b) in ids.iter().zip(&before) {
        let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
        problems.check(
            s == 200 && same(&p, b),
            format!(
                "{id} changed across the restart: {s}, hash {} (was {}), {:?}",
                p["hash"],
                b["hash"],
                first_difference(&p["plans"], &b["plans"], "plans")
            ),
        );
    }
    let (_, p) = tech.get(&format!("/api/plans/{}", ids[2])).await;
    problems.check(
        p["status"] == "aborted",
        format!(
            "{} left approved is {} after the restart",
            ids[2], p["status"]
        ),
    );
    match status_rows(&data, &ids[2]) {
        Ok(rows) => problems.check(
            rows.last().is_some_and(|(s, r)| {
                s == "aborted" && r.as_deref().unwrap_or("").contains("restart")
            }),
            format!(
                "plan_status of {}: want a last row aborted/restart, got {rows:?}",
                ids[2]
            ),
        ),
        Err(e) => problems.check(false, e),
    }
    // The line again, on the stored calibration: the next plan continues the numbering.
    drive_to_accepted(&tech, &train, 4, 200.0, false).await;
    let p4 = make_plan(&tech, pick_and_place()).await;
    let id4 = p4["id"].as_str().expect("id").to_string();
    problems.check(
        plan_number(&id4) > numbers[2],
        format!("the first plan after the restart is {id4}: {ids:?} existed (ids reused)"),
    );
    for (id, b) in ids.iter().zip(&before) {
        let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
        problems.check(
            s == 200 && same(&p, b),
            format!(
                "{id} changed after {id4} was made: hash {} (was {}), {:?}",
                p["hash"],
                b["hash"],
                first_difference(&p["plans"], &b["plans"], "plans")
            ),
        );
    }
    // The database: plans rows written once (hash and body as answered), statuses in rows.
    {
        let c = db(&data);
        for (id, b) in ids.iter().zip(&before) {
            let row: Result<(String, String), _> =
                c.query_row("SELECT hash, json FROM plans WHERE id = ?1", [id], |r| {
                    Ok((r.get(0)?, r.get(1)?))
                });
            match row {
                Ok((hash, text)) => problems.check(
                    Value::String(hash.clone()) == b["hash"]
                        && serde_json::from_str::<Value>(&text).ok().as_ref() == Some(&b["plans"]),
                    format!("the plans row of {id} is not the plan as answered (hash {hash})"),
                ),
                Err(e) => problems.check(false, format!("plans row of {id}: {e}")),
            }
        }
        let n: Result<i64, _> = c.query_row("SELECT COUNT(*) FROM plans", [], |r| r.get(0));
        problems.check(matches!(n, Ok(4)), format!("{n:?} plans rows, want 4"));
        let cols: Vec<String> = c
            .prepare("SELECT name FROM pragma_table_info('plan_status')")
            .and_then(|mut s| {
                s.query_map([], |r| r.get(0))
                    .and_then(|rows| rows.collect::<Result<Vec<String>, _>>())
            })
            .unwrap_or_default();
        for col in ["plan_id", "t", "status", "reason"] {
            problems.check(
                cols.iter().any(|c| c == col),
                format!("plan_status has no column {col} ({cols:?})"),
            );
        }
    }
    problems.assert_none("plan history");
}

/// An audit write that fails refuses the action it records: with the audit table refusing every
/// insert (a trigger added beside the running server, as a full disk or a broken file would), a
/// plan, a login and a release are refused with a 500 and leave nothing behind; the e-stop still
/// stops the arm (it is never refused), and says in the log that it could not be recorded. Once
/// the audit takes rows again, the same requests go through, and the plan gets the first id.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_action_whose_audit_cannot_be_written_is_refused() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("audit-refused");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    let rw = rusqlite::Connection::open(server.data.join("vlink.sqlite3")).expect("open");
    rw.busy_timeout(Duration::from_secs(5)).expect("busy");
    rw.execute_batch(
        "CREATE TRIGGER test_audit_broken BEFORE INSERT ON audit BEGIN SELECT RAISE(ABORT, 'the audit cannot be written'); END;",
    )
    .expect("trigger");
    let plans = |c: &rusqlite::Connection| -> i64 {
        c.query_row("SELECT count(*) FROM plans", [], |r| r.get(0))
            .expect("count")
    };
    let (s, v) = tech.post("/api/plans", pick_and_place()).await;
    assert_error(s, &v, 500, "internal");
    assert_eq!(tech.phase().await, "angle_accepted", "nothing changed");
    assert_eq!(plans(&rw), 0, "no plan stored without its audit row");
    let (s, v) = tech.get("/api/plans/plan-1").await;
    assert_error(s, &v, 404, "not_found");
    let (s, _, v) = try_login(&http(), &server.base, "view", PASSWORD).await;
    assert_error(s, &v, 500, "internal");
    assert!(v.get("token").is_none(), "{v}");
    let (s, v) = tech.post("/api/estop", json!({})).await;
    assert_eq!((s, v["estopped"].as_bool()), (200, Some(true)), "{v}");
    let (s, v) = tech.post("/api/estop/release", json!({})).await;
    assert_error(s, &v, 500, "internal");
    let st = tech.get("/api/state").await.1;
    assert_eq!(
        st["joints"]["estopped"], true,
        "a release that was not recorded did not happen"
    );
    let deadline = Instant::now() + Duration::from_secs(5);
    while !server.log_text().contains("could not record the e-stop") {
        assert!(Instant::now() < deadline, "{}", server.log_text());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    rw.execute_batch("DROP TRIGGER test_audit_broken;")
        .expect("drop trigger");
    let (s, v) = tech.post("/api/estop/release", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let plan = make_plan(&tech, pick_and_place()).await;
    assert_eq!(plan["id"], "plan-1", "{plan}");
    assert_eq!(plans(&rw), 1);
    let (s, _, _) = try_login(&http(), &server.base, "view", PASSWORD).await;
    assert_eq!(s, 200);
}

// ---------------------------------------------------------------------------------------------
// 3. E-stop first.

/// Five failures for one user from one address lock that pair out (429 `too_many_attempts`,
/// Retry-After 1..=30 s) while the real user logs in from another address, open sessions work and
/// e-stop answers; 30 failures from one address lock every login from it; under a flood of wrong
/// passwords from 8 addresses the e-stop answers 200, the real user logs in from 127.0.0.2 and
/// the attackers get 429 with a Retry-After; the second lockout is longer (31..=60 s).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failed_logins_are_throttled_but_not_the_estop_or_the_real_user() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("throttle");
    for i in 1..=6 {
        add_user(&data, &format!("a{i}"), "viewer");
    }
    let server = start_with(&data, &["--time-scale", "5"]);
    let b = server.base.clone();
    let tech = Client::login(&b, "tech").await;
    let view = Client::login(&b, "view").await;
    let local = http();
    // Five failures for tech from 127.0.0.1, then 429 even with the right password.
    for _ in 0..5 {
        let (s, _, v) = try_login(&local, &b, "tech", "wrong password").await;
        assert_error(s, &v, 401, "bad_credentials");
    }
    let (s, h, v) = try_login(&local, &b, "tech", "wrong password").await;
    let locked_at = Instant::now();
    assert_error(s, &v, 429, "too_many_attempts");
    let first: u64 = h
        .get("retry-after")
        .and_then(|r| r.to_str().ok())
        .and_then(|r| r.trim().parse().ok())
        .expect("Retry-After in whole seconds");
    assert!((1..=30).contains(&first), "first lockout {first} s");
    let (s, _, v) = try_login(&local, &b, "tech", PASSWORD).await;
    assert_error(s, &v, 429, "too_many_attempts");
    // The real user from another address, the open sessions, and the e-stop.
    let from2 = http_from(loopback(2));
    let (s, _, v) = try_login(&from2, &b, "tech", PASSWORD).await;
    assert_eq!(
        s, 200,
        "tech from 127.0.0.2 while 127.0.0.1 is locked out: {v}"
    );
    assert_eq!(tech.get("/api/state").await.0, 200, "an open session");
    let (s, v) = tech.post("/api/estop", json!({})).await;
    assert_eq!(s, 200, "e-stop from the locked-out address: {v}");
    // Per address: 30 failures (5 each for six users) from 127.0.0.4, then every login from it.
    let from4 = http_from(loopback(4));
    for i in 1..=6 {
        for _ in 0..5 {
            let (s, _, v) = try_login(&from4, &b, &format!("a{i}"), "wrong password").await;
            assert_error(s, &v, 401, "bad_credentials");
        }
    }
    for user in ["view", "train"] {
        let (s, h, v) = try_login(&from4, &b, user, PASSWORD).await;
        assert_error(s, &v, 429, "too_many_attempts");
        assert!(h.get("retry-after").is_some(), "{user}: no Retry-After");
    }
    let (s, _, v) = try_login(&from2, &b, "view", PASSWORD).await;
    assert_eq!(s, 200, "view from 127.0.0.2: {v}");
    // A flood: 8 loops of wrong passwords from 127.0.0.10..17, while the viewer e-stops every
    // 250 ms (for 5 s) and the technician logs in from 127.0.0.2. Each loop goes on until the
    // e-stops and the login are done and it has been throttled (by count, not by time: a loaded
    // machine hashes fewer passwords a second), at most 400 tries or 120 s.
    let stop_at = Instant::now() + Duration::from_secs(5);
    let give_up = Instant::now() + Duration::from_secs(120);
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut attackers = Vec::new();
    for k in 0..8u8 {
        let b = b.clone();
        let done = done.clone();
        attackers.push(tokio::spawn(async move {
            let c = http_from(loopback(10 + k));
            let mut seen: Vec<(u16, Option<u64>, Value)> = Vec::new();
            for n in 0..400 {
                let throttled = seen.iter().any(|(s, _, _)| *s == 429);
                if (done.load(std::sync::atomic::Ordering::Acquire) && throttled)
                    || Instant::now() > give_up
                {
                    break;
                }
                let user = ["tech", "view", "train", "a1"][n % 4];
                let r = c
                    .post(format!("{b}/api/session"))
                    .json(&json!({"user": user, "password": format!("guess {n}")}))
                    .send()
                    .await;
                let Ok(r) = r else {
                    seen.push((0u16, None, Value::Null));
                    continue;
                };
                let status = r.status().as_u16();
                let retry = r
                    .headers()
                    .get("retry-after")
                    .and_then(|v| v.to_str().ok())
                    .and_then(|v| v.trim().parse::<u64>().ok());
                let v: Value = r.json().await.unwrap_or(Value::Null);
                seen.push((status, retry, v));
            }
            seen
        }));
    }
    let estops = async {
        let mut out = Vec::new();
        while Instant::now() < stop_at && out.len() < 40 {
            out.push(view.post("/api/estop", json!({})).await.0);
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
        out
    };
    let real = async {
        tokio::time::sleep(Duration::from_secs(2)).await;
        try_login(&from2, &b, "tech", PASSWORD).await
    };
    let (estops, (real_status, _, real_body)) = tokio::join!(estops, real);
    done.store(true, std::sync::atomic::Ordering::Release);
    let mut seen = Vec::new();
    for a in attackers {
        seen.extend(a.await.expect("attacker"));
    }
    assert!(estops.len() >= 5, "{estops:?}");
    assert!(
        estops.iter().all(|&s| s == 200),
        "e-stop during the flood: {estops:?}"
    );
    assert_eq!(
        real_status, 200,
        "the real user during the flood: {real_body}"
    );
    assert!(
        seen.iter().all(|(s, _, _)| *s == 401 || *s == 429),
        "the attackers got {:?}",
        seen.iter().map(|(s, _, _)| *s).collect::<Vec<_>>()
    );
    let throttled: Vec<_> = seen.iter().filter(|(s, _, _)| *s == 429).collect();
    assert!(!throttled.is_empty(), "no attacker was throttled");
    for (_, retry, v) in &throttled {
        assert!(retry.is_some_and(|r| r >= 1), "429 without Retry-After");
        assert_eq!(v["error"], "too_many_attempts", "{v}");
    }
    eprintln!(
        "flood: {} attempts, {} throttled, {} e-stops",
        seen.len(),
        throttled.len(),
        estops.len()
    );
    // The second lockout for tech from 127.0.0.1 is longer: after the first ends, at most 6 more
    // failures bring a 429 whose Retry-After is 31..=60 s.
    let wait = Duration::from_secs(first) + Duration::from_millis(700);
    if let Some(rest) = wait.checked_sub(locked_at.elapsed()) {
        tokio::time::sleep(rest).await;
    }
    let mut second = None;
    for _ in 0..6 {
        let (s, h, v) = try_login(&local, &b, "tech", "wrong password").await;
        if s == 429 {
            assert_eq!(v["error"], "too_many_attempts", "{v}");
            second = h
                .get("retry-after")
                .and_then(|r| r.to_str().ok())
                .and_then(|r| r.trim().parse::<u64>().ok());
            break;
        }
        assert_error(s, &v, 401, "bad_credentials");
    }
    let second = second.expect("a second lockout with a Retry-After");
    assert!(
        (31..=60).contains(&second),
        "the second lockout is {second} s (the first {first} s): it doubles"
    );
}

// ---------------------------------------------------------------------------------------------
// 4. Origin and content type.

/// A request with only the session cookie, from `origin` (None: no Origin header), with
/// `content_type` and `body`.
async fn cookie_request(
    base: &str,
    cookie: &str,
    method: reqwest::Method,
    path: &str,
    origin: Option<&str>,
    content_type: &str,
    body: &str,
) -> (u16, Value) {
    let mut rq = http()
        .request(method, format!("{base}{path}"))
        .header("cookie", cookie)
        .header("content-type", content_type)
        .body(body.to_string());
    if let Some(o) = origin {
        rq = rq.header("origin", o);
    }
    let r = rq.send().await.expect("request");
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

/// Cookie-authenticated state changes need the server's own Origin and a JSON body; a foreign
/// Origin is refused on every state-changing method whatever the authentication; bearer tokens
/// need no Origin; allowed_origins and https://<Host> count as own.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cross_origin_and_non_json_cookie_requests_are_refused() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (root, data) = users("origin");
    let config = root.join("vlink.toml");
    std::fs::write(
        &config,
        "allowed_origins = [\"http://console.example:8443\"]\n",
    )
    .expect("config");
    let server = start_with(
        &data,
        &["--time-scale", "5", "--config", &config.to_string_lossy()],
    );
    let b = server.base.clone();
    let tech = Client::login(&b, "tech").await;
    let train = Client::login(&b, "train").await;
    let evil = "http://127.0.0.1:9999";
    let own = b.clone();
    let form = "application/x-www-form-urlencoded";
    let js = "application/json";
    use reqwest::Method as M;
    let targets: Vec<(M, &str, &Client)> = vec![
        (M::POST, "/api/plans/plan-1/execute", &tech),
        (M::POST, "/api/estop/release", &tech),
        (M::POST, "/api/sim/reset", &train),
        (M::DELETE, "/api/faults", &train),
    ];
    let mut problems = Problems::default();
    for (m, path, who) in &targets {
        let (s, v) =
            cookie_request(&b, &who.cookie, m.clone(), path, Some(evil), form, "a=1").await;
        problems.error(
            &format!("{m} {path}, cookie, Origin {evil}, form"),
            s,
            &v,
            403,
            "cross_origin",
        );
        let (s, v) =
            cookie_request(&b, &who.cookie, m.clone(), path, Some(&own), form, "a=1").await;
        problems.error(
            &format!("{m} {path}, cookie, own Origin, form"),
            s,
            &v,
            403,
            "content_type",
        );
        let (s, v) = cookie_request(&b, &who.cookie, m.clone(), path, None, js, "{}").await;
        problems.error(
            &format!("{m} {path}, cookie, no Origin, JSON"),
            s,
            &v,
            403,
            "cross_origin",
        );
        let (s, v) = cookie_request(&b, &who.cookie, m.clone(), path, Some(&own), js, "{}").await;
        problems.check(
            s != 403 && s != 401,
            format!("{m} {path}, cookie, own Origin, JSON: {s} {v}"),
        );
    }
    // A read with the cookie and no Origin (what a browser sends on its own page) is answered.
    let r = http()
        .get(format!("{b}/api/state"))
        .header("cookie", &tech.cookie)
        .send()
        .await
        .expect("state");
    problems.check(
        r.status() == 200,
        format!("GET /api/state with the cookie: {}", r.status()),
    );
    // Bearer tokens: no Origin needed, any content type; a foreign Origin refused.
    let bearer = |m: M, path: &str, origin: Option<&str>| {
        let mut rq = http()
            .request(m, format!("{b}{path}"))
            .bearer_auth(&tech.token)
            .header("content-type", form)
            .body("a=1");
        if let Some(o) = origin {
            rq = rq.header("origin", o.to_string());
        }
        async move {
            let r = rq.send().await.expect("request");
            let s = r.status().as_u16();
            (s, r.json::<Value>().await.unwrap_or(Value::Null))
        }
    };
    let (s, v) = bearer(M::POST, "/api/estop/release", None).await;
    problems.check(
        s == 409,
        format!("bearer, no Origin, form: want 409 (nothing stopped), got {s} {v}"),
    );
    let (s, v) = bearer(M::POST, "/api/estop/release", Some(evil)).await;
    problems.error("bearer, Origin evil", s, &v, 403, "cross_origin");
    for origin in [
        own.clone(),
        own.replacen("http://", "https://", 1),
        "http://console.example:8443".to_string(),
    ] {
        let (s, v) = bearer(M::POST, "/api/estop/release", Some(&origin)).await;
        problems.check(
            s == 409,
            format!("bearer, Origin {origin}: want 409, got {s} {v}"),
        );
    }
    let (s, v) = bearer(M::PATCH, "/api/state", Some(evil)).await;
    problems.error("PATCH with Origin evil", s, &v, 403, "cross_origin");
    let (s, v) = bearer(M::PUT, "/api/plans", Some(evil)).await;
    problems.error("PUT with Origin evil", s, &v, 403, "cross_origin");
    // No authentication at all: a cross-site login is refused too.
    let r = http()
        .post(format!("{b}/api/session"))
        .header("origin", evil)
        .json(&json!({"user": "tech", "password": PASSWORD}))
        .send()
        .await
        .expect("login");
    let s = r.status().as_u16();
    let v: Value = r.json().await.unwrap_or(Value::Null);
    problems.error("login with Origin evil", s, &v, 403, "cross_origin");
    // Logging out from another site is refused, and the session goes on.
    let (s, v) = bearer(M::DELETE, "/api/session", Some(evil)).await;
    problems.error(
        "DELETE /api/session with Origin evil",
        s,
        &v,
        403,
        "cross_origin",
    );
    problems.check(
        tech.get("/api/state").await.0 == 200,
        "the session survives a cross-site logout",
    );
    problems.assert_none("origin and content type");
}

// ---------------------------------------------------------------------------------------------
// 5. Tokens.

/// `?token=` is refused on REST (401 `unauthorized`) and works on the two WebSocket upgrades;
/// the header and the cookie work on REST.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_query_token_opens_websockets_only() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("query-token");
    let b = server.base.clone();
    let tech = Client::login(&b, "tech").await;
    let c = http();
    for (m, path) in [
        (reqwest::Method::GET, "/api/state"),
        (reqwest::Method::GET, "/api/audit"),
        (reqwest::Method::POST, "/api/estop"),
    ] {
        let r = c
            .request(m.clone(), format!("{b}{path}?token={}", tech.token))
            .json(&json!({}))
            .send()
            .await
            .expect("request");
        let s = r.status().as_u16();
        let v: Value = r.json().await.unwrap_or(Value::Null);
        assert_error(s, &v, 401, "unauthorized");
    }
    assert_eq!(tech.get("/api/state").await.0, 200, "bearer");
    let r = c
        .get(format!("{b}/api/state"))
        .header("cookie", &tech.cookie)
        .send()
        .await
        .expect("cookie");
    assert_eq!(r.status(), 200, "cookie");
    for path in ["/ws/state", "/ws/camera"] {
        let mut ws = ws_connect(&b, path, &tech.token).await;
        assert!(
            ws_alive(&mut ws, Duration::from_secs(5)).await,
            "{path}?token= streams"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// 6. Sessions.

/// Tokens are kept as SHA-256 hex: the token itself is in none of the database's files; the data
/// directory is created 0700 and the database files are 0600, also fixed at start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_tokens_are_hashed_and_the_data_is_private() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (root, data) = scratch("private");
    let mode = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.permissions().mode() & 0o777)
            .unwrap_or(0)
    };
    let mut problems = Problems::default();
    add_user(&data, "tech", "technician");
    problems.check(
        mode(&data) == 0o700,
        format!("the data dir made by user add is {:o}", mode(&data)),
    );
    let db_file = data.join("vlink.sqlite3");
    problems.check(
        mode(&db_file) == 0o600,
        format!("vlink.sqlite3 made by user add is {:o}", mode(&db_file)),
    );
    // Loosen the files of the existing database: the server tightens them at start.
    for f in ["vlink.sqlite3", "vlink.sqlite3-wal", "vlink.sqlite3-shm"] {
        let p = data.join(f);
        if p.exists() {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        }
    }
    let server = start_with(&data, &["--time-scale", "5"]);
    let tech = Client::login(&server.base, "tech").await;
    assert_eq!(tech.get("/api/state").await.0, 200);
    for f in ["vlink.sqlite3", "vlink.sqlite3-wal", "vlink.sqlite3-shm"] {
        let p = data.join(f);
        problems.check(p.exists(), format!("{f} missing while serving (WAL)"));
        problems.check(
            !p.exists() || mode(&p) == 0o600,
            format!("{f} is {:o} while serving", mode(&p)),
        );
    }
    // The token is in no file; its SHA-256 is in the sessions table.
    for f in ["vlink.sqlite3", "vlink.sqlite3-wal"] {
        let bytes = std::fs::read(data.join(f)).unwrap_or_default();
        let found = bytes
            .windows(tech.token.len())
            .any(|w| w == tech.token.as_bytes());
        problems.check(!found, format!("the session token is in {f} as it is"));
    }
    let hashed = format!("{:x}", sha2::Sha256::digest(tech.token.as_bytes()));
    let stored: Vec<String> = {
        let c = db(&data);
        let mut st = c
            .prepare("SELECT * FROM auth_sessions")
            .expect("auth_sessions");
        let n = st.column_count();
        st.query_map([], |r| {
            Ok((0..n)
                .filter_map(|i| r.get::<_, String>(i).ok())
                .collect::<Vec<_>>())
        })
        .expect("rows")
        .filter_map(Result::ok)
        .flatten()
        .collect()
    };
    problems.check(
        stored.iter().any(|v| v.eq_ignore_ascii_case(&hashed)),
        "no session row holds the token's SHA-256 hex",
    );
    drop(server);
    // A data directory the server creates itself.
    let fresh = root.join("fresh");
    let server = start_with(&fresh, &["--time-scale", "5"]);
    problems.check(
        mode(&fresh) == 0o700,
        format!("the data dir made by serve is {:o}", mode(&fresh)),
    );
    let p = fresh.join("vlink.sqlite3");
    problems.check(
        mode(&p) == 0o600,
        format!("vlink.sqlite3 made by serve is {:o}", mode(&p)),
    );
    drop(server);
    problems.assert_none("tokens and file modes");
}

/// Polls `GET /api/state` with `c` every `every` until it is refused or `within` passes: when
/// it was first refused (since `since`) and the refusal.
async fn refused_after(
    c: &Client,
    since: Instant,
    every: Duration,
    within: Duration,
) -> Option<(Duration, u16, Value)> {
    while since.elapsed() < within {
        let (s, v) = c.get("/api/state").await;
        if s != 200 {
            return Some((since.elapsed(), s, v));
        }
        tokio::time::sleep(every).await;
    }
    None
}

fn expired(s: u16, v: &Value) -> bool {
    s == 401
        && v["error"] == "unauthorized"
        && v["detail"]
            .as_str()
            .unwrap_or("")
            .to_lowercase()
            .contains("expired")
}

/// Idle and absolute session expiry, set by the environment, the TOML file and the flags (flags
/// over the environment): an expired session is 401 `unauthorized` "expired", and its WebSocket
/// is closed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_expire_idle_and_absolute() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (root, data) = users("expiry");
    // The environment: idle 1 s, at most 3 s.
    {
        let server = start_full(
            &data,
            &["--time-scale", "5"],
            &[
                ("VLINK_SESSION_IDLE_SECS", "1"),
                ("VLINK_SESSION_MAX_SECS", "3"),
            ],
        );
        let idle = Client::login(&server.base, "view").await;
        let t0 = Instant::now();
        let busy = Client::login(&server.base, "tech").await;
        // One session left alone for 2.2 s; the other used every 0.3 s meanwhile, which keeps it
        // past the idle limit until the absolute one.
        let idle_check = async {
            tokio::time::sleep(Duration::from_millis(2200)).await;
            idle.get("/api/state").await
        };
        let ((s, v), refused) = tokio::join!(
            idle_check,
            refused_after(
                &busy,
                t0,
                Duration::from_millis(300),
                Duration::from_secs(6)
            )
        );
        assert!(
            expired(s, &v),
            "idle 2.2 s with VLINK_SESSION_IDLE_SECS=1: {s} {v}"
        );
        let refused = refused.expect("the used session expires at VLINK_SESSION_MAX_SECS=3");
        assert!(
            refused.0 >= Duration::from_millis(2200) && expired(refused.1, &refused.2),
            "{refused:?}"
        );
    }
    // The TOML file: idle 1 s.
    {
        let config = root.join("vlink.toml");
        std::fs::write(&config, "session_idle_secs = 1\nsession_max_secs = 100\n").expect("toml");
        let server = start_with(
            &data,
            &["--time-scale", "5", "--config", &config.to_string_lossy()],
        );
        let idle = Client::login(&server.base, "view").await;
        tokio::time::sleep(Duration::from_millis(2200)).await;
        let (s, v) = idle.get("/api/state").await;
        assert!(
            expired(s, &v),
            "idle 2.2 s with session_idle_secs = 1: {s} {v}"
        );
    }
    // The flags, over the environment; expiry closes the session's WebSocket.
    let server = start_full(
        &data,
        &[
            "--time-scale",
            "5",
            "--session-idle-secs",
            "1",
            "--session-max-secs",
            "3",
        ],
        &[
            ("VLINK_SESSION_IDLE_SECS", "100"),
            ("VLINK_SESSION_MAX_SECS", "100"),
        ],
    );
    let t0 = Instant::now();
    let tech = Client::login(&server.base, "tech").await;
    let mut ws = ws_connect(&server.base, "/ws/state", &tech.token).await;
    let idle = Client::login(&server.base, "view").await;
    tokio::time::sleep(Duration::from_millis(2200)).await;
    let (s, v) = idle.get("/api/state").await;
    assert!(
        expired(s, &v),
        "idle 2.2 s with --session-idle-secs 1: {s} {v}"
    );
    // Within the absolute limit (3 s) and a second, plus 1.5 s of slack.
    let left = Duration::from_millis(5500).saturating_sub(t0.elapsed());
    assert!(
        ws_end(&mut ws, left).await.is_some(),
        "the expired session's WebSocket is still open {:?} after the login",
        t0.elapsed()
    );
    let (s, v) = tech.get("/api/state").await;
    assert!(expired(s, &v), "after --session-max-secs 3: {s} {v}");
}

/// Logging out closes that session's open WebSockets (within a second; 2 s allowed), and only
/// that session's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn logout_closes_the_sessions_websockets() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("logout-ws");
    let b = server.base.clone();
    let a = Client::login(&b, "view").await;
    let other = Client::login(&b, "view").await;
    let mut state = ws_connect(&b, "/ws/state", &a.token).await;
    let mut camera = ws_connect(&b, "/ws/camera", &a.token).await;
    let mut theirs = ws_connect(&b, "/ws/state", &other.token).await;
    assert!(ws_alive(&mut state, Duration::from_secs(3)).await);
    assert!(ws_alive(&mut camera, Duration::from_secs(3)).await);
    let (s, v) = a.delete("/api/session").await;
    assert_eq!(s, 204, "{v}");
    let (st, cam) = tokio::join!(
        ws_end(&mut state, Duration::from_secs(2)),
        ws_end(&mut camera, Duration::from_secs(2))
    );
    assert!(st.is_some(), "/ws/state still open 2 s after the logout");
    assert!(cam.is_some(), "/ws/camera still open 2 s after the logout");
    assert!(
        ws_alive(&mut theirs, Duration::from_secs(2)).await,
        "another session's socket keeps streaming"
    );
    assert_eq!(other.get("/api/state").await.0, 200);
}

/// A request refused before its body is read (here a 401 for a 60 KiB plan request without a
/// token) leaves its keep-alive connection usable: the next request on it is answered. A
/// connection closed under a client about to reuse it, without a word, is one way finding 12's
/// "closed the connection without a response" can happen.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_refusal_before_the_body_is_read_leaves_the_connection_usable() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("keepalive");
    let mut s = connect_from(loopback(1), server.addr).await;
    let body = format!(
        "{{\"task\": \"point_to_point\", \"target_m\": [0.2, 0.0, 0.3], \"pad\": \"{}\"}}",
        "x".repeat(60 * 1024)
    );
    let head = format!(
        "POST /api/plans HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        server.addr,
        body.len()
    );
    s.write_all(head.as_bytes()).await.expect("head");
    s.write_all(body.as_bytes()).await.expect("body");
    let (first, closed) = read_response(&mut s, Duration::from_secs(5)).await;
    assert_eq!(first.status, 401);
    assert!(!closed, "the connection closed after the refusal");
    s.write_all(format!("GET /api/health HTTP/1.1\r\nHost: {}\r\n\r\n", server.addr).as_bytes())
        .await
        .expect("second request");
    let (second, _) = read_response(&mut s, Duration::from_secs(5)).await;
    assert_eq!(
        second.status, 200,
        "the second request on the connection was not answered"
    );
}

// ---------------------------------------------------------------------------------------------
// 7. Every error is JSON.

fn security_headers(problems: &mut Problems, what: &str, r: &Raw, api: bool) {
    for (name, want) in [
        ("referrer-policy", "no-referrer"),
        ("x-frame-options", "DENY"),
        ("x-content-type-options", "nosniff"),
    ] {
        problems.check(
            r.header(name).is_some_and(|v| v.eq_ignore_ascii_case(want)),
            format!("{what}: {name} is {:?}, want {want}", r.header(name)),
        );
    }
    if api {
        problems.check(
            r.header("cache-control")
                .is_some_and(|v| v.contains("no-store")),
            format!("{what}: cache-control is {:?}", r.header("cache-control")),
        );
    }
}

fn json_error(problems: &mut Problems, what: &str, r: &Raw, status: u16, code: &str) {
    let v = r.json();
    problems.check(
        r.status == status && v["error"] == code && v["detail"].is_string(),
        format!("{what}: want {status} JSON {code}, got {}", r.describe()),
    );
    problems.check(
        r.header("content-type")
            .is_some_and(|c| c.starts_with("application/json")),
        format!("{what}: content-type {:?}", r.header("content-type")),
    );
}

/// Bodies over 64 KiB (Content-Length or chunked) are 413 JSON `too_large`; a method a path does
/// not have is 405 JSON `method_not_allowed` with Allow; a bad path parameter is 400 JSON
/// `bad_path`; unknown API paths and paths with an empty segment are 404 JSON, never a redirect to
/// `//...`; every response has the security headers, every API response Cache-Control: no-store.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_error_is_json_with_the_security_headers() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (root, data) = users("json-errors");
    let web = root.join("web");
    std::fs::create_dir_all(web.join("vendor")).expect("web dir");
    std::fs::write(web.join("index.html"), "<h1>console</h1>").expect("index");
    std::fs::write(web.join("vendor").join("lib.js"), "export {};").expect("vendor");
    let server = start_with(
        &data,
        &["--time-scale", "5", "--web-dir", &web.to_string_lossy()],
    );
    let tech = Client::login(&server.base, "tech").await;
    let host = server.addr.to_string();
    let auth = format!("Authorization: Bearer {}\r\n", tech.token);
    let get = |path: &str, with_auth: bool| {
        format!(
            "GET {path} HTTP/1.1\r\nHost: {host}\r\n{}Connection: close\r\n\r\n",
            if with_auth { auth.as_str() } else { "" }
        )
    };
    let mut problems = Problems::default();
    let addr = server.addr;
    // Large bodies.
    let big = format!(
        "{{\"user\": \"{}\", \"password\": \"p\"}}",
        "x".repeat(70 * 1024)
    );
    let r = raw_request(
        addr,
        &format!(
            "POST /api/session HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            big.len()
        ),
        big.as_bytes(),
    )
    .await;
    json_error(
        &mut problems,
        "70 KiB with Content-Length",
        &r,
        413,
        "too_large",
    );
    security_headers(&mut problems, "413", &r, true);
    let mut chunked = Vec::new();
    let piece = "y".repeat(4096);
    chunked.extend_from_slice(b"1000\r\n");
    chunked.extend_from_slice(format!("{{\"task\": \"{}", &piece[..4096 - 10]).as_bytes());
    chunked.extend_from_slice(b"\r\n");
    for _ in 0..17 {
        chunked.extend_from_slice(format!("1000\r\n{piece}\r\n").as_bytes());
    }
    chunked.extend_from_slice(b"0\r\n\r\n");
    let r = raw_request(
        addr,
        &format!(
            "POST /api/plans HTTP/1.1\r\nHost: {host}\r\n{auth}Content-Type: application/json\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
        ),
        &chunked,
    )
    .await;
    json_error(&mut problems, "72 KiB chunked", &r, 413, "too_large");
    // Methods a path does not have.
    for (method, path, allow) in [
        ("PUT", "/api/state", "GET"),
        ("DELETE", "/api/plans", "POST"),
        ("GET", "/api/estop", "POST"),
    ] {
        let r = raw_request(
            addr,
            &format!(
                "{method} {path} HTTP/1.1\r\nHost: {host}\r\n{auth}Content-Length: 0\r\nConnection: close\r\n\r\n"
            ),
            b"",
        )
        .await;
        json_error(
            &mut problems,
            &format!("{method} {path}"),
            &r,
            405,
            "method_not_allowed",
        );
        problems.check(
            r.header("allow").is_some_and(|a| a.contains(allow)),
            format!("{method} {path}: Allow {:?}", r.header("allow")),
        );
        security_headers(&mut problems, &format!("{method} {path}"), &r, true);
    }
    // Path parameters that are not UTF-8 or not ids.
    for path in ["/api/plans/plan-%ff", "/api/recordings/rec-%ff"] {
        let r = raw_request(addr, &get(path, true), b"").await;
        json_error(&mut problems, path, &r, 400, "bad_path");
        security_headers(&mut problems, path, &r, true);
    }
    // Unknown API paths, and empty segments: JSON 404s, never a redirect to `//...`.
    for path in [
        "/api/nothing",
        "/api//state",
        "//vendor",
        "//vendor/",
        "/api//health",
    ] {
        let r = raw_request(addr, &get(path, true), b"").await;
        json_error(&mut problems, path, &r, 404, "not_found");
        problems.check(
            !r.header("location").is_some_and(|l| l.starts_with("//")),
            format!("{path}: redirects to {:?}", r.header("location")),
        );
        security_headers(&mut problems, path, &r, path.starts_with("/api/"));
    }
    // The usual answers carry the headers too.
    for (path, with_auth, status, api) in [
        ("/", false, 200, false),
        ("/vendor/lib.js", false, 200, false),
        ("/api/health", false, 200, true),
        ("/api/state", true, 200, true),
        ("/api/state", false, 401, true),
    ] {
        let r = raw_request(addr, &get(path, with_auth), b"").await;
        problems.check(r.status == status, format!("GET {path}: {}", r.describe()));
        security_headers(&mut problems, &format!("GET {path} ({status})"), &r, api);
    }
    assert_eq!(tech.get("/api/health").await.0, 200);
    problems.assert_none("JSON errors and headers");
}

// ---------------------------------------------------------------------------------------------
// 8. Timeouts and connections.

/// One full keep-alive request on `s`: the answer's status (0: none) and whether the server closed.
async fn health_on(s: &mut TcpStream, host: &str) -> (u16, bool) {
    let rq = format!("GET /api/health HTTP/1.1\r\nHost: {host}\r\n\r\n");
    if s.write_all(rq.as_bytes()).await.is_err() {
        return (0, true);
    }
    let (r, closed) = read_response(s, Duration::from_secs(3)).await;
    (r.status, closed)
}

/// At most 64 open connections per client address: the 65th from 127.0.0.3 is closed at once
/// without an answer while 127.0.0.1 is served, and a freed slot serves again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_address_gets_at_most_64_connections() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("conn-limit");
    let host = server.addr.to_string();
    let mut open = Vec::new();
    for i in 0..64 {
        let mut s = connect_from(loopback(3), server.addr).await;
        let (status, closed) = health_on(&mut s, &host).await;
        assert!(status == 200 && !closed, "connection {i}: {status}");
        open.push(s);
    }
    let mut extra = connect_from(loopback(3), server.addr).await;
    let (status, closed) = health_on(&mut extra, &host).await;
    assert!(
        status == 0 && closed,
        "the 65th connection from 127.0.0.3: answered {status}, closed {closed}"
    );
    let r = http()
        .get(format!("{}/api/health", server.base))
        .send()
        .await
        .expect("health from 127.0.0.1");
    assert_eq!(r.status(), 200, "another address is unaffected");
    // One closed: a new connection from 127.0.0.3 is served again (the server may take a moment
    // to notice the close).
    drop(open.pop());
    let deadline = Instant::now() + Duration::from_secs(3);
    let mut served = false;
    while !served && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let mut s = connect_from(loopback(3), server.addr).await;
        served = health_on(&mut s, &host).await.0 == 200;
    }
    assert!(served, "a freed slot serves again");
    // The 63 others are still served.
    let (status, _) = health_on(&mut open[0], &host).await;
    assert_eq!(status, 200);
}

/// Reads until the server closes `s` (EOF or reset): after how long, or None within `within`.
async fn closed_within(s: &mut TcpStream, within: Duration) -> Option<Duration> {
    let start = Instant::now();
    let deadline = tokio::time::Instant::now() + within;
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout_at(deadline, s.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(start.elapsed()),
            Ok(Ok(_)) => {} // e.g. a 408 before the close
        }
    }
}

/// A WebSocket on `/ws/state` opened by hand from 127.0.0.9 that sends nothing after its handshake
/// (no Pong, no Close) and reads everything: how long after the handshake the server dropped it
/// (a Close frame or the end of the connection), or None within `within`.
async fn unanswering_ws_dropped(
    addr: SocketAddr,
    token: &str,
    within: Duration,
) -> Result<Option<Duration>, String> {
    let mut s = connect_from(loopback(9), addr).await;
    let rq = format!(
        "GET /ws/state?token={token} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\
         Sec-WebSocket-Version: 13\r\n\r\n"
    );
    s.write_all(rq.as_bytes())
        .await
        .map_err(|e| format!("upgrade request: {e}"))?;
    let mut buf = Vec::new();
    let mut chunk = vec![0u8; 65536];
    let head_deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    let end = loop {
        if let Some(e) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break e;
        }
        match tokio::time::timeout_at(head_deadline, s.read(&mut chunk)).await {
            Ok(Ok(n)) if n > 0 => buf.extend_from_slice(&chunk[..n]),
            other => return Err(format!("no upgrade answer: {other:?}")),
        }
    };
    let head = String::from_utf8_lossy(&buf[..end]).to_string();
    if !head.starts_with("HTTP/1.1 101") {
        return Err(format!("not upgraded: {head}"));
    }
    let start = Instant::now();
    let mut frames = buf[end + 4..].to_vec();
    let deadline = tokio::time::Instant::now() + within;
    loop {
        // Server frames are unmasked: FIN/opcode, length (7 bits, or 16 or 64 bits), payload.
        while frames.len() >= 2 {
            let opcode = frames[0] & 0x0f;
            let (len, at): (usize, usize) = match frames[1] & 0x7f {
                126 if frames.len() >= 4 => {
                    (usize::from(u16::from_be_bytes([frames[2], frames[3]])), 4)
                }
                127 if frames.len() >= 10 => {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(&frames[2..10]);
                    (
                        usize::try_from(u64::from_be_bytes(b)).unwrap_or(usize::MAX),
                        10,
                    )
                }
                126 | 127 => break,
                n => (usize::from(n), 2),
            };
            if opcode == 8 {
                return Ok(Some(start.elapsed()));
            }
            if frames.len() < at.saturating_add(len) {
                break;
            }
            frames.drain(..at + len);
        }
        match tokio::time::timeout_at(deadline, s.read(&mut chunk)).await {
            Err(_) => return Ok(None),
            Ok(Ok(0)) | Ok(Err(_)) => return Ok(Some(start.elapsed())),
            Ok(Ok(n)) => frames.extend_from_slice(&chunk[..n]),
        }
    }
}

/// With the defaults: a half-sent header and a silent connection are closed after the 10 s header
/// timeout (20 s allowed); a WebSocket gets a Ping within the 10 s interval (15 s allowed) and,
/// answered by its client, stays open; one whose client answers nothing is dropped 30 s after
/// (20-45 s allowed).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_and_silent_connections_are_closed_and_websockets_pinged() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("slow");
    let tech = Client::login(&server.base, "tech").await;
    let host = server.addr.to_string();
    let mut half = connect_from(loopback(6), server.addr).await;
    half.write_all(format!("GET /api/health HTTP/1.1\r\nHost: {host}\r\n").as_bytes())
        .await
        .expect("half a header");
    let mut silent = connect_from(loopback(7), server.addr).await;
    let mut ws = ws_connect(&server.base, "/ws/state", &tech.token).await;
    let opened = Instant::now();
    let unanswering_done = AtomicBool::new(false);
    let unanswering = async {
        let r = unanswering_ws_dropped(server.addr, &tech.token, Duration::from_secs(45)).await;
        unanswering_done.store(true, Ordering::Relaxed);
        r
    };
    // The answering client reads (and so answers every Ping) until the other one is settled.
    let answering = async {
        let hard = tokio::time::Instant::now() + Duration::from_secs(50);
        let mut first_ping = None;
        let mut ended = None;
        while !unanswering_done.load(Ordering::Relaxed) {
            match tokio::time::timeout_at(hard, ws.next()).await {
                Ok(Some(Ok(Message::Ping(_)))) => {
                    first_ping.get_or_insert(opened.elapsed());
                }
                Ok(Some(Ok(Message::Text(_)))) | Ok(Some(Ok(Message::Binary(_)))) => {}
                Ok(Some(Ok(_))) => {}
                other => {
                    ended = Some(format!("{other:?} after {:?}", opened.elapsed()));
                    break;
                }
            }
        }
        (first_ping, ended)
    };
    let (h, s, dropped, (first_ping, ended)) = tokio::join!(
        closed_within(&mut half, Duration::from_secs(20)),
        closed_within(&mut silent, Duration::from_secs(20)),
        unanswering,
        answering
    );
    assert!(h.is_some(), "a half-sent header still open after 20 s");
    assert!(s.is_some(), "a silent connection still open after 20 s");
    assert!(
        h.is_some_and(|d| d >= Duration::from_secs(5)),
        "a half-sent header closed after {h:?}: before its 10 s"
    );
    assert!(
        first_ping.is_some_and(|t| t <= Duration::from_secs(15)),
        "/ws/state's first Ping came at {first_ping:?} (every 10 s, 15 s allowed)"
    );
    let dropped = dropped.expect("the unanswering WebSocket");
    assert!(
        dropped.is_some_and(|d| d >= Duration::from_secs(20)),
        "a WebSocket whose client answers nothing: dropped after {dropped:?} (30 s, 20-45 s allowed)"
    );
    assert!(ended.is_none(), "the answering WebSocket ended: {ended:?}");
    assert!(
        ws_alive(&mut ws, Duration::from_secs(2)).await,
        "the answering WebSocket stays open"
    );
}

/// The flags: `--header-timeout-secs 2` closes a silent connection, `--idle-timeout-secs 3` an idle
/// keep-alive one (10 s of slack each), `--max-connections-per-client 5` refuses the sixth.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_timeout_and_connection_flags_apply() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("conn-flags");
    let server = start_with(
        &data,
        &[
            "--time-scale",
            "5",
            "--header-timeout-secs",
            "2",
            "--idle-timeout-secs",
            "3",
            "--max-connections-per-client",
            "5",
        ],
    );
    let host = server.addr.to_string();
    // Five from 127.0.0.3 are served, the sixth is closed unanswered, 127.0.0.1 is served.
    let mut five = Vec::new();
    for i in 0..5 {
        let mut s = connect_from(loopback(3), server.addr).await;
        let (status, closed) = health_on(&mut s, &host).await;
        assert!(status == 200 && !closed, "connection {i}: {status}");
        five.push(s);
    }
    let mut sixth = connect_from(loopback(3), server.addr).await;
    let (status, closed) = health_on(&mut sixth, &host).await;
    assert!(
        status == 0 && closed,
        "the sixth from 127.0.0.3: answered {status}, closed {closed}"
    );
    let r = http()
        .get(format!("{}/api/health", server.base))
        .send()
        .await
        .expect("health");
    assert_eq!(r.status(), 200);
    drop(five);
    // Silent, and idle after an answer.
    let mut silent = connect_from(loopback(7), server.addr).await;
    let mut idle = connect_from(loopback(8), server.addr).await;
    let (status, closed) = health_on(&mut idle, &host).await;
    assert!(status == 200 && !closed, "{status}");
    let (s, i) = tokio::join!(
        closed_within(&mut silent, Duration::from_secs(12)),
        closed_within(&mut idle, Duration::from_secs(13))
    );
    assert!(
        s.is_some(),
        "silent: still open 12 s into a 2 s header timeout"
    );
    assert!(i.is_some(), "idle: still open 13 s into a 3 s idle timeout");
    assert!(
        i.is_some_and(|d| d >= Duration::from_millis(1500)),
        "the idle connection closed after {i:?}, before its 3 s"
    );
}

// ---------------------------------------------------------------------------------------------
// 10. Plan status.

/// After an e-stop aborts a running plan, `GET /api/plans/{id}`, the database's `plan_status` and
/// the audit say it was aborted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_estopped_plan_is_aborted_everywhere() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("estop-status");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    let view = Client::login(&server.base, "view").await;
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    let plan = make_plan(
        &tech,
        json!({"task": "point_to_point", "target_m": [0.2, -0.45, 0.1], "speed_scale": 0.05}),
    )
    .await;
    let id = plan["id"].as_str().expect("id").to_string();
    approve_and_execute(&tech, &plan).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(tech.phase().await, "executing");
    let (s, v) = view.post("/api/estop", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(tech.wait_phase(&["aborted"], 5).await, "aborted");
    // The cell's report of the stop may come a moment after the answer.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (s, p) = tech.get(&format!("/api/plans/{id}")).await;
    assert_eq!(s, 200, "{p}");
    assert_eq!(
        p["status"], "aborted",
        "GET /api/plans/{id} after the e-stop"
    );
    let rows = status_rows(&server.data, &id).expect("plan_status");
    assert_eq!(
        rows.last().map(|(s, _)| s.as_str()),
        Some("aborted"),
        "{rows:?}"
    );
    let audit = tech.get("/api/audit").await.1;
    assert!(
        audit["entries"]
            .as_array()
            .expect("entries")
            .iter()
            .any(|e| e["action"].as_str().unwrap_or("").contains("abort")
                && e["detail"].as_str().unwrap_or("").contains(&id)),
        "no abort of {id} in the audit: {audit}"
    );
}

// ---------------------------------------------------------------------------------------------
// 11. Verification at rest.

/// Two threads spinning until dropped (at most 120 s).
struct BusyLoops {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<u64>>,
}

impl BusyLoops {
    fn start(n: usize) -> BusyLoops {
        let stop = Arc::new(AtomicBool::new(false));
        let hard = Instant::now() + Duration::from_secs(120);
        let threads = (0..n)
            .map(|i| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = i as u64 + 1;
                    while !stop.load(Ordering::Relaxed) && Instant::now() < hard {
                        for _ in 0..10_000 {
                            x = std::hint::black_box(
                                x.wrapping_mul(6364136223846793005).wrapping_add(1),
                            );
                        }
                    }
                    x
                })
            })
            .collect();
        BusyLoops { stop, threads }
    }
}

impl Drop for BusyLoops {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// On a loaded machine (two busy loops beside the server on 2 cores), the joint-4-at-200-deg
/// pick-and-place is approved, executed and verified: the server waits for the camera's frames
/// at rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_correct_execution_verifies_on_a_loaded_machine() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("loaded");
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    let plan = make_plan(&tech, pick_and_place()).await;
    assert_eq!(plan["ok"], true, "{}", plan["plans"]["adapted"]["report"]);
    let busy = BusyLoops::start(2);
    approve_and_execute(&tech, &plan).await;
    let end = tech.wait_phase(&["verified", "aborted"], 60).await;
    drop(busy);
    let st = tech.get("/api/state").await.1;
    assert_eq!(end, "verified", "{}", st["workflow"]);
    let ver = &st["workflow"]["verification"];
    assert!(ver["reprojection_px"].as_f64().expect("px") < 3.0, "{ver}");
    assert!(
        ver["tool_vs_model_mm"].as_f64().expect("mm") <= 10.0,
        "{ver}"
    );
    assert!(ver["end_error_mm"].as_f64().expect("mm") <= 1.0, "{ver}");
    let id = plan["id"].as_str().expect("id");
    assert_eq!(
        tech.get(&format!("/api/plans/{id}")).await.1["status"],
        "verified"
    );
    eprintln!("verification under load: {ver}");
}

/// The browser test's failure of issue 9 (item 11), made on purpose: the server gets little CPU
/// (reniced to 19 beside four busy loops, as on a cell PC busy with other work), so its camera
/// renders a few frames a second while the simulated arm runs 50 times faster than the clock
/// (the old server saw the tag in 2 to 5 frames and refused the correct execution).
/// The correct execution must still be verified: the simulation waits for its camera (it never
/// runs more than 0.25 s of simulated time unseen), and the end is held until frames at rest
/// are in.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_correct_execution_verifies_when_the_servers_camera_is_starved() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("starved");
    let server = start_with(&data, &["--time-scale", "50"]);
    let tech = Client::login(&server.base, "tech").await;
    let train = Client::login(&server.base, "train").await;
    drive_to_accepted(&tech, &train, 4, 200.0, true).await;
    let plan = make_plan(&tech, pick_and_place()).await;
    assert_eq!(plan["ok"], true, "{}", plan["plans"]["adapted"]["report"]);
    let reniced = Command::new("renice")
        .args(["-n", "19", "-p", &server.child.id().to_string()])
        .stdout(Stdio::null())
        .status()
        .expect("renice");
    assert!(reniced.success());
    let busy = BusyLoops::start(4);
    approve_and_execute(&tech, &plan).await;
    let end = tech.wait_phase(&["verified", "aborted"], 90).await;
    drop(busy);
    let st = tech.get("/api/state").await.1;
    assert_eq!(end, "verified", "{}", st["workflow"]);
    let ver = &st["workflow"]["verification"];
    assert!(ver["frames"].as_u64().expect("frames") >= 5, "{ver}");
    assert!(ver["reprojection_px"].as_f64().expect("px") < 3.0, "{ver}");
    eprintln!("verification with a starved camera: {ver}");
}

// ---------------------------------------------------------------------------------------------
// 13. OpenAPI.

/// Follows a `$ref` within the document.
fn resolve<'a>(doc: &'a Value, v: &'a Value) -> &'a Value {
    match v["$ref"].as_str() {
        Some(r) => r
            .strip_prefix("#/")
            .map(|p| p.split('/').fold(doc, |at, k| &at[k]))
            .unwrap_or(&Value::Null),
        None => v,
    }
}

/// `/api/openapi.json` names every endpoint and method, the JSON request bodies with their
/// schemas, the path parameters, bearer and cookie security, and real status codes
/// (`POST /api/plans` -> 201).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_openapi_document_describes_every_endpoint() {
    let _one = ONE_AT_A_TIME.lock().await;
    let server = setup("openapi");
    let r = http()
        .get(format!("{}/api/openapi.json", server.base))
        .send()
        .await
        .expect("openapi");
    assert_eq!(r.status(), 200);
    let doc: Value = r.json().await.expect("json");
    let mut problems = Problems::default();
    let endpoints: &[(&str, &[&str])] = &[
        ("/api/health", &["get"]),
        ("/api/state", &["get"]),
        ("/api/session", &["post", "get", "delete"]),
        ("/api/faults", &["post", "delete"]),
        ("/api/fault/confirm", &["post"]),
        ("/api/sim/reset", &["post"]),
        ("/api/calibration/hand-eye", &["post"]),
        ("/api/calibration/run", &["post"]),
        ("/api/recovery", &["post", "get"]),
        ("/api/recovery/accept", &["post"]),
        ("/api/plans", &["post"]),
        ("/api/plans/{id}", &["get"]),
        ("/api/plans/{id}/approve", &["post"]),
        ("/api/plans/{id}/execute", &["post"]),
        ("/api/estop", &["post"]),
        ("/api/estop/release", &["post"]),
        ("/api/audit", &["get"]),
        ("/api/recordings", &["get"]),
        ("/api/recordings/{id}", &["get"]),
        ("/api/robot.urdf", &["get"]),
        ("/api/scenarios", &["get"]),
        ("/api/sweep", &["post"]),
        ("/ws/state", &["get"]),
        ("/ws/camera", &["get"]),
    ];
    for (path, methods) in endpoints {
        for m in *methods {
            let op = &doc["paths"][path][m];
            problems.check(op.is_object(), format!("{m} {path} missing"));
            let codes: Vec<&String> = op["responses"]
                .as_object()
                .map(|o| o.keys().collect())
                .unwrap_or_default();
            problems.check(
                codes
                    .iter()
                    .any(|c| c.len() == 3 && c.starts_with(['1', '2'])),
                format!("{m} {path}: no success status code in {codes:?}"),
            );
            if path.contains("{id}") {
                let params = op["parameters"]
                    .as_array()
                    .or_else(|| doc["paths"][path]["parameters"].as_array());
                problems.check(
                    params.is_some_and(|ps| {
                        ps.iter().map(|p| resolve(&doc, p)).any(|p| {
                            p["name"] == "id" && p["in"] == "path" && p["required"] == true
                        })
                    }),
                    format!("{m} {path}: no required path parameter id"),
                );
            }
        }
    }
    // Request bodies with schemas.
    let bodies: &[(&str, &[&str])] = &[
        ("/api/session", &["user", "password"]),
        ("/api/faults", &["joint", "kind"]),
        ("/api/fault/confirm", &["joint"]),
        (
            "/api/plans",
            &["task", "pick_m", "place_m", "target_m", "speed_scale"],
        ),
        ("/api/plans/{id}/approve", &["hash"]),
    ];
    for (path, fields) in bodies {
        let schema = resolve(
            &doc,
            &doc["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"],
        );
        problems.check(
            schema.is_object(),
            format!("POST {path}: no application/json request body schema"),
        );
        let text = schema.to_string();
        let all = {
            // Properties may sit in allOf/oneOf parts.
            let mut t = text.clone();
            for part in ["allOf", "oneOf", "anyOf"] {
                for s in schema[part].as_array().into_iter().flatten() {
                    t.push_str(&resolve(&doc, s).to_string());
                }
            }
            t
        };
        for f in *fields {
            problems.check(
                all.contains(&format!("\"{f}\"")),
                format!("POST {path}: the schema has no {f}"),
            );
        }
    }
    problems.check(
        doc["paths"]["/api/plans"]["post"]["responses"]["201"].is_object(),
        "POST /api/plans does not say 201",
    );
    // Security: bearer and the cookie, on the operations that need a session.
    let schemes = doc["components"]["securitySchemes"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    let bearer = schemes
        .iter()
        .find(|(_, s)| {
            s["type"] == "http"
                && s["scheme"].as_str().map(str::to_lowercase) == Some("bearer".into())
        })
        .map(|(k, _)| k.clone());
    let cookie = schemes
        .iter()
        .find(|(_, s)| s["type"] == "apiKey" && s["in"] == "cookie" && s["name"] == "vlink_session")
        .map(|(k, _)| k.clone());
    problems.check(bearer.is_some(), format!("no bearer scheme in {schemes:?}"));
    problems.check(
        cookie.is_some(),
        format!("no vlink_session cookie scheme in {schemes:?}"),
    );
    if let (Some(bearer), Some(cookie)) = (bearer, cookie) {
        for (path, m) in [
            ("/api/state", "get"),
            ("/api/plans", "post"),
            ("/api/estop", "post"),
        ] {
            let sec = doc["paths"][path][m]["security"]
                .as_array()
                .or_else(|| doc["security"].as_array())
                .cloned()
                .unwrap_or_default();
            let names: Vec<String> = sec
                .iter()
                .filter_map(Value::as_object)
                .flat_map(|o| o.keys().cloned())
                .collect();
            problems.check(
                names.contains(&bearer) && names.contains(&cookie),
                format!("{m} {path}: security {names:?}"),
            );
        }
    }
    problems.assert_none("the OpenAPI document");
}

// ---------------------------------------------------------------------------------------------
// 12. An internal failure is a logged 500 JSON (the panic itself cannot be caused black-box).

/// A recording the server cannot read (a dangling link in its folder) is a 500 JSON `internal`
/// whose detail names nothing of the server, with an error line in the server's log: the answer
/// and the log line a handler's panic must also give.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_internal_failure_is_a_logged_500_json() {
    let _one = ONE_AT_A_TIME.lock().await;
    let (_, data) = users("internal");
    let broken = data.join("recordings").join("rec-7");
    std::fs::create_dir_all(&broken).expect("recording dir");
    std::os::unix::fs::symlink(data.join("nowhere.png"), broken.join("000001.png"))
        .expect("dangling link");
    let server = start_with(&data, &["--time-scale", "5"]);
    let tech = Client::login(&server.base, "tech").await;
    let (s, h, v) = tech
        .call_full(reqwest::Method::GET, "/api/recordings/rec-7", None)
        .await;
    assert_error(s, &v, 500, "internal");
    let detail = v["detail"].as_str().unwrap_or("");
    assert!(
        !detail.contains("nowhere") && !detail.contains(&*data.to_string_lossy()),
        "the detail leaks the server's files: {detail}"
    );
    assert!(
        h.get("content-type")
            .and_then(|c| c.to_str().ok())
            .is_some_and(|c| c.starts_with("application/json")),
        "{h:?}"
    );
    // The log line may take a moment to reach the file.
    let deadline = Instant::now() + Duration::from_secs(2);
    while !server.log_text().contains("ERROR") && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let log = server.log_text();
    assert!(
        log.lines().any(|l| l.contains("ERROR")),
        "no error line in the server's log:\n{log}"
    );
    assert_eq!(tech.get("/api/health").await.0, 200);
}
