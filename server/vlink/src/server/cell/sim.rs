//! The simulated arm: a thread at 100 Hz that holds the simulator's true world (commanded and
//! true joints, the trainer's faults applied to the true joints, a dead encoder's reading), and
//! a commanded-versus-encoder watch that raises "fault suspected". With the simulated camera,
//! rendered from the same true joints. Only this module and the simulator see the true joints;
//! the rest of the server sees encoder readings and camera frames, through [`Arm`] and
//! [`Camera`] (rig.rs).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{broadcast, mpsc, watch};
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_engine::Robot;
use vlink_vision::sim::{SimCell, SimConfig};

use super::camera::{self, Supply};
use super::{CellConfig, CellHandle, Prediction};
use crate::server::rig::{
    Arm, ArmCapabilities, CellEvent, Fault, JointState, Link, Motion, Progress, RigError,
};

/// While a plan runs, the simulated world runs at most this far (s of simulated time) ahead of
/// the simulated camera's last frame.
pub const MAX_UNSEEN_SIM_SECS: f64 = 0.25;
/// The same while the plan holds the arm still (a calibration run's or a look's hold): the
/// camera's frames there are the samples, and a real camera takes 30 a second; a time-scaled
/// simulation would otherwise give a 1.5 s hold 2 frames after the settling ones.
pub const MAX_UNSEEN_SIM_SECS_HOLDING: f64 = 0.1;
/// The same while the fingers close or open (the arm holds still for the plan's gripper hold):
/// a real camera's rate, so that the grip and the release get the frames at rest the
/// verification judges them by (at 10 times real time, 11-15 in a 0.5 s gripper hold; before a
/// tick was cut at the lead, its 0.1 s gave 4-5, and the front layout's browser test failed).
pub const MAX_UNSEEN_SIM_SECS_GRIPPING: f64 = 1.0 / 30.0;

pub enum Command {
    SetFault(Option<Fault>),
    Execute {
        plan_id: String,
        motion: Motion,
    },
    EStop,
    ClearStop,
    /// Simulation only (the trainer's reset): the arm is put back at home at once.
    ResetHome,
}

/// The simulated arm (a thread at 100 Hz, below), as an [`Arm`].
struct SimArm {
    name: String,
    commands: mpsc::UnboundedSender<Command>,
    state: watch::Receiver<JointState>,
    events: broadcast::Sender<CellEvent>,
    /// Always up: the simulated arm is in this process.
    link: watch::Sender<Link>,
}

impl SimArm {
    fn send(&self, c: Command) -> Result<(), RigError> {
        self.commands.send(c).map_err(|_| RigError::Gone("arm"))
    }
}

impl Arm for SimArm {
    fn name(&self) -> &str {
        &self.name
    }
    fn capabilities(&self) -> ArmCapabilities {
        ArmCapabilities {
            stage_faults: true,
            reset_home: true,
        }
    }
    fn state(&self) -> watch::Receiver<JointState> {
        self.state.clone()
    }
    fn events(&self) -> broadcast::Receiver<CellEvent> {
        self.events.subscribe()
    }
    fn link(&self) -> watch::Receiver<Link> {
        self.link.subscribe()
    }
    fn execute(
        &self,
        plan_id: &str,
        _link_epoch: u64,
        _dead_joint: Option<crate::server::joint::JointNo>,
        motion: Motion,
    ) -> Result<(), RigError> {
        if let Some(problem) = motion.problem() {
            return Err(RigError::Unsupported(problem));
        }
        self.send(Command::Execute {
            plan_id: plan_id.to_string(),
            motion,
        })
    }
    fn stop(&self) {
        let _ = self.send(Command::EStop);
    }
    fn release(&self) -> Result<(), RigError> {
        self.send(Command::ClearStop)
    }
    fn stage_fault(&self, fault: Option<Fault>) -> Result<(), RigError> {
        self.send(Command::SetFault(fault))
    }
    fn reset_home(&self) -> Result<(), RigError> {
        self.send(Command::ResetHome)
    }
}

