//! `vlink serve`'s settings: flags over environment over a TOML file over defaults.

use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Where to listen.
    pub addr: SocketAddr,
    /// The SQLite database and everything else kept.
    pub data_dir: PathBuf,
    /// A URDF for the arm (default: the built-in Jaco2).
    pub urdf: Option<PathBuf>,
    /// The arm's driver (`--arm`, `VLINK_ARM`, `[arm] kind`): "sim" (default) or "ros1".
    pub arm: super::cell::ArmKind,
    /// How to reach a ROS 1 arm (`[arm]`; the master also from `--ros-master-uri` or
    /// `ROS_MASTER_URI`).
    pub ros1: super::cell::Ros1Settings,
    /// "sim" (default), "device:N" (V4L2 /dev/videoN), "video:FILE" or "folder:DIR" (replayed
    /// in a loop).
    pub camera: String,
    /// Simulated time runs this many times faster than the wall clock (tests, demos).
    pub time_scale: f64,
    /// The simulated cell's layout (`--sim-layout`, `VLINK_SIM_LAYOUT`, `sim_layout`):
    /// "behind" (default) or "front" (the camera sees the grip and release).
    pub sim_layout: vlink_vision::sim::Layout,
    /// Extra Origins allowed to open WebSockets (the server's own is always allowed).
    pub allowed_origins: Vec<String>,
    /// The built web console (`web/dist`), served at `/`.
    pub web_dir: PathBuf,
    /// A real camera's intrinsics (ROS camera_info YAML): with them a real source's tag gets a
    /// pose. The simulated camera has its own.
    pub camera_info: Option<vlink_engine::camera::Intrinsics>,
    /// The tag's nominal mounting on the tool (the calibration run chooses its poses with it;
    /// the calibration measures the real one).
    pub tool_from_tag_nominal: nalgebra::Isometry3<f64>,
    /// The tag a real camera looks for, and its printed side (m).
    pub tag_id: u32,
    pub tag_size_m: f64,
    /// A session ends after this long without a REST request (default 3600 s).
    pub session_idle_secs: f64,
    /// And this long after its login, whatever happens (default 43200 s: a 12-hour shift).
    pub session_max_secs: f64,
    /// A request's headers must arrive within this (default 10 s).
    pub header_timeout_secs: f64,
    /// A connection that moves no byte for this long is closed (default 60 s).
    pub idle_timeout_secs: f64,
    /// Connections one client address may hold open (default 64).
    pub max_connections_per_client: usize,
    /// Where the Foxglove WebSocket endpoint listens (`--foxglove-addr`, `VLINK_FOXGLOVE_ADDR`,
    /// `foxglove_addr`): off unless given. Authenticated like the console's sockets.
    pub foxglove_addr: Option<SocketAddr>,
    /// The recordings kept in the data directory may take this much (MB, default 2048): past
    /// it, the oldest go (`--recordings-max-mb`, `VLINK_RECORDINGS_MAX_MB`,
    /// `recordings_max_mb`).
    pub recordings_max_mb: f64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    addr: Option<String>,
    data_dir: Option<PathBuf>,
    urdf: Option<PathBuf>,
    arm: Option<ArmSection>,
    camera: Option<String>,
    time_scale: Option<f64>,
    sim_layout: Option<String>,
    allowed_origins: Option<Vec<String>>,
    web_dir: Option<PathBuf>,
    camera_info: Option<PathBuf>,
    tag_id: Option<u32>,
    tag_size_m: Option<f64>,
    session_idle_secs: Option<f64>,
    session_max_secs: Option<f64>,
    header_timeout_secs: Option<f64>,
    idle_timeout_secs: Option<f64>,
    max_connections_per_client: Option<f64>,
    foxglove_addr: Option<String>,
    recordings_max_mb: Option<f64>,
}

