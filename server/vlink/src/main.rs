//! `vlink`: the operator console's command line. Until the server lands, the engine's tools:
//! fk, ik, plan, sweep, urdf, bench and a demo of the paper's scenario.

#![cfg_attr(test, allow(clippy::unwrap_used))]

mod args;
mod bench;
mod bench_serve;
mod server;
mod vision_cmd;
mod wire;

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use vlink_engine::ik::{self, Goal, IkOptions, Require};
use vlink_engine::plan::{self, PlanOptions, Task};
use vlink_engine::{pose, scenario, urdf, Robot};

#[derive(Parser)]
#[command(
    name = "vlink",
    version,
    about = "Keeps an arm with a locked joint working: locked-joint IK, planning and validation."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct ArmArgs {
    /// Built-in arm: jaco2 (the paper's Kinova Jaco2 j2n6s300) or ur5e.
    #[arg(long, default_value = "jaco2")]
    arm: String,
    /// A URDF file with a serial chain of six revolute or continuous joints, instead of --arm.
    #[arg(long)]
    urdf: Option<PathBuf>,
}

#[derive(Args, Clone)]
struct PlanArgs {
    /// Hover height above the pick and place points, m.
    #[arg(long, default_value = "0.10", allow_hyphen_values = true)]
    hover: String,
    /// Fraction of the joints' velocity and acceleration limits, (0, 1].
    #[arg(long, default_value = "0.10", allow_hyphen_values = true)]
    speed_scale: String,
    /// How far the approach axis may tilt from vertical while grasping, deg.
    #[arg(long, default_value = "20", allow_hyphen_values = true)]
    axis_tolerance_deg: String,
}

#[derive(Clone, Copy, ValueEnum)]
enum RequireArg {
    Position,
    Axis,
    Full,
}

#[derive(Clone, Copy, ValueEnum)]
enum BenchKind {
    Ik,
    Plan,
    Vision,
    Recover,
    Serve,
    Flood,
}

#[derive(Clone, Copy, ValueEnum)]
enum KindArg {
    Locked,
    EncoderOffset,
}

