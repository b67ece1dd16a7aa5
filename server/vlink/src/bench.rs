//! `vlink bench ik|plan`: the IK protocol of TRAC-IK's published benchmark, and planning times.
//!
//! IK protocol (anchors.md): random joint vectors uniform within limits from a fixed seed, the
//! target the FK of the sample (reachable by construction), the seed the middle of the limits,
//! success when every component of the 6-D pose error is below 1e-5 (m and rad) with the joints
//! within limits, a timeout per solve, failures included in the mean time. For a locked joint J
//! the sample holds J at its random angle and the solver is told that lock. Every solver is
//! judged by the same check here, not by its own report.

use serde::Serialize;
use std::time::{Duration, Instant};
use vlink_engine::ik::{self, Goal, IkOptions, Locks};
use vlink_engine::pose::pose_error;
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_engine::{paper_ik, plan, scenario, PlanOptions, Robot, Task};

/// One row of the IK table.
#[derive(Debug, Serialize)]
pub struct IkRow {
    /// "healthy" or "locked_J".
    pub case: String,
    /// "vlink", "paper", "k" or "k_rr" (k with random restarts).
    pub solver: &'static str,
    /// Fraction solved.
    pub solve_rate: f64,
    /// Mean time per solve including failures, us.
    pub mean_us: f64,
    /// Median time per solve, us.
    pub median_us: f64,
    /// Targets tried.
    pub samples: usize,
}

/// `vlink bench ik` output.
#[derive(Debug, Serialize)]
pub struct IkBench {
    /// One row per case and solver.
    pub ik: Vec<IkRow>,
    /// The per-solve timeout, ms.
    pub timeout_ms: f64,
}

fn sample(robot: &Robot, rng: &mut SplitMix64) -> Joints {
    std::array::from_fn(|i| match robot.joints[i].limits {
        Some((lo, hi)) => rng.range(lo, hi),
        None => rng.range(-std::f64::consts::PI, std::f64::consts::PI),
    })
}

fn solved(robot: &Robot, q: &Joints, target: &nalgebra::Isometry3<f64>) -> bool {
    if robot.check_joints(q).is_err() {
        return false;
    }
    pose_error(&robot.fk(q), &target.translation.vector, &target.rotation)
        .iter()
        .all(|c| c.abs() < 1e-5)
}

fn row(case: &str, solver: &'static str, mut times: Vec<f64>, ok: usize) -> IkRow {
    let n = times.len();
    times.sort_by(f64::total_cmp);
    IkRow {
        case: case.to_string(),
        solver,
        solve_rate: ok as f64 / n.max(1) as f64,
        mean_us: times.iter().sum::<f64>() / n.max(1) as f64,
        median_us: if n == 0 { 0.0 } else { times[n / 2] },
        samples: n,
    }
}

/// The k crate's Jacobian solver on our URDF, for comparison on the healthy targets.
struct KSolver {
    arm: k::SerialChain<f64>,
    solver: k::JacobianIkSolver<f64>,
}

impl KSolver {
    fn new(robot: &Robot) -> Result<Self, String> {
        let path = std::env::temp_dir().join(format!(
            "vlink-bench-{}-{}.urdf",
            robot.name,
            std::process::id()
        ));
        std::fs::write(&path, vlink_engine::urdf::to_urdf(robot))
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        let chain = k::Chain::<f64>::from_urdf_file(&path)
            .map_err(|e| format!("k cannot read our URDF: {e}"));
        let _ = std::fs::remove_file(&path);
        let chain = chain?;
        let end = chain
            .find("tool_joint")
            .ok_or("k: no tool_joint in the chain")?;
        let arm = k::SerialChain::from_end(end);
        // Tolerances tighter than the check, so that its own stop does not decide for it.
        let solver = k::JacobianIkSolver::new(1e-6, 1e-6, 0.5, 100);
        Ok(Self { arm, solver })
    }

