//! The SQLite store: users, sessions, the audit log, calibrations, recoveries and plans. WAL
//! with full synchronisation: what the API acknowledged survives a kill -9.
//!
//! History is append-only and the database itself enforces it: triggers refuse any UPDATE or
//! DELETE of a plan, a plan's status row or an audit row. A plan is written once (its id, hash
//! and body); each change of its status is a row of its own in `plan_status`. Session tokens are
//! kept only as their SHA-256. The data directory is created 0700 and the database's files are
//! 0600.

use rusqlite::{params, Connection, OptionalExtension};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::path::Path;
use std::sync::Mutex;

pub struct Db {
    conn: Mutex<Connection>,
    /// Bumped after every call that changed a row (an audit row comes with every action): the
    /// state stream carries it so that pages reload the audit when it moves, without polling.
    writes: std::sync::atomic::AtomicU64,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct AuditRow {
    pub id: i64,
    pub t_unix: f64,
    pub user: String,
    pub role: String,
    pub action: String,
    pub detail: String,
    pub plan_hash: Option<String>,
}

/// A stored session: who, and when it began and was last used (Unix seconds).
#[derive(Debug, Clone)]
pub struct SessionRow {
    pub token_sha256: String,
    pub user: String,
    pub role: String,
    pub created_unix: f64,
    pub last_seen_unix: f64,
}

/// A stored plan: written once, with its latest status.
#[derive(Debug, Clone)]
pub struct PlanRow {
    pub hash: String,
    pub json: String,
    pub status: String,
    pub reason: Option<String>,
}

pub fn now_unix() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// A database error, with what was being done.
#[derive(Debug, thiserror::Error)]
#[error("database: {0}")]
pub struct DbError(pub String);

impl From<rusqlite::Error> for DbError {
    fn from(e: rusqlite::Error) -> Self {
        DbError(e.to_string())
    }
}

const SCHEMA: &str = "
    PRAGMA journal_mode=WAL;
    PRAGMA synchronous=FULL;
    PRAGMA foreign_keys=ON;
    CREATE TABLE IF NOT EXISTS users (name TEXT PRIMARY KEY, role TEXT NOT NULL, hash TEXT NOT NULL);
    -- Tokens were once kept in clear: that table goes, its sessions with it.
    DROP TABLE IF EXISTS sessions;
    CREATE TABLE IF NOT EXISTS auth_sessions (token_sha256 TEXT PRIMARY KEY, user TEXT NOT NULL REFERENCES users(name),
        created REAL NOT NULL, last_seen REAL NOT NULL);
    CREATE TABLE IF NOT EXISTS audit (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, user TEXT NOT NULL, role TEXT NOT NULL,
        action TEXT NOT NULL, detail TEXT NOT NULL, plan_hash TEXT);
    CREATE TABLE IF NOT EXISTS calibrations (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, json TEXT NOT NULL);
    CREATE TABLE IF NOT EXISTS recoveries (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, json TEXT NOT NULL);
    -- `status` is the status the plan was written with (previewed); later ones are plan_status rows.
    CREATE TABLE IF NOT EXISTS plans (id TEXT PRIMARY KEY, t REAL NOT NULL, hash TEXT NOT NULL, status TEXT NOT NULL, json TEXT NOT NULL);
    CREATE TABLE IF NOT EXISTS plan_status (id INTEGER PRIMARY KEY AUTOINCREMENT, plan_id TEXT NOT NULL REFERENCES plans(id),
        t REAL NOT NULL, status TEXT NOT NULL, reason TEXT);
    CREATE INDEX IF NOT EXISTS plan_status_by_plan ON plan_status (plan_id, id);
    -- Plans written before status rows existed: their last status becomes their first row.
    INSERT INTO plan_status (plan_id, t, status, reason)
        SELECT id, t, status, 'recorded before status history' FROM plans
        WHERE id NOT IN (SELECT plan_id FROM plan_status);
    CREATE TRIGGER IF NOT EXISTS plans_written_once BEFORE UPDATE ON plans
        BEGIN SELECT RAISE(ABORT, 'plans are append-only: a stored plan never changes'); END;
    CREATE TRIGGER IF NOT EXISTS plans_kept BEFORE DELETE ON plans
        BEGIN SELECT RAISE(ABORT, 'plans are append-only: a stored plan is never deleted'); END;
    CREATE TRIGGER IF NOT EXISTS plan_status_written_once BEFORE UPDATE ON plan_status
        BEGIN SELECT RAISE(ABORT, 'plan status rows are append-only'); END;
    CREATE TRIGGER IF NOT EXISTS plan_status_kept BEFORE DELETE ON plan_status
        BEGIN SELECT RAISE(ABORT, 'plan status rows are append-only'); END;
    CREATE TRIGGER IF NOT EXISTS audit_written_once BEFORE UPDATE ON audit
        BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
    CREATE TRIGGER IF NOT EXISTS audit_kept BEFORE DELETE ON audit
        BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
";

/// The SHA-256 of a session token, hex: what the database keeps.
pub fn token_digest(token: &str) -> String {
    use sha2::Digest;
    format!("{:x}", sha2::Sha256::digest(token.as_bytes()))
}

/// Creates the data directory 0700 when it is not there; the database file and its WAL and
/// shared-memory files 0600 (SQLite gives the latter two the database file's mode).
fn prepare_files(dir: &Path, db: &Path) -> Result<(), String> {
    if !dir.is_dir() {
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .map_err(|e| format!("data directory {}: {e}", dir.display()))?;
    }
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .mode(0o600)
        .open(db)
        .map_err(|e| format!("{}: {e}", db.display()))?;
    for suffix in ["", "-wal", "-shm"] {
        let p = std::path::PathBuf::from(format!("{}{suffix}", db.display()));
        if p.exists() {
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600))
                .map_err(|e| format!("{}: {e}", p.display()))?;
        }
    }
    Ok(())
}

