//! `vlink bench ik|plan|vision|recover|serve|flood`: the flags checked, the benchmark run, its
//! result printed. The benchmarks themselves are `crate::bench`, `crate::bench_serve` and
//! `bench_vision`.

use super::args::{BenchArgs, BenchKind};
use super::bench_vision;
use super::failure::Failure;
use super::output;
use super::parse::number;
use crate::{bench, bench_serve};
use std::time::Duration;

/// `vlink bench`.
pub(crate) fn run(cmd: BenchArgs) -> Result<(), Failure> {
    let BenchArgs {
        which,
        samples,
        timeout_ms,
        runs,
        frames,
        angles,
        cube,
        configs,
        cells,
        secs,
        viewers,
        state_viewers,
        foxglove_viewers,
        record,
        json,
        arm,
    } = cmd;
    let robot = arm.robot()?;
    let timeout = number("--timeout-ms", &timeout_ms)?;
    if !(timeout > 0.0 && timeout <= 10_000.0) {
        return Err(format!("--timeout-ms: must be in (0, 10000], got {timeout}").into());
    }
    if samples == 0 || runs == 0 || frames == 0 || angles == 0 {
        return Err(
            "--samples, --runs, --frames and --angles must be at least 1"
                .to_string()
                .into(),
        );
    }
    match which {
        BenchKind::Ik => {
            let b = bench::ik(&robot, samples, Duration::from_secs_f64(timeout / 1e3))?;
            output::emit(json, &b, |w| {
                writeln!(w, "IK, TRAC-IK protocol: {samples} targets per case, timeout {timeout} ms, success = every 6-D component < 1e-5")?;
                writeln!(
                    w,
                    "{:<10} {:<6} {:>9} {:>10} {:>10}",
                    "case", "solver", "solved", "mean_us", "median_us"
                )?;
                for r in &b.ik {
                    writeln!(
                        w,
                        "{:<10} {:<6} {:>8.2}% {:>10.1} {:>10.1}",
                        r.case,
                        r.solver,
                        r.solve_rate * 100.0,
                        r.mean_us,
                        r.median_us
                    )?;
                }
                Ok(())
            })
        }
        BenchKind::Vision => bench_vision::vision(&robot, frames, json),
        BenchKind::Flood => {
            if !(secs.is_finite() && (1.0..=600.0).contains(&secs)) {
                return Err("--secs must be in [1, 600]".to_string().into());
            }
            let b = bench_serve::flood(secs, 8)?;
            output::emit(json, &b, |w| {
                writeln!(w, "{:<15} {:>5} {:>6} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7} {:>6} {:>6} {:>6} {:>10}", "scenario", "loops", "estops", "p50 ms", "p95 ms", "max ms", "health50", "health95", "ws Hz", "bad", "429", "401", "real login")?;
                for s in &b.scenarios {
                    writeln!(w, "{:<15} {:>5} {:>6} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>9.1} {:>7.1} {:>6} {:>6} {:>6} {:>5} {:>4.0}ms", s.name, s.loops, s.estops, s.estop_p50_ms, s.estop_p95_ms, s.estop_max_ms, s.health_p50_ms, s.health_p95_ms, s.state_ws_hz, s.bad_logins, s.bad_logins_429, s.bad_logins_401, s.real_login_status, s.real_login_ms)?;
                }
                Ok(())
            })
        }
        BenchKind::Serve => {
            if !(secs.is_finite() && (1.0..=3600.0).contains(&secs))
                || viewers == 0
                || viewers > 500
                || state_viewers > 500
                || foxglove_viewers > 100
            {
                return Err(
                    "--secs must be in [1, 3600], --viewers in [1, 500], --state-viewers in [0, 500] and --foxglove-viewers in [0, 100]"
                        .to_string()
                        .into(),
                );
            }
            let b = bench_serve::run(viewers, state_viewers, foxglove_viewers, record, secs, 200)?;
            output::emit(json, &b, |w| {
                writeln!(w, "{} camera viewers (and one stalled) for {:.0} s: {:.1} fps each; frame age at the client p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms", b.viewers, b.secs, b.fps_per_viewer, b.frame_age_p50_ms, b.frame_age_p95_ms, b.frame_age_max_ms)?;
                if b.state_viewers > 0 {
                    writeln!(
                        w,
                        "{} /ws/state readers beside them: {:.1} documents/s each",
                        b.state_viewers, b.state_docs_per_viewer_per_s
                    )?;
                }
                if let Some(id) = &b.recording {
                    writeln!(
                        w,
                        "while the calibration run {id} executed and was recorded ({}; the arm {} running it when the window closed)",
                        match (b.recording_bytes, b.recording_secs) {
                            (Some(n), Some(t)) => format!("{:.1} MB over {t:.0} s, {:.0} MB per minute", n as f64 / 1e6, n as f64 / 1e6 / t * 60.0),
                            _ => "not listed".into(),
                        },
                        if b.recording_covered_window == Some(true) { "was still" } else { "was no longer" }
                    )?;
                }
                if b.foxglove_viewers > 0 {
                    writeln!(
                        w,
                        "{} Foxglove clients on every channel beside them: {:.1} camera frames/s and {:.1} messages/s each",
                        b.foxglove_viewers, b.foxglove_fps_per_viewer, b.foxglove_messages_per_viewer_per_s
                    )?;
                }
                writeln!(w, "server: {:.0} % CPU (of one core), RSS {:.1} MB at start, {:.1} MB at the end, {:.1} MB at most", b.server_cpu_pct, b.rss_start_mb, b.rss_end_mb, b.rss_max_mb)?;
                writeln!(
                    w,
                    "server RSS every 30 s: {}",
                    b.rss_every_30s_mb
                        .iter()
                        .map(|m| format!("{m:.1}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )?;
                writeln!(w, "GET /api/state, {} at once, {} requests: p50 {:.2} ms, p99 {:.2} ms, {} errors", b.state_concurrency, b.state_requests, b.state_p50_ms, b.state_p99_ms, b.state_errors)
            })
        }
        BenchKind::Recover => {
            if frames < 4 {
                return Err("--frames: at least 4 per trial".to_string().into());
            }
            if !(1..=20).contains(&cells) || !(1..=10).contains(&configs) {
                return Err("--cells: 1 to 20; --configs: 1 to 10".to_string().into());
            }
            let case = bench_vision::RecoverCase {
                cube,
                angles,
                frames,
                configs,
                cells,
            };
            bench_vision::recover(&robot, case, json)
        }
        BenchKind::Plan => {
            let b = bench::plan(&robot, runs)?;
            output::emit(json, &b, |w| {
                writeln!(w, "paper pick-and-place, joint 3 locked at 50 deg (three plans): median {:.2} ms over {} runs (adapted ok: {})", b.plan.median_ms, b.plan.runs, b.plan.adapted_ok)?;
                writeln!(w, "same task, joint 4 locked at 30 deg (three plans): median {:.2} ms (adapted ok: {})", b.plan_adapted_ok.median_ms, b.plan_adapted_ok.adapted_ok)?;
                writeln!(
                    w,
                    "Table II sweep, {} cells: {:.3} s ({} succeed)",
                    b.sweep.cells, b.sweep.secs, b.sweep.successes
                )?;
                for (what, o) in [
                    ("joint 3 at 50 deg, none found", &b.offer_none),
                    ("joint 4 at 70 deg", &b.offer_found),
                ] {
                    writeln!(
                        w,
                        "offer search, {what}: median {:.1} ms, max {:.1} ms over {} runs{}",
                        o.median_ms,
                        o.max_ms,
                        o.runs,
                        o.moved_mm
                            .map(|m| format!(" (place moved {m:.1} mm)"))
                            .unwrap_or_default()
                    )?;
                }
                Ok(())
            })
        }
    }
}
