//! Sessions in memory (what every request's authentication reads: no database, no lock that a
//! login or a plan holds for long) and the throttle on failed logins.
//!
//! A session expires after `idle_secs` without a REST request and `max_secs` after its login,
//! whichever comes first. Only the tokens' SHA-256 is kept, here and in the database.

use super::roles::Role;
use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::sync::{Mutex, RwLock};

/// A live session.
#[derive(Debug, Clone)]
struct Live {
    user: String,
    role: Role,
    created_unix: f64,
    last_seen_unix: f64,
    /// The last `last_seen` written to the database.
    persisted_seen_unix: f64,
}

/// Why a token does not authenticate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoSession {
    /// No such session (never was, logged out, or dropped at a restart).
    Unknown,
    /// It was, and expired.
    Expired,
}

/// A session that authenticates, as a request sees it.
#[derive(Debug, Clone)]
pub struct Found {
    pub user: String,
    pub role: Role,
    /// When its `last_seen` should be written to the database (it changed by more than a minute).
    pub persist_seen: Option<f64>,
}

pub struct Sessions {
    live: RwLock<HashMap<String, Live>>,
    pub idle_secs: f64,
    pub max_secs: f64,
}

impl Sessions {
    pub fn new(idle_secs: f64, max_secs: f64) -> Self {
        Self {
            live: RwLock::new(HashMap::new()),
            idle_secs,
            max_secs,
        }
    }

    fn expired(&self, s: &Live, now: f64) -> bool {
        now - s.created_unix > self.max_secs || now - s.last_seen_unix > self.idle_secs
    }

    /// Adds a session (at login, or from the database at start).
    pub fn insert(&self, digest: &str, user: &str, role: Role, created: f64, last_seen: f64) {
        if let Ok(mut m) = self.live.write() {
            m.insert(
                digest.to_string(),
                Live {
                    user: user.to_string(),
                    role,
                    created_unix: created,
                    last_seen_unix: last_seen,
                    persisted_seen_unix: last_seen,
                },
            );
        }
    }

    /// The session of `digest` at `now`; `touch` counts this as activity (a REST request).
    pub fn find(&self, digest: &str, now: f64, touch: bool) -> Result<Found, NoSession> {
        {
            let m = self.live.read().map_err(|_| NoSession::Unknown)?;
            let s = m.get(digest).ok_or(NoSession::Unknown)?;
            if self.expired(s, now) {
                return Err(NoSession::Expired);
            }
            if !touch {
                return Ok(Found {
                    user: s.user.clone(),
                    role: s.role,
                    persist_seen: None,
                });
            }
        }
        let mut m = self.live.write().map_err(|_| NoSession::Unknown)?;
        let s = m.get_mut(digest).ok_or(NoSession::Unknown)?;
        s.last_seen_unix = s.last_seen_unix.max(now);
        let persist_seen = (s.last_seen_unix - s.persisted_seen_unix > 60.0).then(|| {
            s.persisted_seen_unix = s.last_seen_unix;
            s.last_seen_unix
        });
        Ok(Found {
            user: s.user.clone(),
            role: s.role,
            persist_seen,
        })
    }

    /// Whether `digest` is a live session (for open WebSockets; not activity).
    pub fn is_live(&self, digest: &str, now: f64) -> bool {
        self.find(digest, now, false).is_ok()
    }

    pub fn remove(&self, digest: &str) {
        if let Ok(mut m) = self.live.write() {
            m.remove(digest);
        }
    }

    /// Drops the expired sessions; returns their digests (for the database).
    pub fn prune(&self, now: f64) -> Vec<String> {
        let Ok(mut m) = self.live.write() else {
            return Vec::new();
        };
        let gone: Vec<String> = m
            .iter()
            .filter(|(_, s)| self.expired(s, now))
            .map(|(d, _)| d.clone())
            .collect();
        for d in &gone {
            m.remove(d);
        }
        gone
    }
}