impl Db {
    pub fn open(dir: &Path) -> Result<Self, String> {
        let path = dir.join("vlink.sqlite3");
        prepare_files(dir, &path)?;
        let conn = Connection::open(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(|e| format!("{}: {e}", path.display()))?;
        conn.execute_batch(SCHEMA)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self {
            conn: Mutex::new(conn),
            writes: std::sync::atomic::AtomicU64::new(0),
        })
    }

    fn with<T>(&self, f: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> Result<T, DbError> {
        let conn = self
            .conn
            .lock()
            .map_err(|_| DbError("database lock poisoned".to_string()))?;
        let before = conn.total_changes();
        let r = f(&conn).map_err(DbError::from);
        if conn.total_changes() != before {
            self.writes
                .fetch_add(1, std::sync::atomic::Ordering::Release);
        }
        r
    }

    /// How many calls have changed the database since the server started (see `writes`).
    pub fn writes(&self) -> u64 {
        self.writes.load(std::sync::atomic::Ordering::Acquire)
    }

    pub fn add_user(&self, name: &str, role: &str, hash: &str) -> Result<(), DbError> {
        self.with(|c| c.execute("INSERT INTO users (name, role, hash) VALUES (?1, ?2, ?3) ON CONFLICT(name) DO UPDATE SET role = ?2, hash = ?3", params![name, role, hash]).map(|_| ()))
    }

    pub fn user(&self, name: &str) -> Result<Option<(String, String)>, DbError> {
        self.with(|c| {
            c.query_row(
                "SELECT role, hash FROM users WHERE name = ?1",
                params![name],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
        })
    }

    /// A new session, with the audit row of the login, in one transaction.
    pub fn add_session(
        &self,
        token_sha256: &str,
        user: &str,
        t_unix: f64,
        audit: &AuditEntry,
    ) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            tx.execute(
                "INSERT INTO auth_sessions (token_sha256, user, created, last_seen) VALUES (?1, ?2, ?3, ?3)",
                params![token_sha256, user, t_unix],
            )?;
            audit.insert(&tx, t_unix)?;
            tx.commit()
        })
    }

    /// Every stored session with its user's role (the server's session table at start).
    pub fn sessions(&self) -> Result<Vec<SessionRow>, DbError> {
        self.with(|c| {
            let mut st = c.prepare(
                "SELECT token_sha256, users.name, users.role, created, last_seen FROM auth_sessions JOIN users ON users.name = auth_sessions.user",
            )?;
            let rows = st.query_map([], |r| {
                Ok(SessionRow {
                    token_sha256: r.get(0)?,
                    user: r.get(1)?,
                    role: r.get(2)?,
                    created_unix: r.get(3)?,
                    last_seen_unix: r.get(4)?,
                })
            })?;
            rows.collect()
        })
    }

    pub fn touch_session(&self, token_sha256: &str, t_unix: f64) -> Result<(), DbError> {
        self.with(|c| {
            c.execute(
                "UPDATE auth_sessions SET last_seen = ?2 WHERE token_sha256 = ?1",
                params![token_sha256, t_unix],
            )
            .map(|_| ())
        })
    }

    /// Ends a session; with the audit row of the logout when given, in one transaction.
    pub fn drop_session(
        &self,
        token_sha256: &str,
        audit: Option<&AuditEntry>,
    ) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            tx.execute(
                "DELETE FROM auth_sessions WHERE token_sha256 = ?1",
                params![token_sha256],
            )?;
            if let Some(a) = audit {
                a.insert(&tx, now_unix())?;
            }
            tx.commit()
        })
    }

    pub fn audit(
        &self,
        user: &str,
        role: &str,
        action: &str,
        detail: &str,
        plan_hash: Option<&str>,
    ) -> Result<(), DbError> {
        self.with(|c| c.execute("INSERT INTO audit (t, user, role, action, detail, plan_hash) VALUES (?1, ?2, ?3, ?4, ?5, ?6)", params![now_unix(), user, role, action, detail, plan_hash]).map(|_| ()))
    }

    pub fn audit_log(&self, limit: i64) -> Result<Vec<AuditRow>, DbError> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id, t, user, role, action, detail, plan_hash FROM audit ORDER BY id DESC LIMIT ?1")?;
            let rows = st.query_map(params![limit], |r| {
                Ok(AuditRow { id: r.get(0)?, t_unix: r.get(1)?, user: r.get(2)?, role: r.get(3)?, action: r.get(4)?, detail: r.get(5)?, plan_hash: r.get(6)? })
            })?;
            rows.collect()
        })
    }

    /// The audit rows after row `after_id`, oldest first, at most `limit`.
    pub fn audit_since(&self, after_id: i64, limit: i64) -> Result<Vec<AuditRow>, DbError> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id, t, user, role, action, detail, plan_hash FROM audit WHERE id > ?1 ORDER BY id ASC LIMIT ?2")?;
            let rows = st.query_map(params![after_id, limit], |r| {
                Ok(AuditRow { id: r.get(0)?, t_unix: r.get(1)?, user: r.get(2)?, role: r.get(3)?, action: r.get(4)?, detail: r.get(5)?, plan_hash: r.get(6)? })
            })?;
            rows.collect()
        })
    }

    /// A new calibration, with the audit row that records it, in one transaction.
    pub fn save_calibration(&self, json: &str, audit: &AuditEntry) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            tx.execute(
                "INSERT INTO calibrations (t, json) VALUES (?1, ?2)",
                params![t, json],
            )?;
            audit.insert(&tx, t)?;
            tx.commit()
        })
    }

    /// A calibration made by the run `plan_id`, with the run's status `verified` and `audit`,
    /// in one transaction: a kill between them leaves neither.
    pub fn save_run_calibration(
        &self,
        json: &str,
        plan_id: &str,
        audit: &[AuditEntry],
    ) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            tx.execute(
                "INSERT INTO calibrations (t, json) VALUES (?1, ?2)",
                params![t, json],
            )?;
            verified_in(&tx, plan_id, t, audit)?;
            tx.commit()
        })
    }

    pub fn latest_calibration(&self) -> Result<Option<String>, DbError> {
        self.with(|c| {
            c.query_row(
                "SELECT json FROM calibrations ORDER BY id DESC LIMIT 1",
                [],
                |r| r.get(0),
            )
            .optional()
        })
    }

    /// The id the next recovery will get (recordings are named for it before it is saved;
    /// only one recovery is saved at a time, under the workflow's lock).
    pub fn next_recovery_id(&self) -> Result<i64, DbError> {
        self.with(|c| {
            c.query_row("SELECT coalesce(max(id), 0) + 1 FROM recoveries", [], |r| {
                r.get(0)
            })
        })
    }

    /// A new recovery with the id [`Db::next_recovery_id`] gave, and the audit row that
    /// records it, in one transaction.
    pub fn save_recovery(&self, id: i64, json: &str, audit: &AuditEntry) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            tx.execute(
                "INSERT INTO recoveries (id, t, json) VALUES (?1, ?2, ?3)",
                params![id, t, json],
            )?;
            audit.insert(&tx, t)?;
            tx.commit()
        })
    }

    /// A recovery made by a look motion (`plan_id`), the plan verified and the audit rows, in
    /// one transaction: the recovery's id is taken inside it. Returns the id.
    pub fn save_look_recovery(
        &self,
        json: &str,
        plan_id: &str,
        audit: &[AuditEntry],
    ) -> Result<i64, DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            let id: i64 =
                tx.query_row("SELECT coalesce(max(id), 0) + 1 FROM recoveries", [], |r| {
                    r.get(0)
                })?;
            tx.execute(
                "INSERT INTO recoveries (id, t, json) VALUES (?1, ?2, ?3)",
                params![id, t, json],
            )?;
            verified_in(&tx, plan_id, t, audit)?;
            tx.commit()?;
            Ok(id)
        })
    }

    /// Writes a new plan, previewed, with the audit row that records it, in one transaction:
    /// both or neither. An id already taken is an error (ids are never reused).
    pub fn save_plan(
        &self,
        id: &str,
        hash: &str,
        json: &str,
        audit: &AuditEntry,
    ) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            tx.execute(
                "INSERT INTO plans (id, t, hash, status, json) VALUES (?1, ?2, ?3, 'previewed', ?4)",
                params![id, t, hash, json],
            )?;
            tx.execute(
                "INSERT INTO plan_status (plan_id, t, status, reason) VALUES (?1, ?2, 'previewed', NULL)",
                params![id, t],
            )?;
            audit.insert(&tx, t)?;
            tx.commit()
        })
    }

    /// A new status for a plan, with the audit rows that record it, in one transaction.
    pub fn set_plan_status(
        &self,
        id: &str,
        status: &str,
        reason: Option<&str>,
        audit: &[AuditEntry],
    ) -> Result<(), DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let t = now_unix();
            tx.execute(
                "INSERT INTO plan_status (plan_id, t, status, reason) VALUES (?1, ?2, ?3, ?4)",
                params![id, t, status, reason],
            )?;
            for a in audit {
                a.insert(&tx, t)?;
            }
            tx.commit()
        })
    }

    pub fn plan(&self, id: &str) -> Result<Option<PlanRow>, DbError> {
        self.with(|c| {
            c.query_row(
                "SELECT plans.hash, plans.json, s.status, s.reason FROM plans
                 JOIN plan_status s ON s.id = (SELECT max(id) FROM plan_status WHERE plan_id = plans.id)
                 WHERE plans.id = ?1",
                params![id],
                |r| {
                    Ok(PlanRow {
                        hash: r.get(0)?,
                        json: r.get(1)?,
                        status: r.get(2)?,
                        reason: r.get(3)?,
                    })
                },
            )
            .optional()
        })
    }

    /// The largest number N of the stored plans' ids `plan-N` (0 when none): new ids continue
    /// after it, so an id is never given twice.
    pub fn last_plan_number(&self) -> Result<u64, DbError> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id FROM plans")?;
            let ids = st.query_map([], |r| r.get::<_, String>(0))?;
            let mut last = 0u64;
            for id in ids {
                if let Some(n) = id?
                    .strip_prefix("plan-")
                    .and_then(|n| n.parse::<u64>().ok())
                {
                    last = last.max(n);
                }
            }
            Ok(last)
        })
    }

    /// Plans left executing or approved by a previous run get a status row `aborted` (the cell
    /// restarts stopped), audited. Returns their ids.
    pub fn abort_interrupted(&self) -> Result<Vec<String>, DbError> {
        self.with(|c| {
            let tx = c.unchecked_transaction()?;
            let ids: Vec<String> = {
                let mut st = tx.prepare(
                    "SELECT plan_id FROM plan_status s WHERE s.id = (SELECT max(id) FROM plan_status WHERE plan_id = s.plan_id)
                     AND s.status IN ('executing', 'approved')",
                )?;
                let rows = st.query_map([], |r| r.get(0))?;
                rows.collect::<rusqlite::Result<_>>()?
            };
            let t = now_unix();
            for id in &ids {
                tx.execute(
                    "INSERT INTO plan_status (plan_id, t, status, reason) VALUES (?1, ?2, 'aborted', 'the server restarted')",
                    params![id, t],
                )?;
                AuditEntry::system("server", "plan_aborted", &format!("{id}: the server restarted"))
                    .insert(&tx, t)?;
            }
            if !ids.is_empty() {
                AuditEntry::system(
                    "server",
                    "restart",
                    &format!("{} interrupted plan(s) aborted: {}", ids.len(), ids.join(", ")),
                )
                .insert(&tx, t)?;
            }
            tx.commit()?;
            Ok(ids)
        })
    }
}