/// The simulated fingers' closure (%) at `s` s into `motion`, from `start_pct` when it began:
/// each gripper step closes (100 %) or opens (0 %) them over the plan's hold at its waypoint.
fn fingers_at(motion: &Motion, start_pct: f64, s: f64) -> f64 {
    let mut pct = start_pct;
    for g in &motion.grips {
        let (Some(&from), Some(&to)) = (
            motion.times.get(g.waypoint),
            motion.times.get(g.waypoint + 1),
        ) else {
            break;
        };
        let target = if g.close { 100.0 } else { 0.0 };
        if s >= to {
            pct = target;
        } else {
            if s > from {
                pct += (target - pct) * (s - from) / (to - from).max(1e-9);
            }
            break;
        }
    }
    pct
}

fn deg(q: &Joints) -> [f64; 6] {
    q.map(f64::to_degrees)
}

/// Starts the simulated arm's thread and the camera's (the simulated camera, rendered from the
/// arm's true joints, or the real source the configuration names).
pub fn start(robot: Robot, config: &CellConfig) -> Result<CellHandle, String> {
    let sim_config = SimConfig {
        layout: config.sim_layout,
        ..SimConfig::default()
    };
    let sim = Arc::new(SimCell::new(robot.clone(), sim_config).map_err(|e| e.to_string())?);
    let time_scale = config.time_scale;
    let (cmd_tx, mut cmd_rx) = mpsc::unbounded_channel::<Command>();
    let initial = JointState {
        t_secs: 0.0,
        q_cmd_deg: deg(&robot.home),
        q_measured_deg: deg(&robot.home),
        moving: false,
        estopped: false,
        suspected_joint: None,
        executing: None,
        fingers_closed_pct: Some(0.0),
        driver_stamp_unix: None,
    };
    let (state_tx, state_rx) = watch::channel(initial);
    let (truth_tx, truth_rx) = watch::channel(robot.home);
    // The simulated time of the camera's last frame (f64 bits), for the arm to keep within
    // [`MAX_UNSEEN_SIM_SECS`] of it.
    let camera_sim_t = Arc::new(AtomicU64::new(0f64.to_bits()));
    let arm_camera_t = camera_sim_t.clone();
    let simulated_camera = config.camera == "sim";
    let (events_tx, _) = broadcast::channel(64);
    let (prediction_tx, prediction_rx) = watch::channel::<Option<Prediction>>(None);
    let events = events_tx.clone();
    let arm_robot = robot.clone();
    // The arm: a thread of its own, so that nothing the server's runtime is doing (logins, plans,
    // streams) can delay a tick, or the e-stop that the next tick applies.
    let stop = Arc::new(AtomicBool::new(false));
    let arm_stop = stop.clone();
    let arm_thread = std::thread::Builder::new()
        .name("arm".into())
        .spawn(move || {
            let robot = arm_robot;
            let mut rng = SplitMix64::new(17);
            let period = Duration::from_millis(10);
            let mut next_tick = std::time::Instant::now();
            let mut last_camera_t = f64::NAN;
            let mut camera_moved_at = std::time::Instant::now();
            let dt = 0.01 * time_scale;
            let mut t = 0.0f64;
            let mut q_cmd = robot.home;
            let mut fault: Option<Fault> = None;
            let mut dead_reading = 0.0;
            // The plan running, the time it started and the fingers' closure then (%).
            let mut executing: Option<(String, Motion, f64, f64)> = None;
            // The simulated gripper: how far its fingers are closed, %.
            let mut fingers_pct = 0.0f64;
            let mut estopped = false;
            let mut suspected: Option<crate::server::joint::JointNo> = None;
            let mut mismatch_secs = [0.0f64; N_JOINTS];
            // The production cycle the line runs until something is wrong: a gentle motion about
            // the pose it stopped in, enough to expose a joint that does not follow.
            let mut cycle_centre = robot.home;
            // Whether the last tick's command left the arm where it was (a plan's hold).
            let mut holding = false;
            // Whether the fingers moved in the last tick (a grip or a release).
            let mut gripping = false;
            loop {
                if arm_stop.load(Ordering::Acquire) {
                    break;
                }
                // Every 10 ms; a tick missed is skipped, not caught up.
                next_tick += period;
                let now = std::time::Instant::now();
                match next_tick.checked_duration_since(now) {
                    Some(rest) => std::thread::sleep(rest),
                    None => next_tick = now,
                }
                while let Ok(c) = cmd_rx.try_recv() {
                    match c {
                        Command::SetFault(f) => {
                            fault = f;
                            suspected = None;
                            mismatch_secs = [0.0; N_JOINTS];
                            dead_reading = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
                            cycle_centre = q_cmd;
                        }
                        Command::Execute { plan_id, motion } => {
                            if !estopped && !motion.qs.is_empty() {
                                executing = Some((plan_id, motion, t, fingers_pct));
                            }
                        }
                        Command::EStop => {
                            estopped = true;
                            if let Some((id, ..)) = executing.take() {
                                let _ = events.send(CellEvent::ExecutionStopped {
                                    plan_id: id,
                                    reason: "the e-stop".into(),
                                });
                            }
                        }
                        Command::ClearStop => estopped = false,
                        Command::ResetHome => {
                            if executing.is_none() {
                                q_cmd = robot.home;
                                cycle_centre = q_cmd;
                                fingers_pct = 0.0;
                            }
                        }
                    }
                }
                // A simulated camera sees only as fast as it is rendered: while a plan runs, the
                // simulated world waits for it rather than move where it has not looked (a
                // starved camera slows the simulation down; a real camera sees in real time).
                // A camera that has delivered nothing for a second (stopped, not slow) is not
                // waited for: the arm goes on, and the verification judges what was seen.
                let camera_t = f64::from_bits(arm_camera_t.load(Ordering::Acquire));
                if camera_t != last_camera_t {
                    last_camera_t = camera_t;
                    camera_moved_at = std::time::Instant::now();
                }
                let camera_alive = camera_moved_at.elapsed() < Duration::from_secs(1);
                // The simulated time this tick covers: a tick of a time-scaled world can be
                // longer than the lead allowed over the camera (0.1 s at 10 times, against a
                // thirtieth of a second while gripping), so it ends where that lead does.
                let mut step = dt;
                if simulated_camera && camera_alive && executing.is_some() && !estopped {
                    let give_up = std::time::Instant::now() + Duration::from_secs(1);
                    let unseen = if gripping {
                        MAX_UNSEEN_SIM_SECS_GRIPPING
                    } else if holding {
                        MAX_UNSEEN_SIM_SECS_HOLDING
                    } else {
                        MAX_UNSEEN_SIM_SECS
                    };
                    while t - f64::from_bits(arm_camera_t.load(Ordering::Acquire)) > unseen
                        && std::time::Instant::now() < give_up
                        && cmd_rx.is_empty()
                    {
                        std::thread::sleep(Duration::from_millis(1));
                    }
                    // What is left of the lead (none when the wait gave up, or a command came);
                    // at least a millisecond, so that a motion never reads as a hold.
                    let room = f64::from_bits(arm_camera_t.load(Ordering::Acquire)) + unseen - t;
                    if room > -1e-9 {
                        step = dt.min(room.max(1e-3));
                    }
                }
                t += step;
                let mut progress = None;
                let q_before = q_cmd;
                let fingers_before = fingers_pct;
                if estopped {
                    // Hold.
                } else if let Some((id, motion, t0, fingers_at_start)) = &executing {
                    let (times, qs) = (&motion.times, &motion.qs);
                    let s = t - t0;
                    fingers_pct = fingers_at(motion, *fingers_at_start, s);
                    let duration = *times.last().unwrap_or(&0.0);
                    let k = times.partition_point(|&x| x <= s);
                    q_cmd = if k == 0 {
                        qs[0]
                    } else if k >= qs.len() {
                        qs[qs.len() - 1]
                    } else {
                        let f = (s - times[k - 1]) / (times[k] - times[k - 1]).max(1e-9);
                        std::array::from_fn(|i| qs[k - 1][i] + f * (qs[k][i] - qs[k - 1][i]))
                    };
                    progress = Some(Progress {
                        plan_id: id.clone(),
                        t_secs: s.min(duration),
                        duration_secs: duration,
                        fraction: (s / duration.max(1e-9)).min(1.0),
                    });
                    if s >= duration {
                        let _ = events.send(CellEvent::ExecutionDone(id.clone()));
                        executing = None;
                    }
                } else if suspected.is_none() && fault.is_some() {
                    for (i, q) in q_cmd.iter_mut().enumerate() {
                        *q = cycle_centre[i]
                            + 0.8f64.to_radians()
                                * (2.0 * std::f64::consts::PI * 0.25 * t + i as f64).sin();
                    }
                }
                holding = executing.is_some() && q_cmd == q_before;
                gripping = holding && fingers_pct != fingers_before;
                // The true joints: healthy ones follow their commands; a locked one stays.
                let mut q_true = q_cmd;
                if let Some(Fault {
                    joint,
                    locked_at: Some(a),
                    ..
                }) = fault
                {
                    q_true[joint] = a;
                }
                let noise = 0.01f64.to_radians();
                let mut measured: Joints =
                    std::array::from_fn(|i| q_true[i] + noise * rng.normal());
                match fault {
                    Some(Fault {
                        joint,
                        locked_at: Some(_),
                        ..
                    }) => measured[joint] = dead_reading,
                    Some(Fault {
                        joint,
                        offset: Some(o),
                        ..
                    }) => measured[joint] += o,
                    _ => {}
                }
                // Commanded versus encoder: 0.5 deg for 0.2 s raises a suspicion and holds the arm.
                if suspected.is_none() {
                    for i in 0..N_JOINTS {
                        let gap = vlink_engine::robot::wrap_pi(q_cmd[i] - measured[i]).abs();
                        mismatch_secs[i] = if gap > 0.5f64.to_radians() {
                            mismatch_secs[i] + step
                        } else {
                            0.0
                        };
                    }
                    if let Some(j) = (0..N_JOINTS)
                        .filter(|&i| mismatch_secs[i] > 0.2)
                        .max_by(|&a, &b| mismatch_secs[a].total_cmp(&mismatch_secs[b]))
                    {
                        suspected = crate::server::joint::JointNo::from_index(j);
                        if let Some((id, ..)) = executing.take() {
                            let _ = events.send(CellEvent::ExecutionStopped {
                                plan_id: id,
                                reason: "a joint does not follow its command".into(),
                            });
                        }
                        if let Some(joint) = suspected {
                            let _ = events.send(CellEvent::FaultSuspected(joint));
                        }
                    }
                }
                let _ = truth_tx.send(q_true);
                let _ = state_tx.send(JointState {
                    t_secs: t,
                    q_cmd_deg: deg(&q_cmd),
                    q_measured_deg: deg(&measured),
                    moving: progress.is_some(),
                    estopped,
                    suspected_joint: suspected,
                    executing: progress,
                    fingers_closed_pct: Some(fingers_pct),
                    driver_stamp_unix: None,
                });
            }
        })
        .map_err(|e| e.to_string())?;
    let supply = if simulated_camera {
        Supply::Rendered {
            sim: sim.clone(),
            truth: truth_rx,
            frame_sim_t: camera_sim_t,
        }
    } else {
        Supply::Source {
            spec: config.camera.clone(),
            real: config.real,
        }
    };
    let (camera, camera_thread) = camera::spawn(
        config.camera.clone(),
        supply,
        robot.clone(),
        state_rx.clone(),
        prediction_rx,
        stop.clone(),
    )?;
    Ok(CellHandle {
        arm: Arc::new(SimArm {
            name: format!("simulated {}", robot.name),
            commands: cmd_tx,
            state: state_rx,
            events: events_tx,
            link: watch::channel(Link::up(1)).0,
        }),
        camera: Arc::new(camera),
        offline_calibration: Some(sim),
        prediction: prediction_tx,
        stop,
        threads: Mutex::new(vec![arm_thread, camera_thread]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::rig::GripStep;

    #[test]
    fn the_simulated_fingers_close_over_the_grips_hold_and_open_over_the_releases() {
        let q = [0.0; N_JOINTS];
        let m = Motion {
            times: vec![0.0, 1.0, 1.5, 3.0, 3.5, 4.0],
            qs: vec![q; 6],
            grips: vec![
                GripStep {
                    waypoint: 1,
                    close: true,
                    target_m: [0.0; 3],
                },
                GripStep {
                    waypoint: 3,
                    close: false,
                    target_m: [0.0; 3],
                },
            ],
        };
        let at = |s| fingers_at(&m, 0.0, s);
        assert_eq!(at(0.5), 0.0);
        assert!((at(1.25) - 50.0).abs() < 1e-9, "{}", at(1.25));
        assert_eq!(at(2.0), 100.0);
        assert!((at(3.25) - 50.0).abs() < 1e-9, "{}", at(3.25));
        assert_eq!(at(3.6), 0.0);
        // A plan without grips leaves them as they were.
        let none = Motion {
            grips: vec![],
            ..m.clone()
        };
        assert_eq!(fingers_at(&none, 100.0, 2.0), 100.0);
    }

    /// The simulated world waits for the camera while a plan runs, and a tick of a time-scaled
    /// world ends where the lead over the camera does: at 10 times real time (a tick is 0.1 s),
    /// a 0.5 s gripper hold gets about a frame every thirtieth of a second, as a real camera
    /// gives, and a hold one every tenth (a tick not cut gave 4-5 frames to the grip).
    #[test]
    fn a_time_scaled_world_gives_a_grip_the_frames_a_real_camera_would() {
        let robot = vlink_engine::arms::jaco2();
        let config = CellConfig {
            arm: super::super::ArmKind::Sim,
            camera: "sim".into(),
            time_scale: 10.0,
            sim_layout: vlink_vision::sim::Layout::default(),
            real: super::super::RealCamera {
                intrinsics: None,
                tag_id: 0,
                tag_size_m: 0.04,
            },
            ros1: Default::default(),
        };
        let cell = start(robot.clone(), &config).expect("the simulated cell");
        let camera = cell.camera.clone();
        let waited = std::time::Instant::now();
        while camera.observations().frames() < 3 {
            assert!(
                waited.elapsed() < Duration::from_secs(10),
                "no camera frame"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        // A motion's frames: from its start to its end, the fingers where it leaves them.
        let frames_of = |motion: Motion| {
            let epoch = cell.arm.link().borrow().epoch;
            let before = camera.observations().frames();
            cell.arm
                .execute("plan-1", epoch, None, motion)
                .expect("executes");
            let waited = std::time::Instant::now();
            let running = || cell.arm.state().borrow().executing.is_some();
            while !running() {
                assert!(
                    waited.elapsed() < Duration::from_secs(5),
                    "the motion did not start"
                );
                std::thread::sleep(Duration::from_millis(1));
            }
            while running() {
                assert!(
                    waited.elapsed() < Duration::from_secs(20),
                    "the motion did not end"
                );
                std::thread::sleep(Duration::from_millis(1));
            }
            camera.observations().frames() - before
        };
        let home = robot.home;
        // The fingers close over 0.5 s (the plan's gripper time) at home.
        let gripping = frames_of(Motion {
            times: vec![0.0, 0.5],
            qs: vec![home; 2],
            grips: vec![GripStep {
                waypoint: 0,
                close: true,
                target_m: [0.0; 3],
            }],
        });
        // A hold of 1 s.
        let holding = frames_of(Motion {
            times: vec![0.0, 1.0],
            qs: vec![home; 2],
            grips: vec![],
        });
        cell.shutdown();
        eprintln!("frames: {gripping} in a 0.5 s grip, {holding} in a 1 s hold");
        // A frame a thirtieth of a second while gripping: 15 (the first tick still has the
        // motion's lead: 11-15); a tenth while holding: 10. A tick not cut gave 4-5 to the grip.
        assert!(gripping >= 8, "{gripping} frames in a 0.5 s grip");
        // (More on a loaded machine: the camera renders the same moment again while the arm's
        // thread waits for its turn.)
        assert!(holding >= 7, "{holding} frames in a 1 s hold");
    }
}
