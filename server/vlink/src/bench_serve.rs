//! `vlink bench serve`: the real server (this binary, as a child process on a random port) under
//! 20 camera viewers, with one stalled viewer beside them (and, when asked, `/ws/state` readers),
//! and `GET /api/state` under 200 concurrent requests. Reports frame age at the client, the state
//! documents each reader got, the server's CPU and RSS.

use futures_util::{SinkExt, StreamExt};
use serde::Serialize;
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;

#[derive(Debug, Serialize)]
pub struct ServeBench {
    pub viewers: usize,
    pub secs: f64,
    pub frames_received: usize,
    pub fps_per_viewer: f64,
    /// `/ws/state` readers beside the camera viewers, and the documents each got per second.
    pub state_viewers: usize,
    pub state_docs_per_viewer_per_s: f64,
    /// Foxglove clients (subscribed to every channel) beside them, the camera frames and all
    /// messages each got per second.
    pub foxglove_viewers: usize,
    /// With --record: the calibration run recorded through the window, its recording's size,
    /// and whether the arm was still running it when the window closed.
    pub recording: Option<String>,
    pub recording_bytes: Option<u64>,
    pub recording_secs: Option<f64>,
    pub recording_covered_window: Option<bool>,
    pub foxglove_fps_per_viewer: f64,
    pub foxglove_messages_per_viewer_per_s: f64,
    pub frame_age_p50_ms: f64,
    pub frame_age_p95_ms: f64,
    pub frame_age_max_ms: f64,
    pub server_cpu_pct: f64,
    pub rss_start_mb: f64,
    pub rss_end_mb: f64,
    pub rss_max_mb: f64,
    /// RSS every 30 s of the run, MB.
    pub rss_every_30s_mb: Vec<f64>,
    pub state_requests: usize,
    pub state_concurrency: usize,
    pub state_p50_ms: f64,
    pub state_p99_ms: f64,
    pub state_errors: usize,
}

fn proc_cpu_secs(pid: u32) -> f64 {
    let Ok(s) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return f64::NAN;
    };
    let Some(rest) = s.rsplit(')').next() else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0
}

fn proc_rss_mb(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() as f64 * p) as usize).min(v.len() - 1)]
}

/// The real server as a child process on a random port, with the users `(name, role)` (password
/// "benchmark-password"), and `extra` flags. Returns it, its base URL and its data directory.
fn spawn_server(
    users: &[(&str, &str)],
    extra: &[&str],
) -> Result<(std::process::Child, String, std::path::PathBuf), String> {
    spawn_server_full(users, extra).map(|(c, b, d, _)| (c, b, d))
}

/// [`spawn_server`], and the Foxglove endpoint's address when `extra` asks for one.
#[allow(clippy::type_complexity)]
fn spawn_server_full(
    users: &[(&str, &str)],
    extra: &[&str],
) -> Result<
    (
        std::process::Child,
        String,
        std::path::PathBuf,
        Option<String>,
    ),
    String,
> {
    // VLINK_BENCH_SERVER: another vlink binary to measure (an older build, for a before/after).
    let exe = match std::env::var_os("VLINK_BENCH_SERVER") {
        Some(p) => std::path::PathBuf::from(p),
        None => std::env::current_exe().map_err(|e| e.to_string())?,
    };
    let data = std::env::temp_dir().join(format!("vlink-bench-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    for (name, role) in users {
        let mut add = Command::new(&exe)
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
            .map_err(|e| e.to_string())?;
        add.stdin
            .take()
            .ok_or("no stdin")?
            .write_all(b"benchmark-password\n")
            .map_err(|e| e.to_string())?;
        if !add.wait().map_err(|e| e.to_string())?.success() {
            return Err("could not add the benchmark user".into());
        }
    }
    let mut child = Command::new(&exe)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--data-dir",
            &data.to_string_lossy(),
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| e.to_string())?;
    let mut line = String::new();
    let mut out = BufReader::new(child.stdout.take().ok_or("no stdout")?);
    out.read_line(&mut line).map_err(|e| e.to_string())?;
    let base = line
        .trim()
        .strip_prefix("vlink serving on ")
        .ok_or_else(|| format!("unexpected first line: {line}"))?
        .to_string();
    let mut foxglove = None;
    if extra.contains(&"--foxglove-addr") {
        let mut second = String::new();
        out.read_line(&mut second).map_err(|e| e.to_string())?;
        foxglove = second
            .trim()
            .strip_prefix("vlink foxglove on ")
            .map(str::to_string);
    }
    Ok((child, base, data, foxglove))
}