/// Failed logins of one key within the window, and its lockout.
#[derive(Debug, Default)]
struct Failures {
    times: VecDeque<f64>,
    locked_until: f64,
    lockouts: u32,
}

impl Failures {
    /// Records a failure at `now`; locks when `limit` fell within `window` seconds.
    fn fail(&mut self, now: f64, limit: usize) {
        while self.times.front().is_some_and(|&t| now - t > WINDOW_SECS) {
            self.times.pop_front();
        }
        self.times.push_back(now);
        if self.times.len() >= limit {
            self.lockouts = (self.lockouts + 1).min(16);
            let secs =
                (FIRST_LOCKOUT_SECS * 2f64.powi(self.lockouts as i32 - 1)).min(MAX_LOCKOUT_SECS);
            self.locked_until = now + secs;
            self.times.clear();
        }
    }

    fn retry_after(&self, now: f64) -> Option<u64> {
        (now < self.locked_until).then(|| (self.locked_until - now).ceil().max(1.0) as u64)
    }

    fn stale(&self, now: f64) -> bool {
        now >= self.locked_until && self.times.back().is_none_or(|&t| now - t > WINDOW_SECS)
    }
}

/// Failures within this many seconds count together.
pub const WINDOW_SECS: f64 = 300.0;
/// Failed logins for one user from one address before a lockout.
pub const USER_ADDRESS_LIMIT: usize = 5;
/// Failed logins from one address (any user) before a lockout.
pub const ADDRESS_LIMIT: usize = 30;
/// The first lockout; each next one doubles, up to [`MAX_LOCKOUT_SECS`].
pub const FIRST_LOCKOUT_SECS: f64 = 30.0;
pub const MAX_LOCKOUT_SECS: f64 = 900.0;
/// Keys kept at most; past that the stale ones are forgotten first.
const MAX_KEYS: usize = 20_000;

/// The throttle on failed logins, per (user, client address) and per client address. There is
/// no lockout per user alone: a flood from other addresses cannot lock the real user out.
#[derive(Default)]
pub struct LoginThrottle {
    by_user: Mutex<HashMap<(String, IpAddr), Failures>>,
    by_address: Mutex<HashMap<IpAddr, Failures>>,
}

fn bounded<K: std::hash::Hash + Eq + Clone>(m: &mut HashMap<K, Failures>, now: f64) {
    if m.len() >= MAX_KEYS {
        m.retain(|_, f| !f.stale(now));
    }
    if m.len() >= MAX_KEYS {
        // Still full of live keys: forget the oldest half rather than grow without bound.
        let mut keys: Vec<(K, f64)> = m
            .iter()
            .map(|(k, f)| (k.clone(), f.times.back().copied().unwrap_or(f.locked_until)))
            .collect();
        keys.sort_by(|a, b| a.1.total_cmp(&b.1));
        for (k, _) in keys.into_iter().take(MAX_KEYS / 2) {
            m.remove(&k);
        }
    }
}

/// The user part of a throttle key: a name as it was typed, cut to [`KEY_NAME_CHARS`] (no user
/// has a longer name; an attacker's 64 KiB names must not each be kept whole).
fn key_name(user: &str) -> String {
    user.chars().take(KEY_NAME_CHARS).collect()
}

/// Longer than any user name (`vlink user add` allows 64).
const KEY_NAME_CHARS: usize = 65;

impl LoginThrottle {
    /// `Err(seconds)` while `user` from `address` is locked out.
    pub fn check(&self, user: &str, address: IpAddr, now: f64) -> Result<(), u64> {
        if let Some(s) = self
            .by_address
            .lock()
            .ok()
            .and_then(|m| m.get(&address).and_then(|f| f.retry_after(now)))
        {
            return Err(s);
        }
        if let Some(s) = self.by_user.lock().ok().and_then(|m| {
            m.get(&(key_name(user), address))
                .and_then(|f| f.retry_after(now))
        }) {
            return Err(s);
        }
        Ok(())
    }

