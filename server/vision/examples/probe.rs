use vlink_engine::rng::SplitMix64;
use vlink_vision::*;
fn main() {
    let robot = vlink_engine::arms::jaco2();
    let cell = sim::SimCell::new(robot.clone(), sim::SimConfig::default()).unwrap();
    let mut rng = SplitMix64::new(3);
    let q = robot.home;
    let t = std::time::Instant::now();
    let img = cell.render(&q, &mut rng);
    println!("render {:?}", t.elapsed());
    img.write_png(std::path::Path::new("/tmp/sim.png")).unwrap();
    let det = detect::TagDetector::spawn(&detect::DetectorConfig::default()).unwrap();
    let t = std::time::Instant::now();
    let d = det.detect(&img).unwrap();
    println!("detect {:?} {:?}", t.elapsed(), d);
    let truth = cell.truth();
    let ct = cell.true_camera_from_tag(&q);
    println!("true ct {:?}", ct.translation.vector);
    println!(
        "true proj {:?}",
        vlink_engine::camera::project_tag(&truth.intrinsics, &ct, 0.03)
    );
    if let Some(d0) = d.first() {
        let p = pose::solve(&truth.intrinsics, &d0.corners_opencv(), 0.03).unwrap();
        println!(
            "pnp {:?} err {} mm rot {} deg reproj {}",
            p.camera_from_tag.translation.vector,
            (p.camera_from_tag.translation.vector - ct.translation.vector).norm() * 1e3,
            p.camera_from_tag
                .rotation
                .angle_to(&ct.rotation)
                .to_degrees(),
            p.reprojection_px
        );
    }
}
