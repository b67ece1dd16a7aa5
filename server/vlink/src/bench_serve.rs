//! `vlink bench serve`: the real server (this binary, as a child process on a random port) under
//! 20 camera viewers, with one stalled viewer beside them, and `GET /api/state` under 200
//! concurrent requests. Reports frame age at the client, the server's CPU and RSS.

use futures_util::StreamExt;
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

pub fn run(viewers: usize, secs: f64, concurrency: usize) -> Result<ServeBench, String> {
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let data = std::env::temp_dir().join(format!("vlink-bench-serve-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    let mut add = Command::new(&exe)
        .args([
            "user",
            "add",
            "bench",
            "--role",
            "viewer",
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
    let mut child = Command::new(&exe)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--data-dir",
            &data.to_string_lossy(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| e.to_string())?;
    let pid = child.id();
    let mut line = String::new();
    BufReader::new(child.stdout.take().ok_or("no stdout")?)
        .read_line(&mut line)
        .map_err(|e| e.to_string())?;
    let base = line
        .trim()
        .strip_prefix("vlink serving on ")
        .ok_or_else(|| format!("unexpected first line: {line}"))?
        .to_string();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let result = rt.block_on(async {
        let http = reqwest::Client::new();
        let r = http
            .post(format!("{base}/api/session"))
            .json(&serde_json::json!({"user": "bench", "password": "benchmark-password"}))
            .send()
            .await
            .map_err(|e| e.to_string())?;
        let v: serde_json::Value = r.json().await.map_err(|e| e.to_string())?;
        let token = v["token"].as_str().ok_or("no token")?.to_string();
        tokio::time::sleep(Duration::from_secs(1)).await;
        let ws = base.replacen("http://", "ws://", 1);
        // One viewer that connects and never reads.
        let (_stalled, _) =
            tokio_tungstenite::connect_async(format!("{ws}/ws/camera?token={token}"))
                .await
                .map_err(|e| e.to_string())?;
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
        Ok::<ServeBench, String>(ServeBench {
            viewers,
            secs: elapsed,
            frames_received: frames,
            fps_per_viewer: frames as f64 / viewers.max(1) as f64 / elapsed,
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
