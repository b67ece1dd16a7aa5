//! The recordings of executions (calibration runs and look motions are executions too): an MCAP
//! writer on the Foxglove context from the moment the arm reports a plan running until
//! [`POST_ROLL`] after it stopped and the server finished with the plan (its verification, or
//! the calibration run's calibration), at most [`MAX_AFTER`] after the stop; so it has every
//! channel the live endpoint has, the verdict's event included. Written as `.partial-*` first, then moved to
//! `recordings/<plan id>/recording.mcap` with a `recording.json` beside it: a recording is
//! there whole or not at all.
//!
//! The retention limit: after each new recording (a recovery's or an execution's), the oldest
//! are removed until all of them take at most `--recordings-max-mb`; the newest is always kept.

use crate::server::state::AppState;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use vlink_vision::recording as rec;

/// How long a recording goes on after its plan stops and its verification ends.
pub const POST_ROLL: Duration = Duration::from_secs(1);
/// The longest it goes on after the arm stopped, whatever the verification does.
pub const MAX_AFTER: Duration = Duration::from_secs(60);
/// A plan that runs longer (or an arm that never stops reporting it) is recorded in parts of
/// this length, `plan-N`, `plan-N-2`, ...: each is kept, listed and under the retention limit as
/// it ends, rather than one file growing for as long as the run lasts (about 440 MB a part).
pub const MAX_PART: Duration = Duration::from_secs(600);

/// The MCAP file in a recording's directory.
pub const MCAP_NAME: &str = "recording.mcap";
/// An execution's recording's description, beside it.
pub const INFO_NAME: &str = "recording.json";

/// An execution's `recording.json`.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct ExecutionInfo {
    pub plan_id: String,
    /// "task" (a pick and place, a point to point), "calibration" or "look".
    pub plan_kind: String,
    pub plan_hash: Option<String>,
    pub started_unix: f64,
    pub ended_unix: f64,
    pub bytes: u64,
    /// Camera frames the publisher was too far behind to send while it recorded (it skips to
    /// the newest rather than queue).
    #[serde(default)]
    pub camera_frames_skipped: u64,
}

/// A kept recording, as `GET /api/recordings` lists it.
#[derive(Debug, Clone, Serialize)]
pub struct Listed {
    pub id: String,
    /// "recovery" (a bundle and its MCAP copy) or "execution" (MCAP).
    pub kind: &'static str,
    pub bytes: u64,
    pub created_unix: f64,
    /// What `GET /api/recordings/{id}?format=` serves.
    pub formats: Vec<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub execution: Option<ExecutionInfo>,
}

/// Where recordings are kept, and how much they may take.
pub struct Recorder {
    pub dir: PathBuf,
    pub max_bytes: u64,
    lock: std::sync::Mutex<()>,
}

fn dir_bytes(dir: &Path) -> u64 {
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            match e.file_type() {
                Ok(t) if t.is_dir() => n += dir_bytes(&e.path()),
                Ok(_) => n += e.metadata().map(|m| m.len()).unwrap_or(0),
                Err(_) => {}
            }
        }
    }
    n
}