/// Logs `user` in from `http`'s address; the bearer token.
async fn login(http: &reqwest::Client, base: &str, user: &str) -> Result<String, String> {
    let r = http
        .post(format!("{base}/api/session"))
        .json(&serde_json::json!({"user": user, "password": "benchmark-password"}))
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let v: serde_json::Value = r.json().await.map_err(|e| e.to_string())?;
    Ok(v["token"].as_str().ok_or("no token")?.to_string())
}

/// As the technician: plans the healthy arm's calibration run, approves it and starts it (its
/// execution is recorded); the plan's id.
async fn start_calibration_run(
    http: &reqwest::Client,
    base: &str,
    tech: &str,
) -> Result<String, String> {
    let post = |path: String, body: serde_json::Value| {
        let http = http.clone();
        let tech = tech.to_string();
        async move {
            let r = http
                .post(path)
                .bearer_auth(tech)
                .json(&body)
                .send()
                .await
                .map_err(|e| e.to_string())?;
            let status = r.status();
            let v: serde_json::Value = r.json().await.map_err(|e| e.to_string())?;
            if status.is_success() {
                Ok(v)
            } else {
                Err(format!("{status}: {v}"))
            }
        }
    };
    let plan = post(format!("{base}/api/calibration/run"), serde_json::json!({})).await?;
    let id = plan["id"].as_str().ok_or("no plan id")?.to_string();
    post(
        format!("{base}/api/plans/{id}/approve"),
        serde_json::json!({"hash": plan["hash"]}),
    )
    .await?;
    post(
        format!("{base}/api/plans/{id}/execute"),
        serde_json::json!({}),
    )
    .await?;
    Ok(id)
}