    pub fn failed(&self, user: &str, address: IpAddr, now: f64) {
        if let Ok(mut m) = self.by_user.lock() {
            bounded(&mut m, now);
            m.entry((key_name(user), address))
                .or_default()
                .fail(now, USER_ADDRESS_LIMIT);
        }
        if let Ok(mut m) = self.by_address.lock() {
            bounded(&mut m, now);
            m.entry(address).or_default().fail(now, ADDRESS_LIMIT);
        }
    }

    pub fn succeeded(&self, user: &str, address: IpAddr) {
        if let Ok(mut m) = self.by_user.lock() {
            m.remove(&(key_name(user), address));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sessions_expire_idle_and_absolute() {
        let s = Sessions::new(10.0, 100.0);
        s.insert("d", "tech", Role::Technician, 0.0, 0.0);
        assert!(s.find("d", 9.0, true).is_ok());
        assert!(s.find("d", 18.0, true).is_ok(), "activity at 9 s renews it");
        assert_eq!(s.find("d", 29.0, false).err(), Some(NoSession::Expired));
        let s = Sessions::new(10.0, 30.0);
        s.insert("d", "tech", Role::Technician, 0.0, 0.0);
        for t in [5.0, 10.0, 15.0, 20.0, 25.0, 30.0] {
            assert!(s.find("d", t, true).is_ok(), "{t}");
        }
        assert_eq!(s.find("d", 31.0, true).err(), Some(NoSession::Expired));
        assert_eq!(s.prune(31.0), vec!["d".to_string()]);
        assert_eq!(s.find("d", 31.0, true).err(), Some(NoSession::Unknown));
    }

    #[test]
    fn a_flood_locks_the_attacker_out_and_not_the_user() {
        let t = LoginThrottle::default();
        let attacker: IpAddr = [127, 0, 0, 1].into();
        let user: IpAddr = [127, 0, 0, 2].into();
        for k in 0..USER_ADDRESS_LIMIT {
            assert!(t.check("tech", attacker, k as f64).is_ok());
            t.failed("tech", attacker, k as f64);
        }
        let wait = t.check("tech", attacker, 5.0).expect_err("locked");
        assert!((25..=30).contains(&wait), "{wait}");
        assert!(
            t.check("tech", user, 5.0).is_ok(),
            "another address still may"
        );
        assert!(t.check("tech", attacker, 40.0).is_ok(), "the lockout ends");
        for k in 0..USER_ADDRESS_LIMIT {
            t.failed("tech", attacker, 40.0 + k as f64);
        }
        let wait = t.check("tech", attacker, 45.0).expect_err("locked again");
        assert!((55..=60).contains(&wait), "doubles: {wait}");
        // Many users from one address: the address is locked out.
        let t = LoginThrottle::default();
        for k in 0..ADDRESS_LIMIT {
            t.failed(&format!("u{k}"), attacker, 1.0);
        }
        assert!(t.check("somebody", attacker, 2.0).is_err());
        assert!(t.check("somebody", user, 2.0).is_ok());
    }

    #[test]
    fn a_long_name_is_kept_short_and_still_counts() {
        let t = LoginThrottle::default();
        let long = "x".repeat(64 * 1024);
        for k in 0..USER_ADDRESS_LIMIT {
            t.failed(&long, [127, 0, 0, 9].into(), k as f64);
        }
        assert!(t.check(&long, [127, 0, 0, 9].into(), 5.0).is_err());
        let m = t.by_user.lock().expect("lock");
        assert!(
            m.keys().all(|(name, _)| name.len() <= KEY_NAME_CHARS),
            "a whole name kept"
        );
    }

    #[test]
    fn the_throttle_stays_bounded() {
        let t = LoginThrottle::default();
        for k in 0..(MAX_KEYS + 10) {
            t.failed(&format!("u{k}"), [127, 0, 0, 9].into(), 0.0);
        }
        assert!(t.by_user.lock().expect("lock").len() <= MAX_KEYS);
    }
}
