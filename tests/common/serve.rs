//! Helpers shared by the `vlink serve` suites (server, hardening, api_props): the real binary on a
//! random loopback port, its users, and a logged-in HTTP client.
//!
//! The server's stderr goes to a log file next to its data directory, it sees none of the test
//! process's own VLINK_* variables (only those a test passes), and every client request is bounded
//! in time and leaves from a chosen loopback address.

use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Write};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_vlink");
pub const PASSWORD: &str = "correct horse battery";

// ---------------------------------------------------------------------------------------------
// The server and its users.

pub struct Server {
    pub child: Child,
    pub base: String,
    /// The Foxglove endpoint's `ws://HOST:PORT/`, when `--foxglove-addr` was given.
    pub foxglove: Option<String>,
    pub addr: SocketAddr,
    pub data: PathBuf,
    pub log: PathBuf,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    /// What the server wrote on stderr so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Kills the server (SIGKILL) and waits for it.
    pub fn kill(&mut self) {
        self.child.kill().expect("kill");
        self.child.wait().expect("wait");
    }
}

/// A scratch folder `vlink-SUITE-NAME-PID` (SUITE: the test binary's name, so that suites do not
/// collide) with the data directory `data` inside (not created: whoever first opens the database
/// creates it).
pub fn scratch(name: &str) -> (PathBuf, PathBuf) {
    let root = std::env::temp_dir().join(format!(
        "vlink-{}-{name}-{}",
        env!("CARGO_CRATE_NAME"),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).expect("scratch dir");
    let data = root.join("data");
    (root, data)
}

/// `vlink user add NAME --role ROLE` with [`PASSWORD`].
pub fn add_user(data: &Path, name: &str, role: &str) {
    let mut c = Command::new(BIN)
        .args([
            "user",
            "add",
            name,
            "--role",
            role,
            "--data-dir",
            &data.to_string_lossy(),
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("vlink user add");
    c.stdin
        .take()
        .expect("stdin")
        .write_all(format!("{PASSWORD}\n").as_bytes())
        .expect("write the password");
    assert!(c.wait().expect("wait").success(), "vlink user add {name}");
}

/// The real binary on 127.0.0.1, a random port, with `extra` flags and `env` variables (none of
/// the test process's own VLINK_* variables); its stderr goes to `log` next to the data directory.
pub fn start_full(data: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
    static STARTS: AtomicU32 = AtomicU32::new(0);
    let n = STARTS.fetch_add(1, Ordering::Relaxed);
    let log = data.with_file_name(format!("stderr-{n}.log"));
    let err = std::fs::File::create(&log).expect("stderr log");
    let mut cmd = Command::new(BIN);
    cmd.args([
        "serve",
        "--addr",
        "127.0.0.1:0",
        "--data-dir",
        &data.to_string_lossy(),
    ])
    .args(extra)
    .stdout(Stdio::piped())
    .stderr(Stdio::from(err));
    for (k, _) in std::env::vars() {
        if k.starts_with("VLINK_") {
            cmd.env_remove(k);
        }
    }
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("vlink serve");
    let mut line = String::new();
    let mut out = BufReader::new(child.stdout.take().expect("stdout"));
    out.read_line(&mut line).expect("the address line");
    let mut foxglove = None;
    if extra.contains(&"--foxglove-addr") && line.starts_with("vlink serving on ") {
        let mut second = String::new();
        out.read_line(&mut second).expect("the Foxglove line");
        foxglove = second
            .trim()
            .strip_prefix("vlink foxglove on ")
            .map(str::to_string);
    }
    let Some(base) = line.trim().strip_prefix("vlink serving on ") else {
        let _ = child.kill();
        let _ = child.wait();
        panic!(
            "vlink serve {extra:?} did not start: {}",
            std::fs::read_to_string(&log).unwrap_or_default().trim()
        );
    };
    let base = base.to_string();
    let addr: SocketAddr = base
        .strip_prefix("http://")
        .expect("http")
        .parse()
        .expect("host:port");
    Server {
        child,
        base,
        foxglove,
        addr,
        data: data.to_path_buf(),
        log,
    }
}

pub fn start_with(data: &Path, extra: &[&str]) -> Server {
    start_full(data, extra, &[])
}

/// The server as most tests run it: motion at `--time-scale 5`.
pub fn start(data: &Path) -> Server {
    start_with(data, &["--time-scale", "5"])
}

/// A data directory with a technician, a viewer and a trainer.
pub fn users(name: &str) -> (PathBuf, PathBuf) {
    let (root, data) = scratch(name);
    add_user(&data, "tech", "technician");
    add_user(&data, "view", "viewer");
    add_user(&data, "train", "trainer");
    (root, data)
}

/// [`users`], served by [`start`].
pub fn setup(name: &str) -> Server {
    let (_, data) = users(name);
    start(&data)
}

pub fn loopback(last: u8) -> IpAddr {
    IpAddr::V4(Ipv4Addr::new(127, 0, 0, last))
}

/// A client leaving from `ip`, following no redirect, each request bounded to 30 s.
pub fn http_from(ip: IpAddr) -> reqwest::Client {
    reqwest::Client::builder()
        .local_address(ip)
        .redirect(reqwest::redirect::Policy::none())
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client")
}

pub fn http() -> reqwest::Client {
    http_from(loopback(1))
}

// ---------------------------------------------------------------------------------------------
// A logged-in client.

pub struct Client {
    pub http: reqwest::Client,
    pub base: String,
    pub token: String,
    /// `vlink_session=TOKEN`, from the login's Set-Cookie.
    pub cookie: String,
}

/// `POST /api/session` from `http`: status, headers and the JSON body (Null when not JSON).
pub async fn try_login(
    http: &reqwest::Client,
    base: &str,
    user: &str,
    password: &str,
) -> (u16, reqwest::header::HeaderMap, Value) {
    let r = http
        .post(format!("{base}/api/session"))
        .json(&json!({"user": user, "password": password}))
        .send()
        .await
        .expect("login request");
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    let v = r.json().await.unwrap_or(Value::Null);
    (status, headers, v)
}

impl Client {
    pub async fn login(base: &str, user: &str) -> Client {
        Client::login_from(base, user, loopback(1)).await
    }

    /// Logs `user` in from `ip`: a 200 with a token and an HttpOnly, SameSite=Strict session
    /// cookie.
    pub async fn login_from(base: &str, user: &str, ip: IpAddr) -> Client {
        let http = http_from(ip);
        let (status, headers, v) = try_login(&http, base, user, PASSWORD).await;
        assert_eq!(status, 200, "login {user} from {ip}: {v}");
        let set_cookie = headers
            .get_all("set-cookie")
            .iter()
            .filter_map(|c| c.to_str().ok())
            .find(|c| c.trim_start().starts_with("vlink_session="))
            .expect("the vlink_session cookie");
        assert!(
            set_cookie.contains("HttpOnly") && set_cookie.contains("SameSite=Strict"),
            "{set_cookie}"
        );
        let cookie = set_cookie
            .split(';')
            .next()
            .expect("name=value")
            .trim()
            .to_string();
        Client {
            http,
            base: base.to_string(),
            token: v["token"].as_str().expect("token").to_string(),
            cookie,
        }
    }

    pub async fn call_full(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> (u16, reqwest::header::HeaderMap, Value) {
        let mut rq = self
            .http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.token);
        if let Some(b) = body {
            rq = rq.json(&b);
        }
        let r = rq.send().await.expect("request");
        let status = r.status().as_u16();
        let headers = r.headers().clone();
        let v = r.json().await.unwrap_or(Value::Null);
        (status, headers, v)
    }

    /// The status and the JSON body (Null when not JSON).
    pub async fn call(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> (u16, Value) {
        let (s, _, v) = self.call_full(method, path, body).await;
        (s, v)
    }

    pub async fn post(&self, path: &str, body: Value) -> (u16, Value) {
        self.call(reqwest::Method::POST, path, Some(body)).await
    }

    pub async fn get(&self, path: &str) -> (u16, Value) {
        self.call(reqwest::Method::GET, path, None).await
    }

    pub async fn delete(&self, path: &str) -> (u16, Value) {
        self.call(reqwest::Method::DELETE, path, None).await
    }

    pub async fn phase(&self) -> String {
        self.get("/api/state").await.1["workflow"]["phase"]
            .as_str()
            .unwrap_or("")
            .to_string()
    }

    /// Polls the phase until it is one of `want` or `secs` have passed; the last phase seen.
    pub async fn wait_phase(&self, want: &[&str], secs: u64) -> String {
        let deadline = Instant::now() + Duration::from_secs(secs);
        loop {
            let p = self.phase().await;
            if want.contains(&p.as_str()) || Instant::now() > deadline {
                return p;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Driving the workflow.

/// As the trainer, locks `joint` at `angle`; the technician sees the fault suspected within 10 s.
pub async fn lock_until_suspected(tech: &Client, train: &Client, joint: i64, angle: f64) {
    let (s, v) = train
        .post(
            "/api/faults",
            json!({"joint": joint, "kind": "locked", "angle_deg": angle}),
        )
        .await;
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        tech.wait_phase(&["fault_suspected"], 10).await,
        "fault_suspected"
    );
}

/// Confirms the suspected `joint`, reuses the healthy arm's calibration and recovers the angle
/// (within 0.15 deg of `angle`): the recovery's answer, not yet accepted.
pub async fn confirm_and_recover(tech: &Client, joint: i64, angle: f64) -> Value {
    let (s, v) = tech
        .post("/api/fault/confirm", json!({"joint": joint}))
        .await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    assert!(v["reused"].is_string(), "{v}");
    let (s, rec) = tech.post("/api/recovery", json!({})).await;
    assert_eq!(s, 200, "{rec}");
    let err = ((rec["angle_deg"].as_f64().expect("angle") - angle + 540.0).rem_euclid(360.0)
        - 180.0)
        .abs();
    assert!(err < 0.15, "recovered {} vs {angle}", rec["angle_deg"]);
    rec
}

/// `POST /api/plans/ID/approve` for a previewed plan (`POST /api/plans`'s answer) with its hash:
/// the status and the body.
pub async fn approve(tech: &Client, plan: &Value) -> (u16, Value) {
    let id = plan["id"].as_str().expect("id");
    tech.post(
        &format!("/api/plans/{id}/approve"),
        json!({"hash": plan["hash"]}),
    )
    .await
}

/// Approves a previewed plan (`POST /api/plans`'s answer) with its hash, then executes it.
pub async fn approve_and_execute(tech: &Client, plan: &Value) {
    let id = plan["id"].as_str().expect("id");
    let (s, v) = approve(tech, plan).await;
    assert_eq!(s, 200, "{v}");
    let (s, v) = tech
        .post(&format!("/api/plans/{id}/execute"), json!({}))
        .await;
    assert_eq!(s, 200, "{v}");
}