    fn solve(&self, seed: &Joints, target: &nalgebra::Isometry3<f64>) -> Joints {
        use k::InverseKinematicsSolver;
        self.arm.set_joint_positions_clamped(seed);
        self.arm.update_transforms();
        let p = target.translation.vector;
        let q = target.rotation.coords;
        let t = k::Isometry3::from_parts(
            k::Translation3::new(p.x, p.y, p.z),
            k::UnitQuaternion::from_quaternion(k::nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
        );
        let _ = self.solver.solve(&self.arm, &t);
        let v = self.arm.joint_positions();
        std::array::from_fn(|i| v.get(i).copied().unwrap_or(f64::NAN))
    }
}

/// Runs the IK benchmark.
pub fn ik(robot: &Robot, samples: usize, timeout: Duration) -> Result<IkBench, String> {
    let mut rows = Vec::new();
    let k_solver = KSolver::new(robot)?;
    let opts = IkOptions {
        max_attempts: usize::MAX,
        time_budget: timeout,
        ..IkOptions::default()
    };
    for case in 0..=N_JOINTS {
        let mut rng = SplitMix64::new(0xBE7C + case as u64);
        let name = if case == 0 {
            "healthy".to_string()
        } else {
            format!("locked_{case}")
        };
        let mut targets = Vec::with_capacity(samples);
        for _ in 0..samples {
            let q = sample(robot, &mut rng);
            let locks = if case == 0 {
                Locks::none()
            } else {
                Locks::one(robot, case, q[case - 1]).map_err(|e| e.to_string())?
            };
            targets.push((robot.fk(&q), locks));
        }
        let mid = robot.mid_limits();
        let mut run =
            |solver: &'static str,
             f: &mut dyn FnMut(&nalgebra::Isometry3<f64>, &Locks) -> Joints| {
                let mut times = Vec::with_capacity(samples);
                let mut ok = 0;
                for (target, locks) in &targets {
                    let start = Instant::now();
                    let q = f(target, locks);
                    times.push(start.elapsed().as_secs_f64() * 1e6);
                    if solved(robot, &q, target) && locks.apply(q) == q {
                        ok += 1;
                    }
                }
                rows.push(row(&name, solver, times, ok));
            };
        run("vlink", &mut |target, locks| match ik::solve(
            robot,
            &Goal::pose(target),
            locks,
            &mid,
            &opts,
        ) {
            Ok(Ok(s)) => s.q,
            Ok(Err(u)) => u.best.q,
            Err(_) => [f64::NAN; N_JOINTS],
        });
        run("paper", &mut |target, locks| {
            paper_ik::solve(robot, target, locks, &mid, 100, timeout).q
        });
        if case == 0 {
            run("k", &mut |target, _| k_solver.solve(&mid, target));
            // k with random restarts until the timeout, as KDL-RR does for KDL.
            let mut restart_rng = SplitMix64::new(0x4B);
            run("k_rr", &mut |target, _| {
                let start = Instant::now();
                let mut q = k_solver.solve(&mid, target);
                while !solved(robot, &q, target) && start.elapsed() < timeout {
                    let seed = sample(robot, &mut restart_rng);
                    q = k_solver.solve(&seed, target);
                }
                q
            });
        }
    }
    Ok(IkBench {
        ik: rows,
        timeout_ms: timeout.as_secs_f64() * 1e3,
    })
}

/// `vlink bench plan` output.
#[derive(Debug, Serialize)]
pub struct PlanBench {
    /// The paper's pick-and-place (A to C, joint 3 locked at 50 deg), the three plans end to end.
    pub plan: Timing,
    /// The same task with joint 4 locked at 30 deg, where the adapted plan succeeds.
    pub plan_adapted_ok: Timing,
    /// The full Table II sweep, 6 joints x 7 angles.
    pub sweep: SweepTiming,
    /// The offer's search after the paper's case fails (none within 5 cm: the whole search).
    pub offer_none: OfferTiming,
    /// The offer's search with joint 4 locked at 70 deg (one is found).
    pub offer_found: OfferTiming,
}

/// Timing of [`plan::nearest_valid_task`] on A to C.
#[derive(Debug, Serialize)]
pub struct OfferTiming {
    /// Median, ms.
    pub median_ms: f64,
    /// Slowest, ms.
    pub max_ms: f64,
    /// Runs.
    pub runs: usize,
    /// How far the offered place moved, mm (None: no offer).
    pub moved_mm: Option<f64>,
}

/// Runs `run` `runs` times (at least once) on the paper's pick at A and place at C from home,
/// with `joint` locked at `angle_deg`: the times, ms, sorted, and the last run's answer.
fn time_paper_task<T>(
    robot: &Robot,
    (joint, angle_deg): (usize, f64),
    runs: usize,
    mut run: impl FnMut(&Task, &Locks, &PlanOptions) -> Result<T, String>,
) -> Result<(Vec<f64>, T), String> {
    let task = Task::PickAndPlace {
        pick_m: scenario::POINT_A,
        place_m: scenario::POINT_C,
    };
    let lock = Locks::one(robot, joint, angle_deg.to_radians()).map_err(|e| e.to_string())?;
    let opts = PlanOptions::default();
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        let answer = run(&task, &lock, &opts)?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
        last = Some(answer);
    }
    times.sort_by(f64::total_cmp);
    Ok((times, last.ok_or("no run")?))
}