/// The TOML file's `[arm]` table: the kind, and for `ros1` how to reach it.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArmSection {
    kind: Option<String>,
    master_uri: Option<String>,
    robot: Option<String>,
    joint_state_topic: Option<String>,
    trajectory_action: Option<String>,
    joint_names: Option<Vec<String>>,
    stop_service: Option<String>,
    start_service: Option<String>,
    max_deviation_deg: Option<f64>,
}

/// What the command line gave.
#[derive(Debug, Default, Clone)]
pub struct ServeFlags {
    pub addr: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub urdf: Option<PathBuf>,
    pub arm: Option<String>,
    pub ros_master_uri: Option<String>,
    pub camera: Option<String>,
    pub time_scale: Option<f64>,
    pub sim_layout: Option<String>,
    pub web_dir: Option<PathBuf>,
    pub camera_info: Option<PathBuf>,
    pub tag_id: Option<u32>,
    pub tag_size_m: Option<f64>,
    pub session_idle_secs: Option<f64>,
    pub session_max_secs: Option<f64>,
    pub header_timeout_secs: Option<f64>,
    pub idle_timeout_secs: Option<f64>,
    pub max_connections_per_client: Option<f64>,
    pub foxglove_addr: Option<String>,
    pub recordings_max_mb: Option<f64>,
    pub config: Option<PathBuf>,
}

/// A number from the flag, else the environment, else the file, else `default`; within
/// `[lo, hi]`.
fn bounded(
    name: &str,
    env_key: &str,
    (flag, file): (Option<f64>, Option<f64>),
    default: f64,
    (lo, hi): (f64, f64),
) -> Result<f64, String> {
    let env = std::env::var(env_key).ok().filter(|v| !v.is_empty());
    let from_env = match env {
        Some(v) => Some(
            v.parse::<f64>()
                .map_err(|_| format!("{env_key}='{v}' is not a number"))?,
        ),
        None => None,
    };
    match flag.or(from_env).or(file) {
        Some(v) if v.is_finite() && (lo..=hi).contains(&v) => Ok(v),
        Some(v) => Err(format!("{name} {v} must be in [{lo}, {hi}]")),
        None => Ok(default),
    }
}

