//! Parsing of the command line's numbers: comma lists, joint locks, arm choice. Every error
//! names the flag and the problem in one line.

use vlink_engine::robot::{Joints, N_JOINTS};
use vlink_engine::{arms, urdf, Locks, Robot};

/// Parses `a,b,c` into exactly `n` finite numbers (`n` = 0: any count >= 1).
pub(crate) fn numbers(flag: &str, text: &str, counts: &[usize]) -> Result<Vec<f64>, String> {
    let mut out = Vec::new();
    for (i, part) in text.split(',').enumerate() {
        let part = part.trim();
        let v: f64 = part
            .parse()
            .map_err(|_| format!("{flag}: value {} '{part}' is not a number", i + 1))?;
        if !v.is_finite() {
            return Err(format!(
                "{flag}: value {} '{part}' is not a finite number",
                i + 1
            ));
        }
        out.push(v);
    }
    if !counts.is_empty() && !counts.contains(&out.len()) {
        let want: Vec<String> = counts.iter().map(|c| c.to_string()).collect();
        return Err(format!(
            "{flag}: expected {} comma-separated numbers, got {}",
            want.join(" or "),
            out.len()
        ));
    }
    Ok(out)
}

/// One finite number.
pub(crate) fn number(flag: &str, text: &str) -> Result<f64, String> {
    Ok(numbers(flag, text, &[1])?[0])
}

/// Six actuator angles in degrees -> radians, checked against the robot's limits.
pub(crate) fn joints_deg(flag: &str, text: &str, robot: &Robot) -> Result<Joints, String> {
    let v = numbers(flag, text, &[N_JOINTS])?;
    let q: Joints = std::array::from_fn(|i| v[i].to_radians());
    robot.check_joints(&q).map_err(|e| format!("{flag}: {e}"))?;
    Ok(q)
}

/// A point `x,y,z` in metres.
pub(crate) fn point_m(flag: &str, text: &str) -> Result<nalgebra::Vector3<f64>, String> {
    let v = numbers(flag, text, &[3])?;
    Ok(nalgebra::Vector3::new(v[0], v[1], v[2]))
}

/// `--lock J=DEG` flags into locks, checked against the robot.
pub(crate) fn locks(flags: &[String], robot: &Robot) -> Result<Locks, String> {
    let mut locks = Locks::none();
    for f in flags {
        let (j, a) = f
            .split_once('=')
            .ok_or_else(|| format!("--lock: expected JOINT=DEGREES such as 3=50, got '{f}'"))?;
        let joint: i64 = j
            .trim()
            .parse()
            .map_err(|_| format!("--lock: joint '{}' is not a whole number", j.trim()))?;
        if !(1..=N_JOINTS as i64).contains(&joint) {
            return Err(format!(
                "--lock: unknown joint {joint}: joints are numbered 1 to {N_JOINTS}"
            ));
        }
        let angle = numbers("--lock", a, &[1])?[0];
        if locks.is_locked(joint as usize - 1) {
            return Err(format!("--lock: joint {joint} is given twice"));
        }
        locks = locks
            .with(robot, joint as usize, angle.to_radians())
            .map_err(|e| format!("--lock: {e}"))?;
    }
    Ok(locks)
}

/// A list of joint numbers such as `1,3,5`.
pub(crate) fn joint_list(flag: &str, text: &str) -> Result<Vec<usize>, String> {
    let mut out = Vec::new();
    for part in text.split(',') {
        let j: i64 = part
            .trim()
            .parse()
            .map_err(|_| format!("{flag}: '{}' is not a joint number", part.trim()))?;
        if !(1..=N_JOINTS as i64).contains(&j) {
            return Err(format!(
                "{flag}: unknown joint {j}: joints are numbered 1 to {N_JOINTS}"
            ));
        }
        out.push(j as usize);
    }
    Ok(out)
}

/// The robot: a built-in arm by name, or a URDF file.
pub(crate) fn robot(arm: &str, urdf_path: Option<&std::path::Path>) -> Result<Robot, String> {
    if let Some(path) = urdf_path {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("--urdf: cannot read {}: {e}", path.display()))?;
        return urdf::from_urdf(&text).map_err(|e| format!("--urdf {}: {e}", path.display()));
    }
    arms::by_name(arm).ok_or_else(|| {
        format!(
            "--arm: unknown arm '{arm}'; built in: {}",
            arms::NAMES.join(", ")
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_name_the_problem() {
        assert_eq!(
            numbers("--x", "1, 2,3", &[3]).expect("ok"),
            vec![1.0, 2.0, 3.0]
        );
        assert!(numbers("--x", "1,2", &[3])
            .unwrap_err()
            .contains("expected 3"));
        assert!(numbers("--x", "1,nan,3", &[3])
            .unwrap_err()
            .contains("not a finite number"));
        assert!(numbers("--x", "1,abc,3", &[3])
            .unwrap_err()
            .contains("'abc' is not a number"));
        assert!(numbers("--x", "1,inf,3", &[3])
            .unwrap_err()
            .contains("value 2"));
    }

    #[test]
    fn locks_are_checked() {
        let robot = arms::jaco2();
        let l = locks(&["3=50".into()], &robot).expect("ok");
        assert!(l.is_locked(2));
        assert!(locks(&["7=50".into()], &robot)
            .unwrap_err()
            .contains("unknown joint 7"));
        assert!(locks(&["2=10".into()], &robot)
            .unwrap_err()
            .contains("outside its limits"));
        assert!(locks(&["3".into()], &robot)
            .unwrap_err()
            .contains("JOINT=DEGREES"));
        assert!(locks(&["3=50".into(), "3=60".into()], &robot)
            .unwrap_err()
            .contains("twice"));
    }
}