fn time_offer(
    robot: &Robot,
    joint: usize,
    angle_deg: f64,
    runs: usize,
) -> Result<OfferTiming, String> {
    let (times, near) = time_paper_task(robot, (joint, angle_deg), runs, |task, lock, opts| {
        plan::nearest_valid_task(robot, &robot.home, task, lock, opts, plan::OFFER_MAX_MOVE_M)
            .map_err(|e| e.to_string())
    })?;
    Ok(OfferTiming {
        median_ms: times[times.len() / 2],
        max_ms: times[times.len() - 1],
        runs: times.len(),
        moved_mm: near.map(|n| n.moved_m * 1e3),
    })
}

/// Timing of repeated runs.
#[derive(Debug, Serialize)]
pub struct Timing {
    /// Median, ms.
    pub median_ms: f64,
    /// Fastest, ms.
    pub min_ms: f64,
    /// Runs.
    pub runs: usize,
    /// Waypoints in the adapted plan.
    pub adapted_waypoints: usize,
    /// Whether the adapted plan passed.
    pub adapted_ok: bool,
}

/// Timing of the sweep.
#[derive(Debug, Serialize)]
pub struct SweepTiming {
    /// Wall time, s.
    pub secs: f64,
    /// Cells that passed.
    pub successes: usize,
    /// Cells.
    pub cells: usize,
}

fn time_compare(
    robot: &Robot,
    joint: usize,
    angle_deg: f64,
    runs: usize,
) -> Result<Timing, String> {
    let (times, c) = time_paper_task(robot, (joint, angle_deg), runs, |task, fault, opts| {
        plan::compare(robot, &robot.home, task, fault, opts).map_err(|e| e.to_string())
    })?;
    Ok(Timing {
        median_ms: times[times.len() / 2],
        min_ms: times[0],
        runs: times.len(),
        adapted_waypoints: c.adapted.waypoints.len(),
        adapted_ok: c.adapted.report.ok,
    })
}

/// Runs the planning benchmark.
pub fn plan(robot: &Robot, runs: usize) -> Result<PlanBench, String> {
    let plan = time_compare(robot, 3, 50.0, runs)?;
    let plan_adapted_ok = time_compare(robot, 4, 30.0, runs)?;
    let angles = scenario::TABLE2_ANGLES_DEG.map(f64::to_radians);
    let start = Instant::now();
    let cells = scenario::sweep(robot, &[1, 2, 3, 4, 5, 6], &angles, &PlanOptions::default());
    let secs = start.elapsed().as_secs_f64();
    let sweep = SweepTiming {
        secs,
        successes: cells.iter().filter(|c| c.success).count(),
        cells: cells.len(),
    };
    let offer_runs = runs.clamp(1, 10);
    Ok(PlanBench {
        plan,
        plan_adapted_ok,
        sweep,
        offer_none: time_offer(robot, 3, 50.0, offer_runs)?,
        offer_found: time_offer(robot, 4, 70.0, offer_runs)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vlink_engine::arms;

    #[test]
    fn the_k_adapter_solves_from_a_nearby_seed() {
        // So that a 0 % row for k in the benchmark is k's behaviour, not a broken adapter.
        let robot = arms::jaco2();
        let k = KSolver::new(&robot).expect("k loads our URDF");
        let target = robot.fk(&robot.home);
        let seed: Joints = std::array::from_fn(|i| robot.home[i] + 0.05);
        let q = k.solve(&seed, &target);
        assert!(solved(&robot, &q, &target), "{q:?}");
    }
}