impl ServeConfig {
    pub fn resolve(flags: &ServeFlags) -> Result<Self, String> {
        let file: FileConfig = match &flags.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .map_err(|e| format!("--config {}: {e}", p.display()))?;
                toml::from_str(&text)
                    .map_err(|e| format!("--config {}: {}", p.display(), e.message()))?
            }
            None => FileConfig::default(),
        };
        let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        let addr = flags
            .addr
            .clone()
            .or_else(|| env("VLINK_ADDR"))
            .or(file.addr)
            .unwrap_or_else(|| "127.0.0.1:8080".into());
        let addr: SocketAddr = addr
            .parse()
            .map_err(|_| format!("address '{addr}' is not host:port such as 127.0.0.1:8080"))?;
        let data_dir = flags
            .data_dir
            .clone()
            .or_else(|| env("VLINK_DATA_DIR").map(PathBuf::from))
            .or(file.data_dir)
            .unwrap_or_else(|| PathBuf::from("data"));
        let urdf = flags
            .urdf
            .clone()
            .or_else(|| env("VLINK_URDF").map(PathBuf::from))
            .or(file.urdf);
        let section = file.arm.unwrap_or_default();
        let mut ros1 = super::cell::Ros1Settings::default();
        if let Some(m) = flags.ros_master_uri.clone().or(section.master_uri.clone()) {
            ros1.master_uri = m;
        }
        if !(ros1.master_uri.starts_with("http://") && ros1.master_uri.len() > 7) {
            return Err(format!(
                "the ROS master '{}' is not a URI such as http://127.0.0.1:11311",
                ros1.master_uri
            ));
        }
        if let Some(r) = section.robot.clone() {
            ros1.robot = r;
        }
        ros1.joint_state_topic = section.joint_state_topic.clone();
        ros1.trajectory_action = section.trajectory_action.clone();
        ros1.joint_names = section.joint_names.clone();
        ros1.stop_service = section.stop_service.clone();
        ros1.start_service = section.start_service.clone();
        if let Some(d) = section.max_deviation_deg {
            ros1.max_deviation_deg = d;
        }
        ros1.link_config()?;
        let arm = flags
            .arm
            .clone()
            .or_else(|| env("VLINK_ARM"))
            .or(section.kind.clone())
            .map(|a| super::cell::ArmKind::parse(&a).map_err(|e| format!("--arm: {e}")))
            .transpose()?
            .unwrap_or_default();
        let camera = flags
            .camera
            .clone()
            .or_else(|| env("VLINK_CAMERA"))
            .or(file.camera)
            .unwrap_or_else(|| "sim".into());
        check_camera(&camera)?;
        let time_scale = match flags
            .time_scale
            .or(env("VLINK_TIME_SCALE").and_then(|v| v.parse().ok()))
            .or(file.time_scale)
        {
            Some(t) if t.is_finite() && (0.1..=100.0).contains(&t) => t,
            Some(t) => return Err(format!("time scale {t} must be in [0.1, 100]")),
            None => 1.0,
        };
        let sim_layout = match flags
            .sim_layout
            .clone()
            .or_else(|| env("VLINK_SIM_LAYOUT"))
            .or(file.sim_layout)
        {
            Some(_) if camera != "sim" => {
                return Err(format!(
                    "--sim-layout is the simulated camera's: the camera is '{camera}'"
                ))
            }
            Some(name) => {
                vlink_vision::sim::Layout::parse(&name).map_err(|e| format!("--sim-layout: {e}"))?
            }
            None => vlink_vision::sim::Layout::default(),
        };
        let web_dir = flags
            .web_dir
            .clone()
            .or_else(|| env("VLINK_WEB_DIR").map(PathBuf::from))
            .or(file.web_dir)
            .unwrap_or_else(default_web_dir);
        let camera_info = match flags
            .camera_info
            .clone()
            .or_else(|| env("VLINK_CAMERA_INFO").map(PathBuf::from))
            .or(file.camera_info)
        {
            Some(_) if camera == "sim" => {
                return Err(
                    "--camera-info is for a real camera source: the simulated camera has its own intrinsics"
                        .into(),
                )
            }
            Some(p) => Some(
                vlink_vision::camera_info::read(&p)
                    .map_err(|e| format!("--camera-info {}: {e}", p.display()))?,
            ),
            None => None,
        };
        let tag_id = match flags
            .tag_id
            .or(env("VLINK_TAG_ID").and_then(|v| v.parse().ok()))
            .or(file.tag_id)
        {
            Some(id) if id < 587 => id,
            Some(id) => return Err(format!("tag id {id}: tag36h11 has ids 0 to 586")),
            None => 0,
        };
        let tag_size_m = match flags
            .tag_size_m
            .or(env("VLINK_TAG_SIZE_M").and_then(|v| v.parse().ok()))
            .or(file.tag_size_m)
        {
            Some(t) if t.is_finite() && (0.005..=1.0).contains(&t) => t,
            Some(t) => return Err(format!("tag size {t} m must be in [0.005, 1]")),
            None => 0.03,
        };
        let session_idle_secs = bounded(
            "--session-idle-secs",
            "VLINK_SESSION_IDLE_SECS",
            (flags.session_idle_secs, file.session_idle_secs),
            3600.0,
            (1.0, 7.0 * 86400.0),
        )?;
        let session_max_secs = bounded(
            "--session-max-secs",
            "VLINK_SESSION_MAX_SECS",
            (flags.session_max_secs, file.session_max_secs),
            43200.0,
            (1.0, 30.0 * 86400.0),
        )?;
        let header_timeout_secs = bounded(
            "--header-timeout-secs",
            "VLINK_HEADER_TIMEOUT_SECS",
            (flags.header_timeout_secs, file.header_timeout_secs),
            10.0,
            (0.5, 300.0),
        )?;
        let idle_timeout_secs = bounded(
            "--idle-timeout-secs",
            "VLINK_IDLE_TIMEOUT_SECS",
            (flags.idle_timeout_secs, file.idle_timeout_secs),
            60.0,
            (1.0, 3600.0),
        )?;
        let max_connections_per_client = bounded(
            "--max-connections-per-client",
            "VLINK_MAX_CONNECTIONS_PER_CLIENT",
            (
                flags.max_connections_per_client,
                file.max_connections_per_client,
            ),
            64.0,
            (1.0, 1024.0),
        )?
        .round() as usize;
        let foxglove_addr = match flags
            .foxglove_addr
            .clone()
            .or_else(|| env("VLINK_FOXGLOVE_ADDR"))
            .or(file.foxglove_addr)
        {
            Some(a) => {
                let parsed: SocketAddr = a.parse().map_err(|_| {
                    format!("--foxglove-addr '{a}' is not host:port such as 127.0.0.1:8765")
                })?;
                if parsed == addr && addr.port() != 0 {
                    return Err(format!(
                        "--foxglove-addr {a} is the console's own address: give the Foxglove endpoint a port of its own"
                    ));
                }
                Some(parsed)
            }
            None => None,
        };
        let recordings_max_mb = bounded(
            "--recordings-max-mb",
            "VLINK_RECORDINGS_MAX_MB",
            (flags.recordings_max_mb, file.recordings_max_mb),
            2048.0,
            (10.0, 10_000_000.0),
        )?;
        Ok(Self {
            foxglove_addr,
            recordings_max_mb,
            session_idle_secs,
            session_max_secs,
            header_timeout_secs,
            idle_timeout_secs,
            max_connections_per_client,
            camera_info,
            // The simulated camera's cell has its layout's mount; a real tag is mounted as
            // docs/CELL.md says (the calibration measures how it really is).
            tool_from_tag_nominal: sim_layout.tool_from_tag(),
            tag_id,
            tag_size_m,
            web_dir,
            addr,
            data_dir,
            urdf,
            arm,
            ros1,
            camera,
            time_scale,
            sim_layout,
            allowed_origins: file.allowed_origins.unwrap_or_default(),
        })
    }
}

