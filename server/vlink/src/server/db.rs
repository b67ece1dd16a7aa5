//! The SQLite store: users, sessions, the audit log, calibrations, recoveries and plans. WAL
//! with full synchronisation: what the API acknowledged survives a kill -9.

use rusqlite::{params, Connection, OptionalExtension};
use std::path::Path;
use std::sync::Mutex;

pub struct Db {
    conn: Mutex<Connection>,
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

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl Db {
    pub fn open(dir: &Path) -> Result<Self, String> {
        std::fs::create_dir_all(dir)
            .map_err(|e| format!("data directory {}: {e}", dir.display()))?;
        let path = dir.join("vlink.sqlite3");
        let conn = Connection::open(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        conn.execute_batch(
            "PRAGMA journal_mode=WAL;
             PRAGMA synchronous=FULL;
             PRAGMA foreign_keys=ON;
             CREATE TABLE IF NOT EXISTS users (name TEXT PRIMARY KEY, role TEXT NOT NULL, hash TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS sessions (token TEXT PRIMARY KEY, user TEXT NOT NULL REFERENCES users(name), created REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS audit (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, user TEXT NOT NULL, role TEXT NOT NULL,
                 action TEXT NOT NULL, detail TEXT NOT NULL, plan_hash TEXT);
             CREATE TABLE IF NOT EXISTS calibrations (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, json TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS recoveries (id INTEGER PRIMARY KEY AUTOINCREMENT, t REAL NOT NULL, json TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS plans (id TEXT PRIMARY KEY, t REAL NOT NULL, hash TEXT NOT NULL, status TEXT NOT NULL, json TEXT NOT NULL);",
        )
        .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self {
            conn: Mutex::new(conn),
        })
    }

    fn with<T>(&self, f: impl FnOnce(&Connection) -> rusqlite::Result<T>) -> Result<T, String> {
        let conn = self
            .conn
            .lock()
            .map_err(|_| "database lock poisoned".to_string())?;
        f(&conn).map_err(|e| e.to_string())
    }

    pub fn add_user(&self, name: &str, role: &str, hash: &str) -> Result<(), String> {
        self.with(|c| c.execute("INSERT INTO users (name, role, hash) VALUES (?1, ?2, ?3) ON CONFLICT(name) DO UPDATE SET role = ?2, hash = ?3", params![name, role, hash]).map(|_| ()))
    }

    pub fn user(&self, name: &str) -> Result<Option<(String, String)>, String> {
        self.with(|c| {
            c.query_row(
                "SELECT role, hash FROM users WHERE name = ?1",
                params![name],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()
        })
    }

    pub fn add_session(&self, token: &str, user: &str) -> Result<(), String> {
        self.with(|c| {
            c.execute(
                "INSERT INTO sessions (token, user, created) VALUES (?1, ?2, ?3)",
                params![token, user, now()],
            )
            .map(|_| ())
        })
    }

    pub fn session(&self, token: &str) -> Result<Option<(String, String)>, String> {
        self.with(|c| {
            c.query_row("SELECT users.name, users.role FROM sessions JOIN users ON users.name = sessions.user WHERE token = ?1", params![token], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()
        })
    }

    pub fn drop_session(&self, token: &str) -> Result<(), String> {
        self.with(|c| {
            c.execute("DELETE FROM sessions WHERE token = ?1", params![token])
                .map(|_| ())
        })
    }

    pub fn audit(
        &self,
        user: &str,
        role: &str,
        action: &str,
        detail: &str,
        plan_hash: Option<&str>,
    ) -> Result<(), String> {
        self.with(|c| c.execute("INSERT INTO audit (t, user, role, action, detail, plan_hash) VALUES (?1, ?2, ?3, ?4, ?5, ?6)", params![now(), user, role, action, detail, plan_hash]).map(|_| ()))
    }

    pub fn audit_log(&self, limit: i64) -> Result<Vec<AuditRow>, String> {
        self.with(|c| {
            let mut st = c.prepare("SELECT id, t, user, role, action, detail, plan_hash FROM audit ORDER BY id DESC LIMIT ?1")?;
            let rows = st.query_map(params![limit], |r| {
                Ok(AuditRow { id: r.get(0)?, t_unix: r.get(1)?, user: r.get(2)?, role: r.get(3)?, action: r.get(4)?, detail: r.get(5)?, plan_hash: r.get(6)? })
            })?;
            rows.collect()
        })
    }

    pub fn save_calibration(&self, json: &str) -> Result<(), String> {
        self.with(|c| {
            c.execute(
                "INSERT INTO calibrations (t, json) VALUES (?1, ?2)",
                params![now(), json],
            )
            .map(|_| ())
        })
    }

    pub fn latest_calibration(&self) -> Result<Option<String>, String> {
        self.with(|c| {
            c.query_row(
                "SELECT json FROM calibrations ORDER BY id DESC LIMIT 1",
                [],
                |r| r.get(0),
            )
            .optional()
        })
    }

    pub fn save_recovery(&self, json: &str) -> Result<i64, String> {
        self.with(|c| {
            c.execute(
                "INSERT INTO recoveries (t, json) VALUES (?1, ?2)",
                params![now(), json],
            )?;
            Ok(c.last_insert_rowid())
        })
    }

    pub fn save_plan(&self, id: &str, hash: &str, status: &str, json: &str) -> Result<(), String> {
        self.with(|c| c.execute("INSERT INTO plans (id, t, hash, status, json) VALUES (?1, ?2, ?3, ?4, ?5) ON CONFLICT(id) DO UPDATE SET status = ?4", params![id, now(), hash, status, json]).map(|_| ()))
    }

    pub fn set_plan_status(&self, id: &str, status: &str) -> Result<(), String> {
        self.with(|c| {
            c.execute(
                "UPDATE plans SET status = ?2 WHERE id = ?1",
                params![id, status],
            )
            .map(|_| ())
        })
    }

    pub fn plan(&self, id: &str) -> Result<Option<(String, String, String)>, String> {
        self.with(|c| {
            c.query_row(
                "SELECT hash, status, json FROM plans WHERE id = ?1",
                params![id],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .optional()
        })
    }

    /// Plans left executing or approved by a previous run: marked aborted (the cell restarts
    /// stopped). Returns how many.
    pub fn abort_interrupted(&self) -> Result<usize, String> {
        self.with(|c| {
            c.execute(
                "UPDATE plans SET status = 'aborted' WHERE status IN ('executing', 'approved')",
                [],
            )
        })
    }
}