/// An audit row to write along with the change it records.
#[derive(Debug, Clone)]
pub struct AuditEntry {
    pub user: String,
    pub role: String,
    pub action: String,
    pub detail: String,
    pub plan_hash: Option<String>,
}

impl AuditEntry {
    pub fn system(user: &str, action: &str, detail: &str) -> Self {
        Self {
            user: user.into(),
            role: "system".into(),
            action: action.into(),
            detail: detail.into(),
            plan_hash: None,
        }
    }

    fn insert(&self, c: &Connection, t: f64) -> rusqlite::Result<()> {
        c.execute(
            "INSERT INTO audit (t, user, role, action, detail, plan_hash) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![t, self.user, self.role, self.action, self.detail, self.plan_hash],
        )
        .map(|_| ())
    }
}

/// Within `tx`: plan `plan_id` verified at `t`, with the audit rows (a motion's result and its
/// plan's end are written together).
fn verified_in(
    tx: &rusqlite::Transaction<'_>,
    plan_id: &str,
    t: f64,
    audit: &[AuditEntry],
) -> rusqlite::Result<()> {
    tx.execute(
        "INSERT INTO plan_status (plan_id, t, status, reason) VALUES (?1, ?2, 'verified', NULL)",
        params![plan_id, t],
    )?;
    for a in audit {
        a.insert(tx, t)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("vlink-db-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn entry() -> AuditEntry {
        AuditEntry::system("test", "plan_previewed", "plan-1")
    }

    #[test]
    fn history_cannot_be_rewritten_even_by_sql() {
        let dir = scratch("history");
        let db = Db::open(&dir).expect("db");
        db.save_plan("plan-1", "abc", "{}", &entry()).expect("plan");
        assert!(db.save_plan("plan-1", "def", "{}", &entry()).is_err());
        db.set_plan_status("plan-1", "approved", None, &[entry()])
            .expect("status");
        let p = db.plan("plan-1").expect("read").expect("plan");
        assert_eq!((p.hash.as_str(), p.status.as_str()), ("abc", "approved"));
        let conn = db.conn.lock().expect("lock");
        for sql in [
            "UPDATE plans SET hash = 'x'",
            "DELETE FROM plans",
            "UPDATE plan_status SET status = 'verified'",
            "DELETE FROM plan_status",
            "UPDATE audit SET detail = 'x'",
            "DELETE FROM audit",
        ] {
            let e = conn.execute(sql, []).expect_err(sql);
            assert!(e.to_string().contains("append-only"), "{sql}: {e}");
        }
    }

    #[test]
    fn ids_continue_and_interrupted_plans_are_aborted_in_a_row_of_their_own() {
        let dir = scratch("restore");
        let db = Db::open(&dir).expect("db");
        assert_eq!(db.last_plan_number().expect("n"), 0);
        for (id, status) in [("plan-2", "verified"), ("plan-9", "executing")] {
            db.save_plan(id, "h", "{}", &entry()).expect("plan");
            db.set_plan_status(id, status, None, &[]).expect("status");
        }
        drop(db);
        let db = Db::open(&dir).expect("again");
        assert_eq!(db.last_plan_number().expect("n"), 9);
        assert_eq!(db.abort_interrupted().expect("abort"), vec!["plan-9"]);
        let p = db.plan("plan-9").expect("read").expect("plan");
        assert_eq!(p.status, "aborted");
        assert_eq!(p.reason.as_deref(), Some("the server restarted"));
        assert_eq!(db.plan("plan-2").expect("r").expect("p").status, "verified");
        assert!(db.abort_interrupted().expect("again").is_empty());
    }

    #[test]
    fn the_files_are_the_owners_alone() {
        let dir = scratch("modes");
        let db = Db::open(&dir).expect("db");
        db.audit("a", "b", "c", "d", None).expect("write");
        let mode = |p: &Path| std::fs::metadata(p).expect("meta").permissions().mode() & 0o777;
        assert_eq!(mode(&dir), 0o700);
        for f in ["vlink.sqlite3", "vlink.sqlite3-wal", "vlink.sqlite3-shm"] {
            assert_eq!(mode(&dir.join(f)), 0o600, "{f}");
        }
    }
}