#[derive(Subcommand)]
enum UserAction {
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
enum Command {
    /// Forward kinematics: the tool frame for six actuator angles (deg).
    Fk {
        /// Actuator angles q1,..,q6 in degrees.
        #[arg(long, allow_hyphen_values = true)]
        joints: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Inverse kinematics, with locked joints.
    Ik {
        /// x,y,z in metres, optionally followed by roll,pitch,yaw in degrees (R = Rz(yaw) Ry(pitch) Rx(roll)).
        #[arg(long, allow_hyphen_values = true)]
        target: String,
        /// A locked joint: JOINT=DEGREES (repeatable, up to two).
        #[arg(long, allow_hyphen_values = true)]
        lock: Vec<String>,
        /// Seed q1,..,q6 in degrees (default: the middle of the limits).
        #[arg(long, allow_hyphen_values = true)]
        seed: Option<String>,
        /// What must be met (default: full with an orientation and no lock, axis with a lock, position without an orientation).
        #[arg(long, value_enum)]
        require: Option<RequireArg>,
        /// Tolerance on the approach axis when it is required, deg (default: exact).
        #[arg(long, default_value = "0", allow_hyphen_values = true)]
        axis_tolerance_deg: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Plan a pick-and-place (or a point-to-point move) for the healthy, unaware and adapted arm.
    Plan {
        /// Pick point x,y,z in metres.
        #[arg(long, allow_hyphen_values = true)]
        pick: Option<String>,
        /// Place point x,y,z in metres.
        #[arg(long, allow_hyphen_values = true)]
        place: Option<String>,
        /// Point-to-point instead: the target x,y,z in metres.
        #[arg(long, allow_hyphen_values = true, conflicts_with_all = ["pick", "place"])]
        to: Option<String>,
        /// Start q1,..,q6 in degrees (default: the arm's home).
        #[arg(long, allow_hyphen_values = true)]
        start: Option<String>,
        /// A locked joint: JOINT=DEGREES (repeatable, up to two).
        #[arg(long, allow_hyphen_values = true)]
        lock: Vec<String>,
        #[command(flatten)]
        plan: PlanArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// The paper's Table II: pick at A, place at C, with each joint locked at each angle.
    Sweep {
        /// Joints to lock, one at a time.
        #[arg(long, default_value = "1,2,3,4,5,6")]
        joints: String,
        /// Locked angles, deg.
        #[arg(
            long,
            default_value = "30,50,70,90,110,130,150",
            allow_hyphen_values = true
        )]
        angles: String,
        #[command(flatten)]
        plan: PlanArgs,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Print the arm as URDF (assets/<arm>.urdf is this output).
    Urdf {
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Benchmarks: ik (TRAC-IK's protocol) or plan.
    Bench {
        /// Which benchmark.
        #[arg(value_enum)]
        which: BenchKind,
        /// IK targets per case.
        #[arg(long, default_value_t = 10_000)]
        samples: usize,
        /// IK timeout per solve, ms.
        #[arg(long, default_value = "5")]
        timeout_ms: String,
        /// Planning runs to take the median of.
        #[arg(long, default_value_t = 30)]
        runs: usize,
        /// Vision: frames; recover: frames per trial.
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Recover: angles per joint.
        #[arg(long, default_value_t = 7)]
        angles: usize,
        /// Recover: a tag cube on the tool instead of one tag.
        #[arg(long)]
        cube: bool,
        /// Serve: seconds of camera streaming to measure; flood: seconds per scenario.
        #[arg(long, default_value_t = 20.0)]
        secs: f64,
        /// Serve: camera viewers.
        #[arg(long, default_value_t = 20)]
        viewers: usize,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// The paper's scenario: joint 3 stuck at 50 deg, pick at A, place at C, and the Table II sweep.
    Demo,
    /// Serve the operator console (http://127.0.0.1:8080 by default).
    Serve {
        /// Address to listen on, host:port (env VLINK_ADDR).
        #[arg(long)]
        addr: Option<String>,
        /// Data directory: the SQLite database (env VLINK_DATA_DIR; default ./data).
        #[arg(long)]
        data_dir: Option<PathBuf>,
        /// Robot URDF (env VLINK_URDF; default the built-in Jaco2).
        #[arg(long)]
        urdf: Option<PathBuf>,
        /// Camera source (env VLINK_CAMERA): sim, device:N, video:FILE or folder:DIR.
        #[arg(long)]
        camera: Option<String>,
        /// Simulated time per wall-clock second (env VLINK_TIME_SCALE; default 1).
        #[arg(long)]
        time_scale: Option<String>,
        /// The built web console (env VLINK_WEB_DIR; default ./web/dist).
        #[arg(long)]
        web_dir: Option<PathBuf>,
        /// A real camera's intrinsics, ROS camera_info YAML (env VLINK_CAMERA_INFO): poses for a
        /// device, video or folder source.
        #[arg(long)]
        camera_info: Option<PathBuf>,
        /// The tag a real camera tracks, tag36h11 id (env VLINK_TAG_ID; default 0).
        #[arg(long)]
        tag_id: Option<String>,
        /// That tag's printed side in metres (env VLINK_TAG_SIZE_M; default 0.03).
        #[arg(long)]
        tag_size_m: Option<String>,
        /// A session ends after this many seconds without a request (env
        /// VLINK_SESSION_IDLE_SECS; default 3600).
        #[arg(long)]
        session_idle_secs: Option<String>,
        /// And this many seconds after its login (env VLINK_SESSION_MAX_SECS; default 43200).
        #[arg(long)]
        session_max_secs: Option<String>,
        /// A request's headers must arrive within this many seconds (env
        /// VLINK_HEADER_TIMEOUT_SECS; default 10).
        #[arg(long)]
        header_timeout_secs: Option<String>,
        /// A connection idle this many seconds is closed (env VLINK_IDLE_TIMEOUT_SECS; default 60).
        #[arg(long)]
        idle_timeout_secs: Option<String>,
        /// Connections one client address may hold open (env VLINK_MAX_CONNECTIONS_PER_CLIENT;
        /// default 64).
        #[arg(long)]
        max_connections_per_client: Option<String>,
        /// A TOML file with any of: addr, data_dir, urdf, camera, time_scale, web_dir,
        /// camera_info, tag_id, tag_size_m, allowed_origins, session_idle_secs,
        /// session_max_secs, header_timeout_secs, idle_timeout_secs, max_connections_per_client.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Manage console users.
    User {
        #[command(subcommand)]
        action: UserAction,
    },
    /// Detect AprilTags in images (and their poses, with --camera and --tag-size).
    Detect {
        /// Image files.
        images: Vec<PathBuf>,
        /// Tag family.
        #[arg(long, default_value = "tag36h11")]
        family: String,
        /// camera_info YAML, for the pose.
        #[arg(long)]
        camera: Option<PathBuf>,
        /// Side of the tag's black square, m, for the pose.
        #[arg(long)]
        tag_size: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Hand-eye calibration of a calibration bundle; writes BUNDLE/handeye.json.
    Calibrate {
        /// The bundle directory.
        bundle: PathBuf,
        /// One method only: tsai, park, horaud, andreff, daniilidis, shah, li (default: all, the best kept).
        #[arg(long)]
        method: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Recover a broken joint's angle (or encoder offset) from a recovery bundle.
    Recover {
        /// The bundle directory.
        bundle: PathBuf,
        /// handeye.json (default: the bundle's, or ../calibration/handeye.json beside it).
        #[arg(long)]
        handeye: Option<PathBuf>,
        /// The broken joint, or two joints such as 3,5 (default: the best-ranked joint).
        #[arg(long)]
        joint: Option<String>,
        /// What is wrong with it.
        #[arg(long, value_enum, default_value = "locked")]
        kind: KindArg,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        arm: ArmArgs,
    },
    /// Simulate the cell: OUT/calibration, OUT/recovery and OUT/truth.json.
    Simulate {
        /// The broken joint(s), such as 3 or 3,5.
        #[arg(long)]
        joint: String,
        /// The locked angle(s), actuator degrees.
        #[arg(long, allow_hyphen_values = true)]
        angle: Option<String>,
        /// Instead of a lock: the joint moves and its encoder reads this many degrees off.
        #[arg(long, allow_hyphen_values = true)]
        offset: Option<String>,
        /// Recovery frames.
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Calibration poses (25 pin the camera's rotation to about 0.1-0.2 deg; 15 to 0.1-0.3).
        #[arg(long, default_value_t = 25)]
        poses: usize,
        /// Seed of the simulated world.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// A tag cube on the tool (tags 0-4) instead of one tag.
        #[arg(long)]
        cube: bool,
        /// Output directory.
        out: PathBuf,
        #[command(flatten)]
        arm: ArmArgs,
    },
}

/// A failed command: what to print and how to exit.
pub(crate) struct Failure(pub(crate) String);

impl From<String> for Failure {
    fn from(s: String) -> Self {
        Failure(s)
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                let _ = e.print();
                return if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
                    ExitCode::from(2)
                } else {
                    ExitCode::SUCCESS
                };
            }
            let text = e.to_string();
            let first = text
                .lines()
                .next()
                .unwrap_or("invalid arguments")
                .trim_start_matches("error: ");
            eprintln!("vlink: {first} (see vlink --help)");
            return ExitCode::from(2);
        }
    };
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(msg)) => {
            eprintln!("vlink: {msg}");
            ExitCode::from(2)
        }
    }
}

pub(crate) fn print_json<T: serde::Serialize>(v: &T) -> Result<(), Failure> {
    let s =
        serde_json::to_string_pretty(v).map_err(|e| format!("cannot encode the result: {e}"))?;
    println!("{s}");
    Ok(())
}

fn number(flag: &str, text: &str) -> Result<f64, String> {
    Ok(args::numbers(flag, text, &[1])?[0])
}

fn plan_options(p: &PlanArgs) -> Result<PlanOptions, String> {
    let opts = PlanOptions {
        hover_m: number("--hover", &p.hover)?,
        speed_scale: number("--speed-scale", &p.speed_scale)?,
        axis_tolerance_rad: number("--axis-tolerance-deg", &p.axis_tolerance_deg)?.to_radians(),
        ..PlanOptions::default()
    };
    if !(opts.hover_m > 0.0 && opts.hover_m <= 0.5) {
        return Err(format!(
            "--hover: must be in (0, 0.5] m, got {}",
            opts.hover_m
        ));
    }
    if !(vlink_engine::plan::MIN_SPEED_SCALE..=1.0).contains(&opts.speed_scale) {
        return Err(format!(
            "--speed-scale: must be in [{}, 1], got {}",
            vlink_engine::plan::MIN_SPEED_SCALE,
            opts.speed_scale
        ));
    }
    let tol = opts.axis_tolerance_rad.to_degrees();
    if !(tol > 0.0 && tol <= 90.0) {
        return Err(format!(
            "--axis-tolerance-deg: must be in (0, 90], got {tol}"
        ));
    }
    Ok(opts)
}

fn check_locks(locks: &vlink_engine::Locks) -> Result<(), String> {
    if locks.count() > 2 {
        return Err(format!(
            "--lock: at most two joints may be locked, got {}",
            locks.count()
        ));
    }
    Ok(())
}

fn run(command: Command) -> Result<(), Failure> {
    match command {
        Command::Fk { joints, json, arm } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let q = args::joints_deg("--joints", &joints, &robot)?;
            let out = wire::Fk::new(&robot, &q);
            if json {
                return print_json(&out);
            }
            let p = out.position_m;
            println!("position_m: {:.6} {:.6} {:.6}", p[0], p[1], p[2]);
            for row in out.rotation {
                println!("rotation:   {:9.6} {:9.6} {:9.6}", row[0], row[1], row[2]);
            }
            let r = out.rpy_deg;
            println!("rpy_deg:    {:.3} {:.3} {:.3}", r[0], r[1], r[2]);
            Ok(())
        }
        Command::Ik {
            target,
            lock,
            seed,
            require,
            axis_tolerance_deg,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let v = args::numbers("--target", &target, &[3, 6])?;
            let locks = args::locks(&lock, &robot)?;
            check_locks(&locks)?;
            let seed = match seed {
                Some(s) => args::joints_deg("--seed", &s, &robot)?,
                None => robot.mid_limits(),
            };
            let rotation = (v.len() == 6)
                .then(|| pose::from_rpy(v[3].to_radians(), v[4].to_radians(), v[5].to_radians()));
            let require = match (require, rotation.is_some(), locks.count() > 0) {
                (Some(RequireArg::Position), _, _) => Require::Position,
                (Some(RequireArg::Axis), true, _) => Require::Axis,
                (Some(RequireArg::Full), true, _) => Require::Full,
                (Some(_), false, _) => {
                    return Err("--require axis and full need roll,pitch,yaw in --target"
                        .to_string()
                        .into())
                }
                (None, false, _) => Require::Position,
                (None, true, false) => Require::Full,
                (None, true, true) => Require::Axis,
            };
            let axis_tolerance = number("--axis-tolerance-deg", &axis_tolerance_deg)?;
            if !(0.0..=90.0).contains(&axis_tolerance) {
                return Err(format!(
                    "--axis-tolerance-deg: must be in [0, 90], got {axis_tolerance}"
                )
                .into());
            }
            let goal = Goal {
                position: nalgebra::Vector3::new(v[0], v[1], v[2]),
                rotation,
                require,
                axis_tolerance_rad: axis_tolerance.to_radians(),
            };
            let required = match require {
                Require::Position => "position",
                Require::Axis => "axis",
                Require::Full => "full",
            };
            let answer = ik::solve(&robot, &goal, &locks, &seed, &IkOptions::default())
                .map_err(|e| e.to_string())?;
            let out = match &answer {
                Ok(s) => wire::Ik::new(s, required, None),
                Err(u) => wire::Ik::new(&u.best, required, Some(u.reason.clone())),
            };
            if json {
                return print_json(&out);
            }
            let q: Vec<String> = out.q_deg.iter().map(|a| format!("{a:.3}")).collect();
            println!("status: {}", out.status);
            println!("q_deg: {}", q.join(","));
            println!("position_error_mm: {:.4}", out.position_error_mm);
            if let (Some(a), Some(o)) = (out.axis_error_deg, out.orientation_error_deg) {
                println!("axis_error_deg: {a:.4}\norientation_error_deg: {o:.4}");
            }
            if let Some(r) = &out.reason {
                println!("reason: {r}");
            }
            Ok(())
        }
        Command::Plan {
            pick,
            place,
            to,
            start,
            lock,
            plan: p,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let task = match (pick, place, to) {
                (Some(a), Some(b), None) => Task::PickAndPlace {
                    pick_m: args::point_m("--pick", &a)?,
                    place_m: args::point_m("--place", &b)?,
                },
                (None, None, Some(t)) => Task::PointToPoint {
                    target_m: args::point_m("--to", &t)?,
                },
                _ => return Err("give --pick and --place, or --to".to_string().into()),
            };
            let start = match start {
                Some(s) => args::joints_deg("--start", &s, &robot)?,
                None => robot.home,
            };
            let locks = args::locks(&lock, &robot)?;
            check_locks(&locks)?;
            let opts = plan_options(&p)?;
            let (c, offer) = plan::compare_with_offer(&robot, &start, &task, &locks, &opts)
                .map_err(|e| e.to_string())?;
            let out = wire::Comparison::new(&robot, &task, &c, offer.as_ref(), opts.speed_scale);
            if json {
                return print_json(&out);
            }
            print_comparison(&robot, &task, &locks, &c);
            if let Some(o) = &out.offer {
                println!("offer: {}", o.detail);
            }
            Ok(())
        }
        Command::Sweep {
            joints,
            angles,
            plan: p,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let joints = args::joint_list("--joints", &joints)?;
            let angles: Vec<f64> = args::numbers("--angles", &angles, &[])?
                .iter()
                .map(|a| a.to_radians())
                .collect();
            let opts = plan_options(&p)?;
            let cells = scenario::sweep(&robot, &joints, &angles, &opts);
            let out = wire::Sweep {
                cells: cells.iter().map(wire::CellOut::from).collect(),
            };
            if json {
                return print_json(&out);
            }
            print_sweep(&out, &joints, &angles);
            Ok(())
        }
        Command::Urdf { arm } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            print!("{}", urdf::to_urdf(&robot));
            Ok(())
        }
        Command::Bench {
            which,
            samples,
            timeout_ms,
            runs,
            frames,
            angles,
            cube,
            secs,
            viewers,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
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
                    if json {
                        return print_json(&b);
                    }
                    println!("IK, TRAC-IK protocol: {samples} targets per case, timeout {timeout} ms, success = every 6-D component < 1e-5");
                    println!(
                        "{:<10} {:<6} {:>9} {:>10} {:>10}",
                        "case", "solver", "solved", "mean_us", "median_us"
                    );
                    for r in &b.ik {
                        println!(
                            "{:<10} {:<6} {:>8.2}% {:>10.1} {:>10.1}",
                            r.case,
                            r.solver,
                            r.solve_rate * 100.0,
                            r.mean_us,
                            r.median_us
                        );
                    }
                    Ok(())
                }
                BenchKind::Vision => Ok(vision_cmd::bench_vision(&robot, frames, json)?),
                BenchKind::Flood => {
                    if !(secs.is_finite() && (1.0..=600.0).contains(&secs)) {
                        return Err("--secs must be in [1, 600]".to_string().into());
                    }
                    let b = bench_serve::flood(secs, 8)?;
                    if json {
                        return print_json(&b);
                    }
                    println!("{:<15} {:>5} {:>6} {:>8} {:>8} {:>8} {:>9} {:>9} {:>7} {:>6} {:>6} {:>6} {:>10}", "scenario", "loops", "estops", "p50 ms", "p95 ms", "max ms", "health50", "health95", "ws Hz", "bad", "429", "401", "real login");
                    for s in &b.scenarios {
                        println!("{:<15} {:>5} {:>6} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>9.1} {:>7.1} {:>6} {:>6} {:>6} {:>5} {:>4.0}ms", s.name, s.loops, s.estops, s.estop_p50_ms, s.estop_p95_ms, s.estop_max_ms, s.health_p50_ms, s.health_p95_ms, s.state_ws_hz, s.bad_logins, s.bad_logins_429, s.bad_logins_401, s.real_login_status, s.real_login_ms);
                    }
                    Ok(())
                }
                BenchKind::Serve => {
                    if !(secs.is_finite() && (1.0..=3600.0).contains(&secs))
                        || viewers == 0
                        || viewers > 500
                    {
                        return Err("--secs must be in [1, 3600] and --viewers in [1, 500]"
                            .to_string()
                            .into());
                    }
                    let b = bench_serve::run(viewers, secs, 200)?;
                    if json {
                        return print_json(&b);
                    }
                    println!("{} camera viewers (and one stalled) for {:.0} s: {:.1} fps each; frame age at the client p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms", b.viewers, b.secs, b.fps_per_viewer, b.frame_age_p50_ms, b.frame_age_p95_ms, b.frame_age_max_ms);
                    println!("server: {:.0} % CPU (of one core), RSS {:.1} MB at start, {:.1} MB at the end, {:.1} MB at most", b.server_cpu_pct, b.rss_start_mb, b.rss_end_mb, b.rss_max_mb);
                    println!(
                        "server RSS every 30 s: {}",
                        b.rss_every_30s_mb
                            .iter()
                            .map(|m| format!("{m:.1}"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    );
                    println!("GET /api/state, {} at once, {} requests: p50 {:.2} ms, p99 {:.2} ms, {} errors", b.state_concurrency, b.state_requests, b.state_p50_ms, b.state_p99_ms, b.state_errors);
                    Ok(())
                }
                BenchKind::Recover => {
                    if frames < 4 {
                        return Err("--frames: at least 4 per trial".to_string().into());
                    }
                    Ok(vision_cmd::bench_recover(
                        cube, &robot, angles, frames, json,
                    )?)
                }
                BenchKind::Plan => {
                    let b = bench::plan(&robot, runs)?;
                    if json {
                        return print_json(&b);
                    }
                    println!("paper pick-and-place, joint 3 locked at 50 deg (three plans): median {:.2} ms over {} runs (adapted ok: {})", b.plan.median_ms, b.plan.runs, b.plan.adapted_ok);
                    println!("same task, joint 4 locked at 30 deg (three plans): median {:.2} ms (adapted ok: {})", b.plan_adapted_ok.median_ms, b.plan_adapted_ok.adapted_ok);
                    println!(
                        "Table II sweep, {} cells: {:.3} s ({} succeed)",
                        b.sweep.cells, b.sweep.secs, b.sweep.successes
                    );
                    for (what, o) in [
                        ("joint 3 at 50 deg, none found", &b.offer_none),
                        ("joint 4 at 70 deg", &b.offer_found),
                    ] {
                        println!(
                            "offer search, {what}: median {:.1} ms, max {:.1} ms over {} runs{}",
                            o.median_ms,
                            o.max_ms,
                            o.runs,
                            o.moved_mm
                                .map(|m| format!(" (place moved {m:.1} mm)"))
                                .unwrap_or_default()
                        );
                    }
                    Ok(())
                }
            }
        }
        Command::Serve {
            addr,
            data_dir,
            urdf,
            camera,
            time_scale,
            web_dir,
            camera_info,
            tag_id,
            tag_size_m,
            session_idle_secs,
            session_max_secs,
            header_timeout_secs,
            idle_timeout_secs,
            max_connections_per_client,
            config,
        } => {
            let opt = |name: &str, v: Option<String>| -> Result<Option<f64>, String> {
                v.map(|t| number(name, &t)).transpose()
            };
            let tag_id = match tag_id {
                Some(t) => Some(
                    t.parse::<u32>()
                        .map_err(|_| format!("--tag-id '{t}' is not a tag number"))?,
                ),
                None => None,
            };
            let tag_size_m = match tag_size_m {
                Some(t) => Some(number("--tag-size-m", &t)?),
                None => None,
            };
            let time_scale = match time_scale {
                Some(t) => Some(number("--time-scale", &t)?),
                None => None,
            };
            let flags = server::ServeFlags {
                addr,
                data_dir,
                urdf,
                camera,
                time_scale,
                web_dir,
                camera_info,
                tag_id,
                tag_size_m,
                session_idle_secs: opt("--session-idle-secs", session_idle_secs)?,
                session_max_secs: opt("--session-max-secs", session_max_secs)?,
                header_timeout_secs: opt("--header-timeout-secs", header_timeout_secs)?,
                idle_timeout_secs: opt("--idle-timeout-secs", idle_timeout_secs)?,
                max_connections_per_client: opt(
                    "--max-connections-per-client",
                    max_connections_per_client,
                )?,
                config,
            };
            let cfg = server::ServeConfig::resolve(&flags)?;
            tracing_subscriber::fmt()
                .with_env_filter(
                    tracing_subscriber::EnvFilter::try_from_default_env()
                        .unwrap_or_else(|_| "vlink=info".into()),
                )
                .with_writer(std::io::stderr)
                .init();
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .map_err(|e| format!("cannot start the runtime: {e}"))?;
            Ok(rt.block_on(server::run(cfg))?)
        }
        Command::User {
            action:
                UserAction::Add {
                    name,
                    role,
                    data_dir,
                },
        } => {
            let mut password = String::new();
            std::io::stdin()
                .read_line(&mut password)
                .map_err(|e| format!("cannot read the password from standard input: {e}"))?;
            let password = password.trim_end_matches(['\n', '\r']);
            server::add_user(&data_dir, &name, &role, password)?;
            println!("user {name} ({role}) saved in {}", data_dir.display());
            Ok(())
        }
        Command::Detect {
            images,
            family,
            camera,
            tag_size,
            json,
        } => {
            let size = match tag_size {
                Some(t) => Some(number("--tag-size", &t)?),
                None => None,
            };
            Ok(vision_cmd::detect(
                &images,
                &family,
                camera.as_deref(),
                size,
                json,
            )?)
        }
        Command::Calibrate {
            bundle,
            method,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            Ok(vision_cmd::calibrate(
                &robot,
                &bundle,
                method.as_deref(),
                json,
            )?)
        }
        Command::Recover {
            bundle,
            handeye,
            joint,
            kind,
            json,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let joints = match joint {
                Some(j) => args::joint_list("--joint", &j)?,
                None => Vec::new(),
            };
            if joints.len() > 2 {
                return Err("--joint: one or two joints".to_string().into());
            }
            let kind = match kind {
                KindArg::Locked => vlink_vision::pipeline::FaultKind::Locked,
                KindArg::EncoderOffset => vlink_vision::pipeline::FaultKind::EncoderOffset,
            };
            Ok(vision_cmd::recover(
                &robot,
                &bundle,
                handeye.as_deref(),
                &joints,
                kind,
                json,
            )?)
        }
        Command::Simulate {
            joint,
            angle,
            offset,
            frames,
            poses,
            seed,
            cube,
            out,
            arm,
        } => {
            let robot = args::robot(&arm.arm, arm.urdf.as_deref())?;
            let joints = args::joint_list("--joint", &joint)?;
            if joints.len() > 2 {
                return Err("--joint: one or two joints".to_string().into());
            }
            let offset = match offset {
                Some(o) => Some(number("--offset", &o)?),
                None => None,
            };
            let angles = match (&angle, offset) {
                (Some(a), None) => args::numbers("--angle", a, &[joints.len()])?,
                (None, Some(_)) => Vec::new(),
                _ => {
                    return Err(
                        "give --angle (a locked joint) or --offset (an encoder offset)"
                            .to_string()
                            .into(),
                    )
                }
            };
            if frames < 4 || poses < 3 {
                return Err("--frames must be at least 4 and --poses at least 3"
                    .to_string()
                    .into());
            }
            Ok(vision_cmd::simulate(
                cube, &robot, &joints, &angles, offset, frames, poses, seed, &out,
            )?)
        }
        Command::Demo => {
            let robot = vlink_engine::arms::jaco2();
            let task = Task::PickAndPlace {
                pick_m: scenario::POINT_A,
                place_m: scenario::POINT_C,
            };
            let opts = PlanOptions::default();
            for (joint, angle) in [(3, 50.0), (4, 30.0)] {
                let locks = vlink_engine::Locks::one(&robot, joint, f64::to_radians(angle))
                    .map_err(|e| e.to_string())?;
                let c = plan::compare(&robot, &robot.home, &task, &locks, &opts)
                    .map_err(|e| e.to_string())?;
                print_comparison(&robot, &task, &locks, &c);
                println!();
            }
            let angles = scenario::TABLE2_ANGLES_DEG.map(f64::to_radians);
            let joints = [1, 2, 3, 4, 5, 6];
            let cells = scenario::sweep(&robot, &joints, &angles, &opts);
            let out = wire::Sweep {
                cells: cells.iter().map(wire::CellOut::from).collect(),
            };
            print_sweep(&out, &joints, &angles);
            Ok(())
        }
    }
}

fn print_comparison(
    robot: &Robot,
    task: &Task,
    locks: &vlink_engine::Locks,
    c: &plan::PlanComparison,
) {
    let fault = if locks.count() > 0 {
        locks.describe()
    } else {
        "no joint locked".to_string()
    };
    match task {
        Task::PickAndPlace {
            pick_m: a,
            place_m: b,
        } => println!(
            "{}: pick at ({:.3}, {:.3}, {:.3}) m, place at ({:.3}, {:.3}, {:.3}) m, {fault}",
            robot.name, a.x, a.y, a.z, b.x, b.y, b.z
        ),
        Task::PointToPoint { target_m: t } => println!(
            "{}: move to ({:.3}, {:.3}, {:.3}) m, {fault}",
            robot.name, t.x, t.y, t.z
        ),
    }
    println!(
        "{:<10} {:<5} {:>14} {:>13} {:>22} {:>9} {:>10}",
        "plan", "", "task error mm", "axis err deg", "roll/pitch/yaw dev deg", "secs", "waypoints"
    );
    for (name, p) in [
        ("healthy", &c.healthy),
        ("unadapted", &c.unadapted),
        ("adapted", &c.adapted),
    ] {
        let r = &p.report;
        let d = r.max_rpy_deviation_rad.map(f64::to_degrees);
        println!(
            "{:<10} {:<5} {:>14.2} {:>13.2} {:>22} {:>9.1} {:>10}",
            name,
            if r.ok { "PASS" } else { "FAIL" },
            r.task_position_error_m * 1e3,
            r.max_axis_error_rad.to_degrees(),
            format!("{:.1}/{:.1}/{:.1}", d[0], d[1], d[2]),
            r.duration_secs,
            p.waypoints.len()
        );
        for reason in &r.reasons {
            println!("    - {reason}");
        }
        for note in &r.notes {
            println!("    note: {note}");
        }
    }
}

fn print_sweep(out: &wire::Sweep, joints: &[usize], angles: &[f64]) {
    println!("Table II sweep: pick at A, place at C from home, one joint locked (ours / paper's; . = not in the paper)");
    let mut header = format!("{:>8}", "angle");
    for j in joints {
        header += &format!(" {:>13}", format!("joint {j}"));
    }
    println!("{header}");
    for a in angles {
        let mut line = format!("{:>8.1}", a.to_degrees());
        for j in joints {
            let cell = out
                .cells
                .iter()
                .find(|c| c.joint == *j && (c.angle_deg - a.to_degrees()).abs() < 1e-9);
            let text = match cell {
                Some(c) => format!(
                    "{} / {}",
                    if c.success { "ok" } else { "FAIL" },
                    match c.paper_success {
                        Some(true) => "ok",
                        Some(false) => "FAIL",
                        None => ".",
                    }
                ),
                None => "-".into(),
            };
            line += &format!(" {text:>13}");
        }
        println!("{line}");
    }
    let agree = out
        .cells
        .iter()
        .filter(|c| c.paper_success == Some(c.success))
        .count();
    let compared = out
        .cells
        .iter()
        .filter(|c| c.paper_success.is_some())
        .count();
    if compared > 0 {
        println!("agreement with the paper's Table II: {agree} of {compared} cells");
    }
    println!("reasons:");
    for c in out.cells.iter().filter(|c| !c.success) {
        println!(
            "  joint {} at {:.0} deg: {}",
            c.joint, c.angle_deg, c.reason
        );
    }
}