fn mtime_unix(p: &Path) -> f64 {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// `rec-N`, `plan-N` or `plan-N-M` (a plan's second recording, if ever).
pub fn valid_id(id: &str) -> bool {
    let digits = |s: &str| !s.is_empty() && s.len() <= 20 && s.chars().all(|c| c.is_ascii_digit());
    if let Some(n) = id.strip_prefix("rec-") {
        return digits(n);
    }
    if let Some(rest) = id.strip_prefix("plan-") {
        return match rest.split_once('-') {
            Some((a, b)) => digits(a) && digits(b),
            None => digits(rest),
        };
    }
    false
}

impl Recorder {
    pub fn new(dir: PathBuf, max_bytes: u64) -> Self {
        Self {
            dir,
            max_bytes,
            lock: std::sync::Mutex::new(()),
        }
    }

    /// Removes what a killed server left half-written (no writer runs before the server starts).
    pub fn clean_partials(&self) {
        if let Ok(rd) = std::fs::read_dir(&self.dir) {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(".partial-") {
                    let p = e.path();
                    let gone = if p.is_dir() {
                        std::fs::remove_dir_all(&p)
                    } else {
                        std::fs::remove_file(&p)
                    };
                    match gone {
                        Ok(()) => {
                            tracing::info!(path = %p.display(), "removed a recording left half-written")
                        }
                        Err(e) => {
                            tracing::warn!(path = %p.display(), error = %e, "could not remove a half-written recording")
                        }
                    }
                }
            }
        }
    }

    /// The kept recordings, newest first.
    pub fn list(&self) -> Vec<Listed> {
        let mut out = Vec::new();
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return out;
        };
        for e in rd.flatten() {
            let id = e.file_name().to_string_lossy().to_string();
            if !valid_id(&id) || !e.path().is_dir() {
                continue;
            }
            let path = e.path();
            let execution: Option<ExecutionInfo> = std::fs::read(path.join(INFO_NAME))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            let has_mcap = path.join(MCAP_NAME).is_file();
            let (kind, formats) = if id.starts_with("rec-") {
                let mut f = vec!["bundle"];
                if has_mcap {
                    f.push("mcap");
                }
                ("recovery", f)
            } else {
                ("execution", vec!["mcap"])
            };
            out.push(Listed {
                created_unix: execution
                    .as_ref()
                    .map(|x| x.ended_unix)
                    .unwrap_or_else(|| mtime_unix(&path)),
                bytes: dir_bytes(&path),
                id,
                kind,
                formats,
                execution,
            });
        }
        out.sort_by(|a, b| b.created_unix.total_cmp(&a.created_unix));
        out
    }

    /// Removes the oldest recordings until all take at most the limit, never `keep`. Returns
    /// the ids removed.
    pub fn prune(&self, keep: &str) -> Vec<String> {
        let _one_at_a_time = self.lock.lock();
        let mut all = self.list();
        let mut total: u64 = all.iter().map(|l| l.bytes).sum();
        let mut removed = Vec::new();
        // Oldest first.
        all.reverse();
        for l in all {
            if total <= self.max_bytes {
                break;
            }
            if l.id == keep {
                continue;
            }
            match std::fs::remove_dir_all(self.dir.join(&l.id)) {
                Ok(()) => {
                    total = total.saturating_sub(l.bytes);
                    removed.push(l.id);
                }
                Err(e) => {
                    tracing::warn!(id = %l.id, error = %e, "could not remove an old recording")
                }
            }
        }
        removed
    }
}

/// Prunes after `new_id` was kept, and says so in the audit log.
pub fn prune_after(state: &AppState, new_id: &str) {
    let removed = state.foxglove.recorder.prune(new_id);
    if !removed.is_empty() {
        let detail = format!(
            "{} (the recordings' limit is {:.0} MB)",
            removed.join(", "),
            state.foxglove.recorder.max_bytes as f64 / 1e6
        );
        tracing::info!(%detail, "old recordings removed");
        if let Err(e) = state
            .db
            .audit("cell", "system", "recordings_removed", &detail, None)
        {
            tracing::warn!(error = %e, "could not record the recordings' removal");
        }
    }
}

struct Active {
    info: ExecutionInfo,
    partial: PathBuf,
    writer: Option<foxglove::McapWriterHandle<std::io::BufWriter<std::fs::File>>>,
    /// When this recording (part) began.
    started: Instant,
    /// When the arm stopped running the plan.
    ended: Option<Instant>,
    /// When the server was done with it after that (its verification ended).
    done: Option<Instant>,
}

/// The publisher's recording: none, or the one of the plan running.
#[derive(Default)]
pub struct Running {
    active: Option<Active>,
}

impl Running {
    /// `n` camera frames skipped by the publisher.
    pub fn skipped(&mut self, n: u64) {
        if let Some(a) = self.active.as_mut() {
            a.info.camera_frames_skipped += n;
        }
    }

    /// The arm's new state: a plan started (a recording begins), or stopped (it ends after
    /// [`POST_ROLL`]).
    pub fn on_state(
        &mut self,
        state: &AppState,
        js: &crate::server::rig::JointState,
        prediction: Option<&crate::server::cell::Prediction>,
    ) {
        let running = js.executing.as_ref().map(|p| p.plan_id.as_str());
        match (&mut self.active, running) {
            (None, Some(id)) => self.begin(state, id, prediction),
            (Some(a), Some(id)) if a.info.plan_id == id => {
                a.ended = None;
                a.done = None;
            }
            (Some(_), Some(id)) => {
                self.finish(state);
                self.begin(state, id, prediction);
            }
            (Some(a), None) => {
                if a.ended.is_none() {
                    a.ended = Some(Instant::now());
                }
            }
            (None, None) => {}
        }
    }

    /// Ends a recording whose plan stopped, and was done with, long enough ago, or a part that
    /// reached [`MAX_PART`].
    pub fn tick(&mut self, state: &AppState) {
        let Some(a) = self.active.as_mut() else {
            return;
        };
        if a.started.elapsed() >= MAX_PART {
            // The next joint state that still reports the plan begins the next part.
            self.finish(state);
            return;
        }
        let Some(stopped) = a.ended else { return };
        let done_with = state.workflow.lock().is_ok_and(|w| {
            w.plan(&a.info.plan_id)
                .is_none_or(|p| p.status != crate::server::workflow::PlanStatus::Executing)
        });
        match a.done {
            None if done_with => a.done = Some(Instant::now()),
            Some(_) if !done_with => a.done = None,
            _ => {}
        }
        if a.done.is_some_and(|t| t.elapsed() >= POST_ROLL) || stopped.elapsed() >= MAX_AFTER {
            self.finish(state);
        }
    }

