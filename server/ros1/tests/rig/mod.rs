//! The integration tests' ROS rig: a real roscore on a free port (its own ROS_HOME in a temp
//! dir), and the Python peer (tests/peer/fake_driver.py). Both are killed, with their children,
//! when their guard drops, panics included.

#![allow(dead_code)]

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

const APT: &str = "apt-get install ros-core python3-rospy python3-actionlib python3-genpy \
                   python3-genmsg python3-sensor-msgs python3-trajectory-msgs \
                   python3-actionlib-msgs";

/// Fails (never skips) when the ROS 1 tools are missing, naming the Debian packages.
pub fn preflight() {
    let on_path = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join("roscore").is_file()))
        .unwrap_or(false);
    if !on_path {
        panic!("ROS 1 tools missing: `roscore` is not on PATH. These tests need a real ROS 1 master and rospy: {APT}");
    }
    let py = Command::new("/usr/bin/python3")
        .args([
            "-c",
            "import rospy, actionlib, genpy, genmsg, sensor_msgs.msg, actionlib_msgs.msg, trajectory_msgs.msg",
        ])
        .output();
    match py {
        Ok(o) if o.status.success() => {}
        Ok(o) => panic!(
            "ROS 1 Python modules missing ({}): {APT}",
            String::from_utf8_lossy(&o.stderr).trim()
        ),
        Err(e) => panic!("/usr/bin/python3 cannot run ({e}): {APT}"),
    }
}

/// A directory under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        static N: AtomicU64 = AtomicU64::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let p = std::env::temp_dir().join(format!(
            "vlink-ros1-{tag}-{}-{nanos}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&p).expect("creating a temp dir");
        Self(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("binding a free port")
        .port()
}

/// Every process whose parent chain leads to `pid` (roslaunch puts rosmaster and rosout in
/// process groups of their own, so killing roscore's group is not enough).
fn descendants(pid: u32) -> Vec<u32> {
    let mut parent: HashMap<u32, u32> = HashMap::new();
    if let Ok(dir) = std::fs::read_dir("/proc") {
        for e in dir.flatten() {
            let Some(p) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
                continue;
            };
            let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
                continue;
            };
            // pid (comm) state ppid ...: comm may hold spaces, so split after the last ')'.
            if let Some(rest) = stat.rsplit_once(')').map(|(_, r)| r) {
                if let Some(pp) = rest.split_whitespace().nth(1).and_then(|s| s.parse().ok()) {
                    parent.insert(p, pp);
                }
            }
        }
    }
    let mut out = Vec::new();
    let mut frontier = vec![pid];
    while let Some(p) = frontier.pop() {
        for (&c, &pp) in &parent {
            if pp == p && !out.contains(&c) {
                out.push(c);
                frontier.push(c);
            }
        }
    }
    out
}

/// SIGKILLs `child` and all its descendants, and reaps it.
fn kill_tree(child: &mut Child) {
    let mut pids = descendants(child.id());
    pids.push(child.id());
    let _ = Command::new("kill")
        .arg("-KILL")
        .args(pids.iter().map(|p| p.to_string()))
        .stderr(Stdio::null())
        .status();
    let _ = child.wait();
}

fn wait_port(port: u16, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    while Instant::now() < until {
        if TcpStream::connect_timeout(&([127, 0, 0, 1], port).into(), Duration::from_millis(100))
            .is_ok()
        {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// A roscore of the test's own.
pub struct Roscore {
    child: Option<Child>,
    pub port: u16,
    pub home: TempDir,
}

impl Roscore {
    pub fn start() -> Self {
        preflight();
        let mut r = Self {
            child: None,
            port: free_port(),
            home: TempDir::new("roscore"),
        };
        r.launch();
        r
    }

    fn launch(&mut self) {
        let log = std::fs::File::create(self.home.0.join("roscore.log")).expect("roscore log");
        let child = Command::new("roscore")
            .args(["-p", &self.port.to_string()])
            .env("ROS_HOME", &self.home.0)
            .env("ROS_LOG_DIR", self.home.0.join("log"))
            .env("ROS_MASTER_URI", self.uri())
            .stdin(Stdio::null())
            .stdout(log.try_clone().expect("roscore log"))
            .stderr(log)
            .spawn()
            .expect("starting roscore");
        self.child = Some(child);
        if !wait_port(self.port, Duration::from_secs(15)) {
            let log = std::fs::read_to_string(self.home.0.join("roscore.log")).unwrap_or_default();
            panic!(
                "roscore -p {} did not listen within 15 s:\n{log}",
                self.port
            );
        }
    }

    pub fn uri(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    /// Kills roscore, rosmaster and rosout at once (a crash, not a shutdown).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            kill_tree(&mut c);
        }
    }

    /// A new roscore on the same port.
    pub fn restart(&mut self) {
        self.kill();
        self.launch();
    }
}

impl Drop for Roscore {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The Python peer.
pub struct Peer {
    child: Option<Child>,
    pub events: PathBuf,
    stderr: PathBuf,
    _dir: TempDir,
}

impl Peer {
    pub fn start(master: &Roscore, extra: &[&str]) -> Self {
        let dir = TempDir::new("peer");
        let events = dir.0.join("events.jsonl");
        let stderr = dir.0.join("peer.err");
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peer/fake_driver.py");
        let mut child = Command::new("/usr/bin/python3")
            .arg(&script)
            .arg("--events")
            .arg(&events)
            .args(extra)
            .env("ROS_MASTER_URI", master.uri())
            .env("ROS_IP", "127.0.0.1")
            .env("ROS_HOME", &dir.0)
            .env("PYTHONDONTWRITEBYTECODE", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&stderr).expect("peer stderr"))
            .spawn()
            .expect("starting the Python peer");
        let stdout = child.stdout.take().expect("peer stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.trim() == "READY" {
                    let _ = tx.send(());
                }
            }
        });
        let mut peer = Self {
            child: Some(child),
            events,
            stderr,
            _dir: dir,
        };
        if rx.recv_timeout(Duration::from_secs(60)).is_err() {
            let err = std::fs::read_to_string(&peer.stderr).unwrap_or_default();
            peer.kill();
            panic!("the Python peer did not get READY within 60 s:\n{err}");
        }
        peer
    }

    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            kill_tree(&mut c);
        }
    }

    /// Every event logged so far.
    pub fn events(&self) -> Vec<serde_json::Value> {
        std::fs::read_to_string(&self.events)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// Waits (at most `timeout`) for an event named `name` matching `pred`.
    pub async fn wait_event(
        &self,
        name: &str,
        timeout: Duration,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let until = Instant::now() + timeout;
        loop {
            if let Some(e) = self
                .events()
                .into_iter()
                .find(|e| e["event"] == name && pred(e))
            {
                return e;
            }
            if Instant::now() > until {
                panic!(
                    "no {name:?} event from the peer within {timeout:?}; events: {:#?}\nstderr: {}",
                    self.events(),
                    std::fs::read_to_string(&self.stderr).unwrap_or_default()
                );
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        self.kill();
    }
}
