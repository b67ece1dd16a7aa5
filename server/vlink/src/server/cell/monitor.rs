//! The execution watch of a real arm: each joint state the driver sends is compared with the
//! plan's timed waypoints. A joint too far from where the plan has it, or joint states that stop
//! coming, stop the arm (the driver's own controller tracks the plan open-loop: it does not).
//!
//! A driver lags its reference, so a reading is compared with the plan over a window of time
//! around its own: the smallest distance, joint by joint, from the plan's positions between
//! `lag_secs` before and `lead_secs` after the reading's time.

use vlink_engine::robot::{nearest_turn, Joints, N_JOINTS};

/// What the watch allows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    /// The largest distance of a joint from the plan, rad.
    pub deviation_rad: f64,
    /// How far behind the plan a reading may be, s.
    pub lag_secs: f64,
    /// And ahead of it, s.
    pub lead_secs: f64,
    /// Joint states may stop coming for at most this long, s (three of the driver's periods).
    pub silence_secs: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Self {
            deviation_rad: 2f64.to_radians(),
            // A driver that replays a plan open-loop from a queue falls behind it in time (a
            // loaded driver PC more so): what is watched is the distance from the path, with
            // the plan up to 2 s ahead of the arm.
            lag_secs: 2.0,
            lead_secs: 0.2,
            silence_secs: 0.3,
        }
    }
}

/// Why the watch stopped a plan.
#[derive(Debug, Clone, PartialEq)]
pub enum Breach {
    /// Joint `joint` (0-based) was `deviation_rad` from the plan at `t_secs` of it.
    Deviation {
        joint: usize,
        deviation_rad: f64,
        t_secs: f64,
    },
    /// No joint state for `for_secs`.
    Silence { for_secs: f64 },
}

impl std::fmt::Display for Breach {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Breach::Deviation {
                joint,
                deviation_rad,
                t_secs,
            } => write!(
                f,
                "joint {} was {:.1} deg from the plan at {:.1} s (more than the {:.1} deg allowed): the arm was stopped",
                joint + 1,
                deviation_rad.to_degrees(),
                t_secs,
                Tolerance::default().deviation_rad.to_degrees()
            ),
            Breach::Silence { for_secs } => write!(
                f,
                "no joint state from the driver for {for_secs:.2} s: the arm was stopped"
            ),
        }
    }
}

/// The plan's position at time `t` (s from its start), interpolated; clamped to its ends.
pub fn reference_at(times: &[f64], qs: &[Joints], t: f64) -> Option<Joints> {
    let (first, last) = (qs.first()?, qs.last()?);
    let k = times.partition_point(|&x| x <= t);
    Some(if k == 0 {
        *first
    } else if k >= qs.len() {
        *last
    } else {
        let f = (t - times[k - 1]) / (times[k] - times[k - 1]).max(1e-9);
        std::array::from_fn(|i| qs[k - 1][i] + f * (qs[k][i] - qs[k - 1][i]))
    })
}

/// The largest joint's distance from the plan, over the window around `t`, of `reading` (rad,
/// continuous joints on the nearest turn): `(joint, distance)`.
pub fn deviation(
    times: &[f64],
    qs: &[Joints],
    t: f64,
    reading: &Joints,
    tol: &Tolerance,
) -> (usize, f64) {
    let mut best = [f64::INFINITY; N_JOINTS];
    // The path over the window: its two ends and the waypoints between (times rise: found by
    // bisection, not by a scan of a plan of thousands of waypoints at every joint state).
    let (lo, hi) = (t - tol.lag_secs, t + tol.lead_secs);
    let (first, last) = (
        times.partition_point(|&x| x < lo),
        times.partition_point(|&x| x <= hi),
    );
    let mut path: Vec<Joints> = Vec::with_capacity(last.saturating_sub(first) + 2);
    path.extend(reference_at(times, qs, lo));
    path.extend(qs.iter().take(last).skip(first).copied());
    path.extend(reference_at(times, qs, hi));
    // Joint by joint, the distance to the path: between two of its points a joint sweeps the
    // interval between its two values (the path is straight there), so a reading anywhere on a
    // long segment is on the path, however sparse the plan's waypoints.
    let mut probe = |a: &Joints, b: &Joints| {
        for i in 0..N_JOINTS {
            let r = nearest_turn(reading[i], a[i]);
            let (low, high) = (a[i].min(b[i]), a[i].max(b[i]));
            let d = if !r.is_finite() {
                f64::INFINITY
            } else if r < low {
                low - r
            } else if r > high {
                r - high
            } else {
                0.0
            };
            best[i] = best[i].min(d);
        }
    };
    match path.as_slice() {
        [one] => probe(one, one),
        many => {
            for pair in many.windows(2) {
                probe(&pair[0], &pair[1]);
            }
        }
    }
    (0..N_JOINTS)
        .map(|i| (i, best[i]))
        .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a })
}

/// The watch of one execution.
#[derive(Debug, Clone)]
pub struct Watch {
    times: Vec<f64>,
    qs: Vec<Joints>,
    tol: Tolerance,
    /// A joint not watched (0-based): the locked one, whose encoder is dead.
    ignored: Option<usize>,
}

impl Watch {
    pub fn new(times: Vec<f64>, qs: Vec<Joints>, tol: Tolerance) -> Self {
        Self {
            times,
            qs,
            tol,
            ignored: None,
        }
    }

    /// The same watch, not watching joint `joint` (0-based).
    pub fn ignoring(mut self, joint: Option<usize>) -> Self {
        self.ignored = joint;
        self
    }