/// `web/dist` under the working directory when it is there (the README's commands run from the
/// repository), else the one beside the sources this binary was built from.
fn default_web_dir() -> PathBuf {
    let here = PathBuf::from("web/dist");
    if here.is_dir() {
        return here;
    }
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../web/dist"))
}

/// Checks a camera source: sim, device:N, video:FILE or folder:DIR.
pub fn check_camera(camera: &str) -> Result<(), String> {
    let bad = || {
        format!("camera '{camera}': give sim, device:N, video:FILE, folder:DIR or ros:NAMESPACE")
    };
    match camera.split_once(':') {
        None if camera == "sim" => Ok(()),
        Some(("ros", ns)) if ns.starts_with('/') && ns.len() > 1 => Ok(()),
        Some(("ros", ns)) => Err(format!(
            "camera '{camera}': a ROS camera's namespace starts with / (ros:/camera reads /camera/image_raw and /camera/camera_info), not '{ns}'"
        )),
        Some(("device", n)) => n.parse::<u16>().map(|_| ()).map_err(|_| bad()),
        Some(("video", f)) if std::path::Path::new(f).is_file() => Ok(()),
        Some(("video", f)) => Err(format!("camera '{camera}': no file {f}")),
        Some(("folder", d)) if std::path::Path::new(d).is_dir() => Ok(()),
        Some(("folder", d)) => Err(format!("camera '{camera}': no directory {d}")),
        _ => Err(bad()),
    }
}
