//! The detector and PnP on real photographs of tag36h11 tags (../shared/testdata/dt-apriltags).

use nalgebra::Vector3;
use std::path::PathBuf;
use vlink_engine::camera::Intrinsics;
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::image::GrayImage;
use vlink_vision::pose;

fn testdata() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/testdata/dt-apriltags")
}

fn detector() -> TagDetector {
    TagDetector::spawn(&DetectorConfig::default()).expect("detector")
}

#[test]
fn every_photo_has_its_tags_found() {
    let det = detector();
    let mut files: Vec<PathBuf> = std::fs::read_dir(testdata())
        .expect("testdata is there")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    files.sort();
    assert!(files.len() >= 26, "{} photos", files.len());
    for f in &files {
        let image = GrayImage::read(f).expect("readable");
        let found = det.detect(&image).expect("detects");
        assert!(!found.is_empty(), "{}: no tag", f.display());
        for d in &found {
            assert!(d.id < 587, "tag36h11 ids are below 587");
            assert_eq!(
                d.hamming,
                0,
                "{}: clean photos decode without corrections",
                f.display()
            );
            assert!(
                d.decision_margin > 20.0,
                "{}: margin {}",
                f.display(),
                d.decision_margin
            );
        }
        let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with("test_image_rotation") {
            assert_eq!(found.len(), 1, "{name}");
            assert_eq!(found[0].id, 76, "{name}: the rotation set shows tag 76");
        }
    }
}

#[test]
fn rotation_set_yaw_against_nominal() {
    // test_info.yaml: K and a 0.065 m tag, turned about its own vertical axis by the angle in
    // each photo's name, facing the camera at 0. The yaw is the horizontal angle between the
    // tag's outward normal and its line of sight to the camera. Measured: within 2 deg of the
    // nominal angle for every photo turned 30 deg or more; near-frontal photos are within 3 deg
    // (one photo's PnP leaves a near-frontal tag's rotation uncertain by a few degrees: the
    // stack notes measure 3-10 deg for a 3 cm tag, these 6.5 cm ones do better).
    let k = Intrinsics::pinhole(
        1056,
        792,
        329.8729619143081,
        332.94611303946357,
        528.0,
        396.0,
    );
    let det = detector();
    for deg in [
        -70i32, -60, -50, -40, -30, -20, -10, 0, 10, 20, 30, 40, 50, 60, 70,
    ] {
        let image = GrayImage::read(&testdata().join(format!("test_image_rotation_{deg}.png")))
            .expect("photo");
        let d = det
            .detect(&image)
            .expect("detects")
            .into_iter()
            .next()
            .expect("one tag");
        let p = pose::solve(&k, &d.corners_opencv(), 0.065).expect("pose");
        assert!(
            p.reprojection_px < 2.0,
            "{deg}: reprojection {:.2} px",
            p.reprojection_px
        );
        let t = p.camera_from_tag;
        let n = t.rotation * -Vector3::z();
        let l = -t.translation.vector.normalize();
        // The rig turns the other way round from the camera's y-down frame: its yaw is minus ours.
        let yaw = -vlink_engine::robot::wrap_pi(n.x.atan2(n.z) - l.x.atan2(l.z)).to_degrees();
        let tolerance = if deg.abs() >= 30 { 2.0 } else { 3.0 };
        assert!(
            (yaw - deg as f64).abs() < tolerance,
            "{deg} deg: measured {yaw:.2} (tolerance {tolerance})"
        );
    }
}
