//! The command line as clap sees it: the commands, their flags and their help. Nothing here
//! checks a value beyond its type; the command modules do that (see `parse`).

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "vlink",
    version,
    about = "Keeps an arm with a locked joint working: locked-joint IK, planning and validation."
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Args, Clone)]
pub(crate) struct ArmArgs {
    /// Built-in arm: jaco2 (the paper's Kinova Jaco2 j2n6s300) or ur5e.
    #[arg(long, default_value = "jaco2")]
    pub(crate) arm: String,
    /// A URDF file with a serial chain of six revolute or continuous joints, instead of --arm.
    #[arg(long)]
    pub(crate) urdf: Option<PathBuf>,
}

#[derive(Args, Clone)]
pub(crate) struct PlanArgs {
    /// Hover height above the pick and place points, m.
    #[arg(long, default_value = "0.10", allow_hyphen_values = true)]
    pub(crate) hover: String,
    /// Fraction of the joints' velocity and acceleration limits, (0, 1].
    #[arg(long, default_value = "0.10", allow_hyphen_values = true)]
    pub(crate) speed_scale: String,
    /// How far the approach axis may tilt from vertical while grasping, deg.
    #[arg(long, default_value = "20", allow_hyphen_values = true)]
    pub(crate) axis_tolerance_deg: String,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum RequireArg {
    Position,
    Axis,
    Full,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum BenchKind {
    Ik,
    Plan,
    Vision,
    Recover,
    Serve,
    Flood,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum KindArg {
    Locked,
    EncoderOffset,
}

#[derive(Subcommand)]
pub(crate) enum UserAction {
    /// Add (or update) a user; the password is read from standard input.
    Add {
        /// User name.
        name: String,
        /// viewer, technician or trainer.
        #[arg(long)]
        role: String,
        /// Data directory (default ./data).
        #[arg(long, default_value = "data")]
        data_dir: PathBuf,
    },
}

#[derive(Subcommand)]
pub(crate) enum Command {
    /// Forward kinematics: the tool frame for six actuator angles (deg).
    Fk(FkArgs),
    /// Inverse kinematics, with locked joints.
    Ik(IkArgs),
    /// Plan a pick-and-place (or a point-to-point move) for the healthy, unaware and adapted arm.
    Plan(PlanCmdArgs),
    /// The paper's Table II: pick at A, place at C, with each joint locked at each angle.
    Sweep(SweepArgs),
    /// Print the arm as URDF (assets/<arm>.urdf is this output).
    Urdf {
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Benchmarks: ik (TRAC-IK's protocol) or plan.
    Bench(BenchArgs),
    /// The paper's scenario: joint 3 stuck at 50 deg, pick at A, place at C, and the Table II sweep.
    Demo,
    /// Serve the operator console (http://127.0.0.1:8080 by default).
    Serve(Box<ServeArgs>),
    /// Manage console users.
    User {
        #[command(subcommand)]
        action: UserAction,
    },
    /// Detect AprilTags in images (and their poses, with --camera and --tag-size).
    Detect(DetectArgs),
    /// Hand-eye calibration of a calibration bundle or MCAP recording; writes BUNDLE/handeye.json
    /// (for a recording, RECORDING.handeye.json beside it).
    Calibrate(CalibrateArgs),
    /// Recover a broken joint's angle (or encoder offset) from a recovery bundle or MCAP recording.
    Recover(RecoverArgs),
    /// Convert a bundle to an MCAP recording (OUT ends in .mcap), or an MCAP recording to a bundle.
    Export(ExportArgs),
    /// Simulate the cell: OUT/calibration, OUT/recovery and OUT/truth.json.
    Simulate(SimulateArgs),
}

// The commands' flags. No doc comment on these structs: the command's help is its variant's.

#[derive(Args)]
pub(crate) struct FkArgs {
    /// Actuator angles q1,..,q6 in degrees.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) joints: String,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct IkArgs {
    /// x,y,z in metres, optionally followed by roll,pitch,yaw in degrees (R = Rz(yaw) Ry(pitch) Rx(roll)).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) target: String,
    /// A locked joint: JOINT=DEGREES (repeatable, up to two).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) lock: Vec<String>,
    /// Seed q1,..,q6 in degrees (default: the middle of the limits).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) seed: Option<String>,
    /// What must be met (default: full with an orientation and no lock, axis with a lock, position without an orientation).
    #[arg(long, value_enum)]
    pub(crate) require: Option<RequireArg>,
    /// Tolerance on the approach axis when it is required, deg (default: exact).
    #[arg(long, default_value = "0", allow_hyphen_values = true)]
    pub(crate) axis_tolerance_deg: String,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct PlanCmdArgs {
    /// Pick point x,y,z in metres.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) pick: Option<String>,
    /// Place point x,y,z in metres.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) place: Option<String>,
    /// Point-to-point instead: the target x,y,z in metres.
    #[arg(long, allow_hyphen_values = true, conflicts_with_all = ["pick", "place"])]
    pub(crate) to: Option<String>,
    /// Start q1,..,q6 in degrees (default: the arm's home).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) start: Option<String>,
    /// A locked joint: JOINT=DEGREES (repeatable, up to two).
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) lock: Vec<String>,
    #[command(flatten)]
    pub(crate) plan: PlanArgs,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct SweepArgs {
    /// Joints to lock, one at a time.
    #[arg(long, default_value = "1,2,3,4,5,6")]
    pub(crate) joints: String,
    /// Locked angles, deg.
    #[arg(
        long,
        default_value = "30,50,70,90,110,130,150",
        allow_hyphen_values = true
    )]
    pub(crate) angles: String,
    #[command(flatten)]
    pub(crate) plan: PlanArgs,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct BenchArgs {
    /// Which benchmark.
    #[arg(value_enum)]
    pub(crate) which: BenchKind,
    /// IK targets per case.
    #[arg(long, default_value_t = 10_000)]
    pub(crate) samples: usize,
    /// IK timeout per solve, ms.
    #[arg(long, default_value = "5")]
    pub(crate) timeout_ms: String,
    /// Planning runs to take the median of.
    #[arg(long, default_value_t = 30)]
    pub(crate) runs: usize,
    /// Vision: frames; recover: frames per trial.
    #[arg(long, default_value_t = 30)]
    pub(crate) frames: usize,
    /// Recover: angles per joint.
    #[arg(long, default_value_t = 7)]
    pub(crate) angles: usize,
    /// Recover: a tag cube on the tool instead of one tag.
    #[arg(long)]
    pub(crate) cube: bool,
    /// Recover: configurations of the arm per trial (1: where it stopped only; more: a look
    /// motion's).
    #[arg(long, default_value_t = 3)]
    pub(crate) configs: usize,
    /// Recover: simulated cells (each its own camera, tag mounting and intrinsics).
    #[arg(long, default_value_t = 1)]
    pub(crate) cells: usize,
    /// Serve: seconds of camera streaming to measure; flood: seconds per scenario.
    #[arg(long, default_value_t = 20.0)]
    pub(crate) secs: f64,
    /// Serve: camera viewers.
    #[arg(long, default_value_t = 20)]
    pub(crate) viewers: usize,
    /// Serve: `/ws/state` readers beside the camera viewers (a console opens one of each).
    #[arg(long, default_value_t = 0)]
    pub(crate) state_viewers: usize,
    /// Serve: Foxglove clients beside them, each subscribed to every channel (the server then
    /// runs with --foxglove-addr).
    #[arg(long, default_value_t = 0)]
    pub(crate) foxglove_viewers: usize,
    /// Serve: through the window, the healthy arm's calibration run executes and is recorded.
    #[arg(long)]
    pub(crate) record: bool,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct ServeArgs {
    /// Address to listen on, host:port (env VLINK_ADDR).
    #[arg(long)]
    pub(crate) addr: Option<String>,
    /// Data directory: the SQLite database (env VLINK_DATA_DIR; default ./data).
    #[arg(long)]
    pub(crate) data_dir: Option<PathBuf>,
    /// Robot URDF (env VLINK_URDF; default the built-in Jaco2).
    #[arg(long)]
    pub(crate) urdf: Option<PathBuf>,
    /// The arm's driver (env VLINK_ARM; TOML `[arm] kind`): sim (default) or ros1.
    #[arg(long)]
    pub(crate) arm: Option<String>,
    /// With --arm ros1: the ROS master (TOML `[arm] master_uri`; default ROS_MASTER_URI, else
    /// http://127.0.0.1:11311).
    #[arg(long)]
    pub(crate) ros_master_uri: Option<String>,
    /// Camera source (env VLINK_CAMERA): sim, device:N, video:FILE or folder:DIR.
    #[arg(long)]
    pub(crate) camera: Option<String>,
    /// Simulated time per wall-clock second (env VLINK_TIME_SCALE; default 1).
    #[arg(long)]
    pub(crate) time_scale: Option<String>,
    /// The simulated cell's layout (env VLINK_SIM_LAYOUT): behind (default: the camera behind
    /// the arm, the tag on the back of the hand) or front (the Jaco2 only: the camera on a stand
    /// in front, the tag on the side of the hand; it sees the grip and release).
    #[arg(long)]
    pub(crate) sim_layout: Option<String>,
    /// The built web console (env VLINK_WEB_DIR; default ./web/dist).
    #[arg(long)]
    pub(crate) web_dir: Option<PathBuf>,
    /// A real camera's intrinsics, ROS camera_info YAML (env VLINK_CAMERA_INFO): poses for a
    /// device, video or folder source.
    #[arg(long)]
    pub(crate) camera_info: Option<PathBuf>,
    /// The tag a real camera tracks, tag36h11 id (env VLINK_TAG_ID; default 0).
    #[arg(long)]
    pub(crate) tag_id: Option<String>,
    /// That tag's printed side in metres (env VLINK_TAG_SIZE_M; default 0.03).
    #[arg(long)]
    pub(crate) tag_size_m: Option<String>,
    /// A session ends after this many seconds without a request (env
    /// VLINK_SESSION_IDLE_SECS; default 3600).
    #[arg(long)]
    pub(crate) session_idle_secs: Option<String>,
    /// And this many seconds after its login (env VLINK_SESSION_MAX_SECS; default 43200).
    #[arg(long)]
    pub(crate) session_max_secs: Option<String>,
    /// A request's headers must arrive within this many seconds (env
    /// VLINK_HEADER_TIMEOUT_SECS; default 10).
    #[arg(long)]
    pub(crate) header_timeout_secs: Option<String>,
    /// A connection idle this many seconds is closed (env VLINK_IDLE_TIMEOUT_SECS; default 60).
    #[arg(long)]
    pub(crate) idle_timeout_secs: Option<String>,
    /// Connections one client address may hold open (env VLINK_MAX_CONNECTIONS_PER_CLIENT;
    /// default 64).
    #[arg(long)]
    pub(crate) max_connections_per_client: Option<String>,
    /// Serve the Foxglove WebSocket protocol here too (env VLINK_FOXGLOVE_ADDR; off unless
    /// given), such as 127.0.0.1:8765: Foxglove or Lichtblick open ws://HOST:PORT/?token=TOKEN
    /// (docs/RECORDINGS.md).
    #[arg(long)]
    pub(crate) foxglove_addr: Option<String>,
    /// The recordings kept may take this much, MB (env VLINK_RECORDINGS_MAX_MB; default 2048):
    /// past it, the oldest are removed.
    #[arg(long)]
    pub(crate) recordings_max_mb: Option<String>,
    /// A TOML file with any of: addr, data_dir, urdf, [arm] kind, camera, time_scale, sim_layout,
    /// web_dir,
    /// camera_info, tag_id, tag_size_m, allowed_origins, session_idle_secs,
    /// session_max_secs, header_timeout_secs, idle_timeout_secs, max_connections_per_client,
    /// foxglove_addr, recordings_max_mb.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct DetectArgs {
    /// Image files.
    pub(crate) images: Vec<PathBuf>,
    /// Tag family.
    #[arg(long, default_value = "tag36h11")]
    pub(crate) family: String,
    /// camera_info YAML, for the pose.
    #[arg(long)]
    pub(crate) camera: Option<PathBuf>,
    /// Side of the tag's black square, m, for the pose.
    #[arg(long)]
    pub(crate) tag_size: Option<String>,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
}

#[derive(Args)]
pub(crate) struct CalibrateArgs {
    /// The bundle directory, or an MCAP recording.
    pub(crate) bundle: PathBuf,
    /// One method only: tsai, park, horaud, andreff, daniilidis, shah, li (default: all, the best kept).
    #[arg(long)]
    pub(crate) method: Option<String>,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct RecoverArgs {
    /// The bundle directory, or an MCAP recording (its calibration, when it has one, is used).
    pub(crate) bundle: PathBuf,
    /// handeye.json (default: the bundle's, or ../calibration/handeye.json beside it).
    #[arg(long)]
    pub(crate) handeye: Option<PathBuf>,
    /// The broken joint, or two joints such as 3,5 (default: the best-ranked joint).
    #[arg(long)]
    pub(crate) joint: Option<String>,
    /// What is wrong with it.
    #[arg(long, value_enum, default_value = "locked")]
    pub(crate) kind: KindArg,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct ExportArgs {
    /// A bundle directory, or an MCAP recording.
    pub(crate) input: PathBuf,
    /// For a bundle: the MCAP file to write (it must not exist); for a recording: the bundle
    /// directory to make (it must not hold a bundle).
    pub(crate) output: PathBuf,
    /// A calibration to put in the recording (default: the bundle's handeye.json, if any).
    #[arg(long)]
    pub(crate) handeye: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub(crate) json: bool,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

#[derive(Args)]
pub(crate) struct SimulateArgs {
    /// The broken joint(s), such as 3 or 3,5.
    #[arg(long)]
    pub(crate) joint: String,
    /// The locked angle(s), actuator degrees.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) angle: Option<String>,
    /// Instead of a lock: the joint moves and its encoder reads this many degrees off.
    #[arg(long, allow_hyphen_values = true)]
    pub(crate) offset: Option<String>,
    /// Recovery frames.
    #[arg(long, default_value_t = 30)]
    pub(crate) frames: usize,
    /// Calibration poses (25 pin the camera's rotation to about 0.1-0.2 deg; 15 to 0.1-0.3).
    #[arg(long, default_value_t = 25)]
    pub(crate) poses: usize,
    /// Seed of the simulated world.
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// A tag cube on the tool (tags 0-4) instead of one tag.
    #[arg(long)]
    pub(crate) cube: bool,
    /// Output directory.
    pub(crate) out: PathBuf,
    #[command(flatten)]
    pub(crate) arm: ArmArgs,
}

impl ArmArgs {
    /// The arm these flags name: a built-in one or the URDF file's.
    pub(crate) fn robot(&self) -> Result<vlink_engine::Robot, String> {
        super::parse::robot(&self.arm, self.urdf.as_deref())
    }
}