    fn begin(
        &mut self,
        state: &AppState,
        plan_id: &str,
        prediction: Option<&crate::server::cell::Prediction>,
    ) {
        let (plan_kind, plan_hash, handeye) = match state.workflow.lock() {
            Ok(w) => {
                let handeye = w.calibration().map(|c| c.file());
                match w.plan(plan_id) {
                    Some(p) => (
                        match p.kind {
                            crate::server::workflow::PlanKind::Task => "task",
                            crate::server::workflow::PlanKind::Calibration { .. } => "calibration",
                            crate::server::workflow::PlanKind::Look { .. } => "look",
                        }
                        .to_string(),
                        Some(p.hash.clone()),
                        handeye,
                    ),
                    // A plan the arm runs that this server did not plan: recorded all the same.
                    None => ("unknown".to_string(), None, handeye),
                }
            }
            Err(_) => return,
        };
        let dir = &state.foxglove.recorder.dir;
        if let Err(e) = std::fs::create_dir_all(dir) {
            tracing::warn!(error = %e, "no recording of {plan_id}: cannot make the recordings' directory");
            return;
        }
        let partial = dir.join(format!(".partial-{plan_id}-{}.mcap", std::process::id()));
        let _ = std::fs::remove_file(&partial);
        let opts = foxglove::McapWriteOptions::new()
            .compression(Some(foxglove::McapCompression::Zstd))
            .compression_threads(0);
        let writer = match state
            .foxglove
            .ctx
            .mcap_writer_with_options(opts)
            .create_new_buffered_file(&partial)
        {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!(error = %e, "no recording of {plan_id}");
                return;
            }
        };
        let info = ExecutionInfo {
            plan_id: plan_id.to_string(),
            plan_kind,
            plan_hash,
            started_unix: crate::server::db::now_unix(),
            ended_unix: 0.0,
            bytes: 0,
            camera_frames_skipped: 0,
        };
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("kind".to_string(), "execution".to_string());
        meta.insert(
            "execution".to_string(),
            serde_json::to_string(&info).unwrap_or_default(),
        );
        meta.insert("arm".to_string(), state.cell.arm.name().to_string());
        if let Some(file) = &handeye {
            meta.insert(
                "handeye".to_string(),
                serde_json::to_string(file).unwrap_or_default(),
            );
        }
        // What a bundle needs besides the frames (the tag, the camera's nominal intrinsics, the
        // calibration): `vlink calibrate` and `vlink recover` read the frames at rest of it.
        if let Some(k) = state.cell.camera.intrinsics() {
            let t = state.cell.camera.tag();
            let tag = vlink_vision::bundle::TagSpec {
                family: t.family.clone(),
                id: t.id,
                size_m: t.size_m,
                cube: Vec::new(),
            };
            if let Ok(json) = rec::meta_json(&tag, &k, handeye.as_ref()) {
                meta.insert("recording".to_string(), json);
            }
        }
        if let Err(e) = writer.write_metadata("vlink", meta) {
            tracing::warn!(error = %e, "a recording's metadata");
        }
        // What changes rarely, at the start of the file.
        let k = prediction
            .map(|p| p.intrinsics)
            .or_else(|| state.cell.camera.intrinsics());
        if let Some(k) = k {
            state
                .foxglove
                .channels
                .calibration
                .log(&rec::camera_calibration(&k, crate::server::db::now_unix()));
        }
        tracing::info!(plan = plan_id, "recording the execution");
        self.active = Some(Active {
            info,
            partial,
            writer: Some(writer),
            started: Instant::now(),
            ended: None,
            done: None,
        });
    }

    fn finish(&mut self, state: &AppState) {
        let Some(mut a) = self.active.take() else {
            return;
        };
        let closed = a.writer.take().map(|w| w.close());
        let flushed = match closed {
            Some(Ok(mut f)) => std::io::Write::flush(&mut f).map_err(|e| e.to_string()),
            Some(Err(e)) => Err(e.to_string()),
            None => Err("no writer".into()),
        };
        if let Err(e) = flushed {
            tracing::warn!(plan = %a.info.plan_id, error = %e, "a recording could not be finished: dropped");
            let _ = std::fs::remove_file(&a.partial);
            return;
        }
        a.info.ended_unix = crate::server::db::now_unix();
        a.info.bytes = std::fs::metadata(&a.partial).map(|m| m.len()).unwrap_or(0);
        let dir = &state.foxglove.recorder.dir;
        let mut id = a.info.plan_id.clone();
        let mut n = 2;
        while dir.join(&id).exists() {
            id = format!("{}-{n}", a.info.plan_id);
            n += 1;
        }
        let staging = dir.join(format!(".partial-{id}-dir"));
        let kept = (|| -> std::io::Result<()> {
            std::fs::create_dir_all(&staging)?;
            std::fs::rename(&a.partial, staging.join(MCAP_NAME))?;
            let json = serde_json::to_vec_pretty(&a.info).map_err(std::io::Error::other)?;
            std::fs::write(staging.join(INFO_NAME), json)?;
            std::fs::rename(&staging, dir.join(&id))
        })();
        if let Err(e) = kept {
            tracing::warn!(plan = %a.info.plan_id, error = %e, "a recording could not be kept");
            let _ = std::fs::remove_dir_all(&staging);
            let _ = std::fs::remove_file(&a.partial);
            return;
        }
        let detail = format!(
            "{id}: {} ({:.1} MB, {:.1} s)",
            a.info.plan_kind,
            a.info.bytes as f64 / 1e6,
            a.info.ended_unix - a.info.started_unix
        );
        tracing::info!(%detail, "an execution's recording kept");
        if let Err(e) = state
            .db
            .audit("cell", "system", "recording_saved", &detail, None)
        {
            tracing::warn!(error = %e, "could not record a recording");
        }
        prune_after(state, &id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording(dir: &Path, id: &str, bytes: usize, age_secs: u64) {
        let d = dir.join(id);
        std::fs::create_dir_all(&d).expect("dir");
        let f = d.join(MCAP_NAME);
        std::fs::write(&f, vec![0u8; bytes]).expect("write");
        let t = std::time::SystemTime::now() - Duration::from_secs(age_secs);
        let file = std::fs::File::options().write(true).open(&f).expect("open");
        file.set_modified(t).expect("mtime");
        std::fs::File::open(&d).expect("dir").set_modified(t).ok();
    }

    #[test]
    fn past_the_limit_the_oldest_recordings_go_and_the_newest_stays() {
        let dir = std::env::temp_dir().join(format!("vlink-retention-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        recording(&dir, "rec-1", 400_000, 400);
        recording(&dir, "plan-2", 300_000, 300);
        recording(&dir, "rec-3", 200_000, 200);
        // Not recordings: never counted, never removed.
        std::fs::create_dir_all(dir.join("notes")).expect("dir");
        std::fs::write(dir.join("notes").join("x"), vec![0u8; 900_000]).expect("write");
        let r = Recorder::new(dir.clone(), 600_000);
        let listed: Vec<String> = r.list().into_iter().map(|l| l.id).collect();
        assert_eq!(listed, ["rec-3", "plan-2", "rec-1"]);
        // 900 kB kept, the limit is 600 kB: the oldest (rec-1) goes, then 500 kB fit.
        recording(&dir, "plan-4", 100_000, 0);
        assert_eq!(r.prune("plan-4"), ["rec-1"]);
        assert!(dir.join("notes").join("x").is_file());
        // The newest is kept even alone past the limit.
        recording(&dir, "plan-5", 2_000_000, 0);
        let gone = r.prune("plan-5");
        assert_eq!(gone, ["plan-2", "rec-3", "plan-4"]);
        assert!(dir.join("plan-5").join(MCAP_NAME).is_file());
        // Under the limit: nothing goes.
        let r = Recorder::new(dir.clone(), 10_000_000);
        assert!(r.prune("plan-5").is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// What a kill -9 leaves (an execution's file, a recovery's or a part's directory being
    /// written) goes at the next start; whole recordings stay.
    #[test]
    fn a_killed_servers_half_written_recordings_go_at_the_next_start() {
        let dir = std::env::temp_dir().join(format!("vlink-partials-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        recording(&dir, "rec-1", 1000, 10);
        std::fs::write(dir.join(".partial-plan-2-4242.mcap"), b"\x89MCAP0\r\n").expect("file");
        std::fs::create_dir_all(dir.join(".partial-abc").join("frames")).expect("dir");
        std::fs::create_dir_all(dir.join(".partial-plan-3-dir")).expect("dir");
        Recorder::new(dir.clone(), 1 << 30).clean_partials();
        let left: Vec<String> = std::fs::read_dir(&dir)
            .expect("dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(left, ["rec-1"]);
        assert!(dir.join("rec-1").join(MCAP_NAME).is_file());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn recording_ids_are_recoveries_or_plans_and_nothing_else() {
        for ok in ["rec-1", "rec-42", "plan-7", "plan-7-2"] {
            assert!(valid_id(ok), "{ok}");
        }
        for bad in [
            "rec-",
            "rec-x",
            "plan-",
            "plan-1-",
            "plan--1",
            "../rec-1",
            "rec-1/..",
            ".partial-1",
            "notes",
            "plan-1-2-3",
            "rec-1 ",
        ] {
            assert!(!valid_id(bad), "{bad}");
        }
    }
}