    /// The plan's position at `t`.
    pub fn reference(&self, t: f64) -> Option<Joints> {
        reference_at(&self.times, &self.qs, t)
    }

    /// A reading at `t` s of the plan: a breach, or none.
    pub fn reading(&self, t: f64, reading: &Joints) -> Option<Breach> {
        let mut reading = *reading;
        if let (Some(j), Some(q)) = (self.ignored, self.reference(t)) {
            reading[j] = q[j];
        }
        let (joint, d) = deviation(&self.times, &self.qs, t, &reading, &self.tol);
        (d > self.tol.deviation_rad || d.is_nan()).then_some(Breach::Deviation {
            joint,
            deviation_rad: d,
            t_secs: t,
        })
    }

    /// `since_secs` without a joint state: a breach, or none.
    pub fn silence(&self, since_secs: f64) -> Option<Breach> {
        (since_secs > self.tol.silence_secs).then_some(Breach::Silence {
            for_secs: since_secs,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Joint 3 from 0 to 1 rad over 10 s, the others still.
    fn watch() -> Watch {
        let times: Vec<f64> = (0..=100).map(|k| k as f64 * 0.1).collect();
        let qs: Vec<Joints> = times
            .iter()
            .map(|t| {
                let mut q = [0.5; N_JOINTS];
                q[2] = t / 10.0;
                q
            })
            .collect();
        Watch::new(times, qs, Tolerance::default())
    }

    #[test]
    fn a_reading_on_the_plan_or_lagging_it_a_little_passes() {
        let w = watch();
        let mut q = [0.5; N_JOINTS];
        q[2] = 0.5;
        assert_eq!(w.reading(5.0, &q), None);
        // 0.4 s behind: within the lag window.
        q[2] = 0.46;
        assert_eq!(w.reading(5.0, &q), None);
        // Continuous joints: a reading a turn away is the same angle.
        q[0] = 0.5 + std::f64::consts::TAU;
        assert_eq!(w.reading(5.0, &q), None);
    }

    #[test]
    fn a_joint_that_does_not_follow_is_a_breach_naming_it() {
        let w = watch();
        // Joint 3 locked at 0.2 while the plan is at 0.5 at 5 s: 0.1 rad behind its window's
        // earliest point (0.3, 2 s earlier).
        let mut q = [0.5; N_JOINTS];
        q[2] = 0.2;
        match w.reading(5.0, &q) {
            Some(Breach::Deviation {
                joint,
                deviation_rad,
                ..
            }) => {
                assert_eq!(joint, 2);
                assert!((deviation_rad - 0.1).abs() < 1e-9, "{deviation_rad}");
            }
            other => panic!("{other:?}"),
        }
        // A joint that should stand still and moves.
        let mut q = [0.5; N_JOINTS];
        q[2] = 0.5;
        q[4] = 0.5 + 3f64.to_radians();
        assert!(matches!(
            w.reading(5.0, &q),
            Some(Breach::Deviation { joint: 4, .. })
        ));
        // The dead joint is not watched.
        let mut dead = [0.5; N_JOINTS];
        dead[2] = 0.5;
        dead[1] = 2.0;
        assert!(w.reading(5.0, &dead).is_some());
        assert_eq!(w.clone().ignoring(Some(1)).reading(5.0, &dead), None);
        // A reading that is not a number is a breach.
        q[4] = f64::NAN;
        assert!(w.reading(5.0, &q).is_some());
        assert!(w
            .reading(5.0, &q)
            .map(|b| b.to_string())
            .unwrap_or_default()
            .contains("joint"));
    }

    #[test]
    fn a_reading_on_a_long_segment_between_sparse_waypoints_is_on_the_path() {
        // Two waypoints 10 s apart (a calibration run's leg): joint 6 sweeps 0 to 1 rad. At
        // 5 s the arm, 1 s behind, reads 0.4: on the path (the old watch probed only the
        // window's ends, 0.3 and 0.52, and called it 0.1 rad off).
        let w = Watch::new(
            vec![0.0, 10.0],
            vec![[0.0; N_JOINTS], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]],
            Tolerance::default(),
        );
        let mut q = [0.0; N_JOINTS];
        q[5] = 0.4;
        assert_eq!(w.reading(5.0, &q), None);
        // Off the path on another joint, or beyond the window on this one, it is a breach.
        q[4] = 0.1;
        assert!(matches!(
            w.reading(5.0, &q),
            Some(Breach::Deviation { joint: 4, .. })
        ));
        q[4] = 0.0;
        q[5] = 0.6;
        match w.reading(5.0, &q) {
            Some(Breach::Deviation {
                joint: 5,
                deviation_rad,
                ..
            }) => assert!((deviation_rad - 0.08).abs() < 1e-9, "{deviation_rad}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn silence_longer_than_three_periods_is_a_breach() {
        let w = watch();
        assert_eq!(w.silence(0.25), None);
        let b = w.silence(0.35).expect("a breach");
        assert!(b.to_string().contains("no joint state"), "{b}");
    }

    #[test]
    fn the_reference_interpolates_and_clamps() {
        let w = watch();
        assert!((w.reference(2.55).expect("q")[2] - 0.255).abs() < 1e-12);
        assert_eq!(w.reference(-1.0).expect("q")[2], 0.0);
        assert!((w.reference(99.0).expect("q")[2] - 1.0).abs() < 1e-12);
        assert_eq!(reference_at(&[], &[], 1.0), None);
    }
}
