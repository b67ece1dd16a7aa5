use vlink_vision::*;
fn main() {
    let robot = vlink_engine::arms::jaco2();
    let cell = sim::SimCell::new(robot.clone(), sim::SimConfig::default()).unwrap();
    let det = detect::TagDetector::spawn(&detect::DetectorConfig::default()).unwrap();
    let (cal, acc) = evaluate::calibrate_cell(&cell, &det, 15, 7, true).unwrap();
    println!("cal {} acc cam {:.2} mm {:.3} deg tag {:.2} mm {:.3} deg", cal.chosen, acc.camera_m*1e3, acc.camera_rad.to_degrees(), acc.tag_m*1e3, acc.tag_rad.to_degrees());
    let mut errs = Vec::new();
    for j in 0..6 {
        for (i, a) in evaluate::trial_angles(&cell, j, 7).into_iter().enumerate() {
            let t = evaluate::trial(&cell, &det, &cal, j, a, 30, 100 + (j * 10 + i) as u64).unwrap();
            println!("j{} {:7.2} est {:8.3} err {:7.4} ci {:6.4} used {:2} first {} vl {:8.3} {:.3}s {:?}", j+1, a.to_degrees(), t.estimate.to_degrees(), t.error().to_degrees(), t.ci95.to_degrees(), t.frames_used, t.ranked_first, t.virtual_link_mean.to_degrees(), t.secs, t.failure);
            if t.failure.is_none() { errs.push(t.error().to_degrees()); }
        }
    }
    errs.sort_by(f64::total_cmp);
    println!("n {} median {:.4} p95 {:.4}", errs.len(), errs[errs.len()/2], errs[(errs.len()*95/100).min(errs.len()-1)]);
}
