//! `vlink fk`, `ik`, `plan`, `sweep`, `urdf` and `demo`: the engine's kinematics and planning.

use super::args::{ArmArgs, FkArgs, IkArgs, PlanArgs, PlanCmdArgs, RequireArg, SweepArgs};
use super::failure::Failure;
use super::output::{self, Out};
use super::parse::{self, number};
use crate::wire;
use std::io;
use vlink_engine::ik::{self, Goal, IkOptions, Require};
use vlink_engine::plan::{self, PlanOptions, Task};
use vlink_engine::{pose, scenario, urdf, Locks, Robot};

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
    if !(plan::MIN_SPEED_SCALE..=1.0).contains(&opts.speed_scale) {
        return Err(format!(
            "--speed-scale: must be in [{}, 1], got {}",
            plan::MIN_SPEED_SCALE,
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

fn check_locks(locks: &Locks) -> Result<(), String> {
    if locks.count() > 2 {
        return Err(format!(
            "--lock: at most two joints may be locked, got {}",
            locks.count()
        ));
    }
    Ok(())
}

/// `vlink fk`.
pub(crate) fn fk(cmd: FkArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let q = parse::joints_deg("--joints", &cmd.joints, &robot)?;
    let out = wire::Fk::new(&robot, &q);
    output::emit(cmd.json, &out, |w| {
        let p = out.position_m;
        writeln!(w, "position_m: {:.6} {:.6} {:.6}", p[0], p[1], p[2])?;
        for row in out.rotation {
            writeln!(
                w,
                "rotation:   {:9.6} {:9.6} {:9.6}",
                row[0], row[1], row[2]
            )?;
        }
        let r = out.rpy_deg;
        writeln!(w, "rpy_deg:    {:.3} {:.3} {:.3}", r[0], r[1], r[2])
    })
}

/// `vlink ik`.
pub(crate) fn ik(cmd: IkArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let v = parse::numbers("--target", &cmd.target, &[3, 6])?;
    let locks = parse::locks(&cmd.lock, &robot)?;
    check_locks(&locks)?;
    let seed = match cmd.seed {
        Some(s) => parse::joints_deg("--seed", &s, &robot)?,
        None => robot.mid_limits(),
    };
    let rotation = (v.len() == 6)
        .then(|| pose::from_rpy(v[3].to_radians(), v[4].to_radians(), v[5].to_radians()));
    let require = match (cmd.require, rotation.is_some(), locks.count() > 0) {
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
    let axis_tolerance = number("--axis-tolerance-deg", &cmd.axis_tolerance_deg)?;
    if !(0.0..=90.0).contains(&axis_tolerance) {
        return Err(
            format!("--axis-tolerance-deg: must be in [0, 90], got {axis_tolerance}").into(),
        );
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
    output::emit(cmd.json, &out, |w| {
        let q: Vec<String> = out.q_deg.iter().map(|a| format!("{a:.3}")).collect();
        writeln!(w, "status: {}", out.status)?;
        writeln!(w, "q_deg: {}", q.join(","))?;
        writeln!(w, "position_error_mm: {:.4}", out.position_error_mm)?;
        if let (Some(a), Some(o)) = (out.axis_error_deg, out.orientation_error_deg) {
            writeln!(w, "axis_error_deg: {a:.4}\norientation_error_deg: {o:.4}")?;
        }
        if let Some(r) = &out.reason {
            writeln!(w, "reason: {r}")?;
        }
        Ok(())
    })
}

/// `vlink plan`.
pub(crate) fn plan(cmd: PlanCmdArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let task = match (cmd.pick, cmd.place, cmd.to) {
        (Some(p), Some(q), None) => Task::PickAndPlace {
            pick_m: parse::point_m("--pick", &p)?,
            place_m: parse::point_m("--place", &q)?,
        },
        (None, None, Some(t)) => Task::PointToPoint {
            target_m: parse::point_m("--to", &t)?,
        },
        _ => return Err("give --pick and --place, or --to".to_string().into()),
    };
    let start = match cmd.start {
        Some(s) => parse::joints_deg("--start", &s, &robot)?,
        None => robot.home,
    };
    let locks = parse::locks(&cmd.lock, &robot)?;
    check_locks(&locks)?;
    let opts = plan_options(&cmd.plan)?;
    let (c, offer) = plan::compare_with_offer(&robot, &start, &task, &locks, &opts)
        .map_err(|e| e.to_string())?;
    let out = wire::Comparison::new(&robot, &task, &c, offer.as_ref(), opts.speed_scale);
    output::emit(cmd.json, &out, |w| {
        write_comparison(w, &robot, &task, &locks, &c)?;
        if let Some(o) = &out.offer {
            writeln!(w, "offer: {}", o.detail)?;
        }
        Ok(())
    })
}

/// `vlink sweep`.
pub(crate) fn sweep(cmd: SweepArgs) -> Result<(), Failure> {
    let robot = cmd.arm.robot()?;
    let joints = parse::joint_list("--joints", &cmd.joints)?;
    let angles: Vec<f64> = parse::numbers("--angles", &cmd.angles, &[])?
        .iter()
        .map(|a| a.to_radians())
        .collect();
    let opts = plan_options(&cmd.plan)?;
    let cells = scenario::sweep(&robot, &joints, &angles, &opts);
    let out = wire::Sweep {
        cells: cells.iter().map(wire::CellOut::from).collect(),
    };
    output::emit(cmd.json, &out, |w| write_sweep(w, &out, &joints, &angles))
}

/// `vlink urdf`.
pub(crate) fn urdf(arm: ArmArgs) -> Result<(), Failure> {
    let robot = arm.robot()?;
    output::text(|w| write!(w, "{}", urdf::to_urdf(&robot)))
}

/// `vlink demo`.
pub(crate) fn demo() -> Result<(), Failure> {
    let robot = vlink_engine::arms::jaco2();
    let task = Task::PickAndPlace {
        pick_m: scenario::POINT_A,
        place_m: scenario::POINT_C,
    };
    let opts = PlanOptions::default();
    for (joint, angle) in [(3, 50.0), (4, 30.0)] {
        let locks = Locks::one(&robot, joint, f64::to_radians(angle)).map_err(|e| e.to_string())?;
        let c =
            plan::compare(&robot, &robot.home, &task, &locks, &opts).map_err(|e| e.to_string())?;
        output::text(|w| {
            write_comparison(w, &robot, &task, &locks, &c)?;
            writeln!(w)
        })?;
    }
    let angles = scenario::TABLE2_ANGLES_DEG.map(f64::to_radians);
    let joints = [1, 2, 3, 4, 5, 6];
    let cells = scenario::sweep(&robot, &joints, &angles, &opts);
    let out = wire::Sweep {
        cells: cells.iter().map(wire::CellOut::from).collect(),
    };
    output::text(|w| write_sweep(w, &out, &joints, &angles))
}

fn write_comparison(
    w: &mut Out,
    robot: &Robot,
    task: &Task,
    locks: &Locks,
    c: &plan::PlanComparison,
) -> io::Result<()> {
    let fault = if locks.count() > 0 {
        locks.describe()
    } else {
        "no joint locked".to_string()
    };
    match task {
        Task::PickAndPlace {
            pick_m: a,
            place_m: b,
        } => writeln!(
            w,
            "{}: pick at ({:.3}, {:.3}, {:.3}) m, place at ({:.3}, {:.3}, {:.3}) m, {fault}",
            robot.name, a.x, a.y, a.z, b.x, b.y, b.z
        )?,
        Task::PointToPoint { target_m: t } => writeln!(
            w,
            "{}: move to ({:.3}, {:.3}, {:.3}) m, {fault}",
            robot.name, t.x, t.y, t.z
        )?,
    }
    writeln!(
        w,
        "{:<10} {:<5} {:>14} {:>13} {:>22} {:>9} {:>10}",
        "plan", "", "task error mm", "axis err deg", "roll/pitch/yaw dev deg", "secs", "waypoints"
    )?;
    for (name, p) in [
        ("healthy", &c.healthy),
        ("unadapted", &c.unadapted),
        ("adapted", &c.adapted),
    ] {
        let r = &p.report;
        let d = r.max_rpy_deviation_rad.map(f64::to_degrees);
        writeln!(
            w,
            "{:<10} {:<5} {:>14.2} {:>13.2} {:>22} {:>9.1} {:>10}",
            name,
            if r.ok { "PASS" } else { "FAIL" },
            r.task_position_error_m * 1e3,
            r.max_axis_error_rad.to_degrees(),
            format!("{:.1}/{:.1}/{:.1}", d[0], d[1], d[2]),
            r.duration_secs,
            p.waypoints.len()
        )?;
        for reason in &r.reasons {
            writeln!(w, "    - {reason}")?;
        }
        for note in &r.notes {
            writeln!(w, "    note: {note}")?;
        }
    }
    Ok(())
}

fn write_sweep(w: &mut Out, out: &wire::Sweep, joints: &[usize], angles: &[f64]) -> io::Result<()> {
    writeln!(w, "Table II sweep: pick at A, place at C from home, one joint locked (ours / paper's; . = not in the paper)")?;
    let mut header = format!("{:>8}", "angle");
    for j in joints {
        header += &format!(" {:>13}", format!("joint {j}"));
    }
    writeln!(w, "{header}")?;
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
        writeln!(w, "{line}")?;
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
        writeln!(
            w,
            "agreement with the paper's Table II: {agree} of {compared} cells"
        )?;
    }
    writeln!(w, "reasons:")?;
    for c in out.cells.iter().filter(|c| !c.success) {
        writeln!(
            w,
            "  joint {} at {:.0} deg: {}",
            c.joint, c.angle_deg, c.reason
        )?;
    }
    Ok(())
}
