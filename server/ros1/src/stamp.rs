//! ROS 1 time and duration <-> Rust's `SystemTime` and seconds.
//!
//! ROS 1 `time` is seconds and nanoseconds since the Unix epoch on the publisher's wall clock
//! (no simulated time here); `duration` is signed seconds and nanoseconds.

use roslibrust::codegen::integral_types::{Duration as RosDuration, Time as RosTime};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The ROS 1 stamp of a wall-clock instant (zero before 1970 or past 2038's i32 seconds).
pub fn ros_time(at: SystemTime) -> RosTime {
    let since = at.duration_since(UNIX_EPOCH).unwrap_or_default();
    match i32::try_from(since.as_secs()) {
        Ok(secs) => RosTime {
            secs,
            nsecs: since.subsec_nanos() as i32,
        },
        Err(_) => RosTime::default(),
    }
}

/// The wall-clock instant of a ROS 1 stamp; a negative stamp (invalid) reads as the epoch.
pub fn system_time(stamp: &RosTime) -> SystemTime {
    if stamp.secs < 0 || stamp.nsecs < 0 {
        return UNIX_EPOCH;
    }
    UNIX_EPOCH + Duration::new(stamp.secs as u64, 0) + Duration::from_nanos(stamp.nsecs as u64)
}

/// A ROS 1 duration of `seconds` (finite; rounded to the nanosecond).
pub fn ros_duration(seconds: f64) -> RosDuration {
    let total_ns = (seconds * 1e9).round();
    let total_ns = total_ns.clamp(i64::MIN as f64, i64::MAX as f64) as i64;
    let sec = total_ns.div_euclid(1_000_000_000);
    let nsec = total_ns.rem_euclid(1_000_000_000);
    RosDuration {
        sec: sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
        nsec: nsec as i32,
    }
}

/// A ROS 1 duration in seconds.
#[cfg(test)]
pub fn duration_s(d: &RosDuration) -> f64 {
    d.sec as f64 + d.nsec as f64 * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_round_trip_to_the_nanosecond() {
        for s in [0.0, 0.1, 1.5, 2.999_999_999_6, 12.25, -0.25] {
            let d = ros_duration(s);
            assert!((0..1_000_000_000).contains(&d.nsec), "{s}: nsec {}", d.nsec);
            assert!((duration_s(&d) - s).abs() < 1e-9, "{s} -> {d:?}");
        }
        // 2.9999999996 s rounds up to 3 s exactly, not to 2 s + 1e9 ns.
        let d = ros_duration(2.999_999_999_6);
        assert_eq!((d.sec, d.nsec), (3, 0));
    }

    #[test]
    fn stamps_round_trip() {
        let now = SystemTime::now();
        let back = system_time(&ros_time(now));
        let diff = now.duration_since(back).unwrap_or_else(|e| e.duration());
        assert!(diff < Duration::from_nanos(1), "{diff:?}");
        assert_eq!(system_time(&RosTime { secs: -1, nsecs: 0 }), UNIX_EPOCH);
    }
}
