use vlink_engine::*;
use vlink_engine::rng::SplitMix64;
use nalgebra::Vector3;
fn main() {
    let robot = arms::jaco2();
    let mut rng = SplitMix64::new(1);
    for lockdeg in [30.0f64, 50.0, 70.0, 90.0] {
    let mut best = (1e9, [0.0;6]);
    for _ in 0..2_000_000 {
        let mut q: [f64;6] = std::array::from_fn(|i| match robot.joints[i].limits { Some((lo,hi)) => rng.range(lo,hi), None => rng.range(-3.2,3.2)});
        q[2] = lockdeg.to_radians();
        let t = robot.fk(&q);
        let a = t.rotation * Vector3::z();
        let ang = vlink_engine::pose::axis_angle_between(&a, &-Vector3::z());
        let d = (t.translation.vector - Vector3::new(0.16,-0.25,0.12)).norm();
        let score = d + ang * 0.1;
        if score < best.0 { best = (score, q); }
    }
    let t = robot.fk(&best.1);
    println!("lock {lockdeg}: best score {} p {:?} axis {:?}", best.0, t.translation.vector, t.rotation*Vector3::z());
    }
}