/// Waits (up to `secs`) for recording `id` to be listed; its size (bytes) and length (s).
async fn recording_bytes(
    http: &reqwest::Client,
    base: &str,
    token: &str,
    id: &str,
    secs: f64,
) -> Option<(u64, f64)> {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    while Instant::now() < end {
        if let Ok(r) = http
            .get(format!("{base}/api/recordings"))
            .bearer_auth(token)
            .send()
            .await
        {
            if let Ok(v) = r.json::<serde_json::Value>().await {
                if let Some(x) = v["recordings"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .find(|x| x["id"] == id)
                {
                    let e = &x["execution"];
                    let secs = e["ended_unix"].as_f64()? - e["started_unix"].as_f64()?;
                    return Some((x["bytes"].as_u64()?, secs));
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    None
}

pub fn run(
    viewers: usize,
    state_viewers: usize,
    foxglove_viewers: usize,
    record: bool,
    secs: f64,
    concurrency: usize,
) -> Result<ServeBench, String> {
    // One machine plays every viewer and the 200 concurrent requests: from one address, over
    // the per-client connection limit that protects a real server.
    let mut extra = vec!["--max-connections-per-client", "1024"];
    if foxglove_viewers > 0 {
        extra.extend(["--foxglove-addr", "127.0.0.1:0"]);
    }
    let (mut child, base, data, foxglove) =
        spawn_server_full(&[("bench", "viewer"), ("benchtech", "technician")], &extra)?;
    let pid = child.id();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let result = rt.block_on(async {
        let http = reqwest::Client::new();
        let token = login(&http, &base, "bench").await?;
        tokio::time::sleep(Duration::from_secs(1)).await;
        let ws = base.replacen("http://", "ws://", 1);
        // One viewer that connects and never reads.
        let (_stalled, _) =
            tokio_tungstenite::connect_async(format!("{ws}/ws/camera?token={token}"))
                .await
                .map_err(|e| e.to_string())?;
        // With --record: a calibration run executes (and is recorded) through the window.
        let recording = if record {
            let tech = login(&http, &base, "benchtech").await?;
            Some(start_calibration_run(&http, &base, &tech).await?)
        } else {
            None
        };
        let cpu0 = proc_cpu_secs(pid);
        let rss0 = proc_rss_mb(pid);
        let started = Instant::now();
        let mut tasks = Vec::new();
        for _ in 0..viewers {
            let url = format!("{ws}/ws/camera?token={token}");
            tasks.push(tokio::spawn(async move {
                let mut ages = Vec::new();
                let Ok((mut sock, _)) = tokio_tungstenite::connect_async(url).await else {
                    return ages;
                };
                let end = Instant::now() + Duration::from_secs_f64(secs);
                let mut t_frame = None;
                while Instant::now() < end {
                    let Ok(Some(Ok(msg))) =
                        tokio::time::timeout(Duration::from_secs(2), sock.next()).await
                    else {
                        break;
                    };
                    match msg {
                        Message::Text(t) => {
                            t_frame = serde_json::from_str::<serde_json::Value>(&t)
                                .ok()
                                .and_then(|v| v["t_unix"].as_f64())
                        }
                        Message::Binary(_) => {
                            if let Some(t) = t_frame.take() {
                                let now = std::time::SystemTime::now()
                                    .duration_since(std::time::UNIX_EPOCH)
                                    .map(|d| d.as_secs_f64())
                                    .unwrap_or(0.0);
                                ages.push((now - t) * 1e3);
                            }
                        }
                        _ => {}
                    }
                }
                ages
            }));
        }
        let mut readers = Vec::new();
        for _ in 0..state_viewers {
            let url = format!("{ws}/ws/state?token={token}");
            readers.push(tokio::spawn(async move {
                let Ok((mut sock, _)) = tokio_tungstenite::connect_async(url).await else {
                    return 0usize;
                };
                let end = Instant::now() + Duration::from_secs_f64(secs);
                let mut docs = 0;
                while Instant::now() < end {
                    match tokio::time::timeout(Duration::from_secs(2), sock.next()).await {
                        Ok(Some(Ok(Message::Text(_)))) => docs += 1,
                        Ok(Some(Ok(_))) => {}
                        _ => break,
                    }
                }
                docs
            }));
        }
        let mut fox = Vec::new();
        for _ in 0..foxglove_viewers {
            let url = format!(
                "{}?token={token}",
                foxglove
                    .clone()
                    .ok_or("the server printed no Foxglove address")?
            );
            fox.push(tokio::spawn(foxglove_viewer(url, secs)));
        }
        let mut rss_max = rss0;
        let mut series = vec![rss0];
        let sampler_end = Instant::now() + Duration::from_secs_f64(secs);
        let mut next_sample = Instant::now() + Duration::from_secs(30);
        while Instant::now() < sampler_end {
            tokio::time::sleep(Duration::from_millis(500)).await;
            let rss = proc_rss_mb(pid);
            rss_max = rss_max.max(rss);
            if Instant::now() >= next_sample {
                series.push(rss);
                next_sample += Duration::from_secs(30);
            }
        }
        let mut ages = Vec::new();
        for t in tasks {
            ages.extend(t.await.unwrap_or_default());
        }
        let mut docs = 0;
        for r in readers {
            docs += r.await.unwrap_or_default();
        }
        let (mut fox_frames, mut fox_messages) = (0, 0);
        for f in fox {
            let (a, b) = f.await.unwrap_or_default();
            fox_frames += a;
            fox_messages += b;
        }
        let elapsed = started.elapsed().as_secs_f64();
        let cpu = (proc_cpu_secs(pid) - cpu0) / elapsed * 100.0;
        let rss1 = proc_rss_mb(pid);
        // GET /api/state, `concurrency` at once, 5 rounds.
        let mut lat = Vec::new();
        let mut errors = 0;
        for _ in 0..5 {
            let mut rq = Vec::new();
            for _ in 0..concurrency {
                let http = http.clone();
                let url = format!("{base}/api/state");
                let token = token.clone();
                rq.push(tokio::spawn(async move {
                    let t = Instant::now();
                    let ok = http
                        .get(url)
                        .bearer_auth(token)
                        .send()
                        .await
                        .is_ok_and(|r| r.status().is_success());
                    (t.elapsed().as_secs_f64() * 1e3, ok)
                }));
            }
            for r in rq {
                match r.await {
                    Ok((ms, true)) => lat.push(ms),
                    _ => errors += 1,
                }
            }
        }
        let frames = ages.len();
        // The recording is listed once the run and its calibration are over.
        let arm_busy_at_end = match &recording {
            Some(_) => match http
                .get(format!("{base}/api/state"))
                .bearer_auth(&token)
                .send()
                .await
            {
                Ok(r) => r
                    .json::<serde_json::Value>()
                    .await
                    .ok()
                    .map(|v| !v["joints"]["executing"].is_null()),
                Err(_) => None,
            },
            None => None,
        };
        let listed = match &recording {
            Some(id) => recording_bytes(&http, &base, &token, id, 600.0).await,
            None => None,
        };
        Ok::<ServeBench, String>(ServeBench {
            recording: recording.clone(),
            recording_bytes: listed.map(|l| l.0),
            recording_secs: listed.map(|l| l.1),
            recording_covered_window: arm_busy_at_end,
            viewers,
            secs: elapsed,
            frames_received: frames,
            fps_per_viewer: frames as f64 / viewers.max(1) as f64 / elapsed,
            state_viewers,
            state_docs_per_viewer_per_s: docs as f64 / state_viewers.max(1) as f64 / elapsed,
            foxglove_viewers,
            foxglove_fps_per_viewer: fox_frames as f64 / foxglove_viewers.max(1) as f64 / elapsed,
            foxglove_messages_per_viewer_per_s: fox_messages as f64
                / foxglove_viewers.max(1) as f64
                / elapsed,
            frame_age_p50_ms: pct(&mut ages.clone(), 0.5),
            frame_age_p95_ms: pct(&mut ages.clone(), 0.95),
            frame_age_max_ms: pct(&mut ages, 1.0),
            server_cpu_pct: cpu,
            rss_start_mb: rss0,
            rss_end_mb: rss1,
            rss_max_mb: rss_max,
            rss_every_30s_mb: series,
            state_requests: lat.len() + errors,
            state_concurrency: concurrency,
            state_p50_ms: pct(&mut lat.clone(), 0.5),
            state_p99_ms: pct(&mut lat, 0.99),
            state_errors: errors,
        })
    });
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&data);
    result
}

/// A Foxglove client for `secs`: subscribes to every channel advertised; the camera frames and
/// all the messages it got.
async fn foxglove_viewer(url: String, secs: f64) -> (usize, usize) {
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let Ok(mut req) = url.into_client_request() else {
        return (0, 0);
    };
    req.headers_mut().insert(
        "sec-websocket-protocol",
        tokio_tungstenite::tungstenite::http::HeaderValue::from_static("foxglove.sdk.v1"),
    );
    let Ok((mut sock, _)) = tokio_tungstenite::connect_async(req).await else {
        return (0, 0);
    };
    let end = Instant::now() + Duration::from_secs_f64(secs);
    let (mut camera_sub, mut next_sub) = (None, 1u32);
    let (mut frames, mut messages) = (0, 0);
    while Instant::now() < end {
        let Ok(Some(Ok(msg))) = tokio::time::timeout(Duration::from_secs(2), sock.next()).await
        else {
            break;
        };
        match msg {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
                if v["op"] == "advertise" {
                    let mut subs = Vec::new();
                    for c in v["channels"].as_array().into_iter().flatten() {
                        if c["topic"] == "/camera/image" {
                            camera_sub = Some(next_sub);
                        }
                        subs.push(serde_json::json!({"id": next_sub, "channelId": c["id"]}));
                        next_sub += 1;
                    }
                    let sub = serde_json::json!({"op": "subscribe", "subscriptions": subs});
                    if sock
                        .send(Message::Text(sub.to_string().into()))
                        .await
                        .is_err()
                    {
                        break;
                    }
                }
            }
            Message::Binary(b) if b.first() == Some(&1) && b.len() >= 13 => {
                messages += 1;
                let sub = u32::from_le_bytes([b[1], b[2], b[3], b[4]]);
                if Some(sub) == camera_sub {
                    frames += 1;
                }
            }
            _ => {}
        }
    }
    (frames, messages)
}

/// What `vlink bench flood` measured in one scenario.
#[derive(Debug, Serialize)]
pub struct FloodScenario {
    /// `quiet` (no flood), `one_address` (every bad login from 127.0.0.1 for the real user's
    /// name: the throttle answers), `many_addresses` (each loop rotates 64 loopback addresses
    /// and user names: the hashing is kept busy).
    pub name: String,
    pub loops: usize,
    pub secs: f64,
    pub estops: usize,
    pub estop_p50_ms: f64,
    pub estop_p95_ms: f64,
    pub estop_max_ms: f64,
    pub health_p50_ms: f64,
    pub health_p95_ms: f64,
    pub state_ws_hz: f64,
    pub bad_logins: usize,
    pub bad_logins_429: usize,
    pub bad_logins_401: usize,
    /// The real technician logging in from its own address in the middle of the flood.
    pub real_login_ms: f64,
    pub real_login_status: u16,
}

#[derive(Debug, Serialize)]
pub struct FloodBench {
    pub scenarios: Vec<FloodScenario>,
}

/// `vlink bench flood`: the e-stop's latency (POST /api/estop by a logged-in technician, then a
/// release, every 200 ms), `/api/health`'s and the `/ws/state` rate, while `loops` concurrent
/// loops send wrong-password logins for `secs` each scenario.
pub fn flood(secs: f64, loops: usize) -> Result<FloodBench, String> {
    let (mut child, base, data) = spawn_server(&[("tech", "technician")], &[])?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let result = rt.block_on(async {
        let mut scenarios = Vec::new();
        for (name, n) in [
            ("quiet", 0),
            ("one_address", loops),
            ("many_addresses", loops),
        ] {
            scenarios.push(flood_scenario(&base, name, n, secs).await?);
        }
        Ok::<FloodBench, String>(FloodBench { scenarios })
    });
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&data);
    result
}

fn client_at(ip: [u8; 4]) -> Result<reqwest::Client, String> {
    reqwest::Client::builder()
        .local_address(std::net::IpAddr::from(ip))
        .timeout(Duration::from_secs(30))
        .build()
        .map_err(|e| e.to_string())
}

async fn flood_scenario(
    base: &str,
    name: &str,
    loops: usize,
    secs: f64,
) -> Result<FloodScenario, String> {
    // The technician's own tablet: an address no flood uses.
    let tech = client_at([127, 0, 0, 254])?;
    let token = login(&tech, base, "tech").await?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut flood = Vec::new();
    for l in 0..loops {
        let stop = stop.clone();
        let base = base.to_string();
        let many = name == "many_addresses";
        let clients: Vec<reqwest::Client> = if many {
            (0..64u8)
                .map(|i| client_at([127, 1, l as u8 + 1, i + 1]))
                .collect::<Result<_, _>>()?
        } else {
            vec![client_at([127, 0, 0, 1])?]
        };
        flood.push(tokio::spawn(async move {
            let (mut sent, mut n429, mut n401) = (0usize, 0usize, 0usize);
            let mut k = 0usize;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let c = &clients[k % clients.len()];
                let user = if many {
                    format!("user{k}")
                } else {
                    "tech".into()
                };
                k += 1;
                let r = c
                    .post(format!("{base}/api/session"))
                    .json(&serde_json::json!({"user": user, "password": "not the password"}))
                    .send()
                    .await;
                sent += 1;
                match r.map(|r| r.status().as_u16()) {
                    Ok(429) => n429 += 1,
                    Ok(401) => n401 += 1,
                    _ => {}
                }
            }
            (sent, n429, n401)
        }));
    }
    // The state stream's rate.
    let ws = base.replacen("http://", "ws://", 1);
    let (mut sock, _) = tokio_tungstenite::connect_async(format!("{ws}/ws/state?token={token}"))
        .await
        .map_err(|e| e.to_string())?;
    let ws_stop = stop.clone();
    let ws_task = tokio::spawn(async move {
        let mut n = 0usize;
        while !ws_stop.load(std::sync::atomic::Ordering::Relaxed) {
            match tokio::time::timeout(Duration::from_millis(500), sock.next()).await {
                Ok(Some(Ok(Message::Text(_)))) => n += 1,
                Ok(Some(Ok(_))) | Err(_) => {}
                _ => break,
            }
        }
        n
    });
    // Health, every 100 ms.
    let h_stop = stop.clone();
    let h_base = base.to_string();
    let health = tokio::spawn(async move {
        let c = reqwest::Client::new();
        let mut lat = Vec::new();
        while !h_stop.load(std::sync::atomic::Ordering::Relaxed) {
            let t = Instant::now();
            if c.get(format!("{h_base}/api/health")).send().await.is_ok() {
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        lat
    });
    let started = Instant::now();
    let mut estop_ms = Vec::new();
    let mut real_login = (f64::NAN, 0u16);
    while started.elapsed().as_secs_f64() < secs {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let t = Instant::now();
        let r = tech
            .post(format!("{base}/api/estop"))
            .bearer_auth(&token)
            .json(&serde_json::json!({}))
            .send()
            .await
            .map_err(|e| e.to_string())?;
        if r.status().is_success() {
            estop_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let _ = tech
            .post(format!("{base}/api/estop/release"))
            .bearer_auth(&token)
            .json(&serde_json::json!({}))
            .send()
            .await;
        if real_login.1 == 0 && started.elapsed().as_secs_f64() > secs / 2.0 {
            let t = Instant::now();
            let r = tech
                .post(format!("{base}/api/session"))
                .json(&serde_json::json!({"user": "tech", "password": "benchmark-password"}))
                .send()
                .await
                .map_err(|e| e.to_string())?;
            real_login = (t.elapsed().as_secs_f64() * 1e3, r.status().as_u16());
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (mut bad, mut n429, mut n401) = (0, 0, 0);
    for f in flood {
        let (a, b, c) = f.await.unwrap_or_default();
        bad += a;
        n429 += b;
        n401 += c;
    }
    let frames = ws_task.await.unwrap_or(0);
    let mut health = health.await.unwrap_or_default();
    Ok(FloodScenario {
        name: name.into(),
        loops,
        secs: elapsed,
        estops: estop_ms.len(),
        estop_p50_ms: pct(&mut estop_ms, 0.5),
        estop_p95_ms: pct(&mut estop_ms, 0.95),
        estop_max_ms: pct(&mut estop_ms, 1.0),
        health_p50_ms: pct(&mut health, 0.5),
        health_p95_ms: pct(&mut health, 0.95),
        state_ws_hz: frames as f64 / elapsed,
        bad_logins: bad,
        bad_logins_429: n429,
        bad_logins_401: n401,
        real_login_ms: real_login.0,
        real_login_status: real_login.1,
    })
}
