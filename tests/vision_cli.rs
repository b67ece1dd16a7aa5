//! Black-box tests of the vision commands: simulate a cell, calibrate, recover, and check the
//! answers against the simulation's truth.json (which no vlink command reads).

use serde_json::Value;
use std::path::{Path, PathBuf};

mod common;
use common::{assert_refused, f, json, vlink};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vlink-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn testdata(file: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/testdata/dt-apriltags")
        .join(file)
        .to_string_lossy()
        .into()
}

#[test]
fn simulate_calibrate_recover_matches_the_truth() {
    let out = scratch("run");
    let o = out.to_string_lossy().to_string();
    let s = vlink(&[
        "simulate", "--joint", "3", "--angle", "50", "--frames", "24", "--seed", "5", &o,
    ]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    for f in [
        "calibration/camera.yaml",
        "calibration/tag.json",
        "calibration/samples.jsonl",
        "recovery/samples.jsonl",
        "truth.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let lines = std::fs::read_to_string(out.join("recovery/samples.jsonl")).expect("samples");
    assert_eq!(lines.lines().count(), 24);
    let first: Value =
        serde_json::from_str(lines.lines().next().expect("a line")).expect("json line");
    assert!(first["image"]
        .as_str()
        .expect("image")
        .starts_with("frames/"));
    assert_eq!(first["q_deg"].as_array().expect("q").len(), 6);

    let cal = json(&["calibrate", &format!("{o}/calibration"), "--json"]);
    assert!(f(&cal["residuals"]["rms_px"]) < 0.5, "{cal}");
    assert_eq!(cal["methods"].as_array().expect("methods").len(), 7);
    let he: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("calibration/handeye.json")).expect("handeye.json"),
    )
    .expect("json");
    assert_eq!(he["base_from_camera"].as_array().expect("4x4").len(), 4);

    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("truth.json")).expect("truth"))
            .expect("json");
    let true_cam = &truth["base_from_camera"];
    let d: f64 = (0..3)
        .map(|i| (f(&he["base_from_camera"][i][3]) - f(&true_cam[i][3])).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(d < 3e-3, "camera {} mm from the truth", d * 1e3);

    let r = json(&["recover", &format!("{o}/recovery"), "--json"]);
    assert_eq!(r["status"], "ok", "{r}");
    assert_eq!(r["joint"], 3, "found without being told: {r}");
    let true_angle = f(&truth["fault"]["joints"][0]["angle_deg"]);
    let err = (f(&r["angle_deg"]) - true_angle).abs();
    assert!(err < 0.15, "recovered {} vs {true_angle}", r["angle_deg"]);
    assert!(f(&r["ci95_deg"]) > 0.0 && f(&r["ci95_deg"]) < 0.5);
    assert!(r["frames_used"].as_u64().expect("n") >= 20);
    let ranking = r["ranking"].as_array().expect("ranking");
    assert_eq!(ranking.len(), 6);
    assert_eq!(ranking[0]["joint"], 3);
    assert!(f(&ranking[1]["score"]) > f(&ranking[0]["score"]));
    // The same with the joint named and the calibration passed explicitly.
    let named = json(&[
        "recover",
        &format!("{o}/recovery"),
        "--joint",
        "3",
        "--handeye",
        &format!("{o}/calibration/handeye.json"),
        "--json",
    ]);
    assert!((f(&named["angle_deg"]) - f(&r["angle_deg"])).abs() < 1e-9);
    // A second run into the same directory is refused; nothing is overwritten.
    assert_refused(
        &["simulate", "--joint", "3", "--angle", "50", &o],
        "already holds",
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_tag_cube_round_trips_through_the_bundle() {
    let out = scratch("cube");
    let o = out.to_string_lossy().to_string();
    let s = vlink(&[
        "simulate", "--joint", "5", "--angle", "100", "--frames", "16", "--cube", &o,
    ]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    let tag: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("recovery/tag.json")).expect("tag.json"),
    )
    .expect("json");
    assert_eq!(tag["cube"].as_array().expect("cube").len(), 4);
    json(&["calibrate", &format!("{o}/calibration"), "--json"]);
    let r = json(&[
        "recover",
        &format!("{o}/recovery"),
        "--joint",
        "5",
        "--json",
    ]);
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("truth.json")).expect("truth"))
            .expect("json");
    let err = (f(&r["angle_deg"]) - f(&truth["fault"]["joints"][0]["angle_deg"])).abs();
    assert!(err < 0.15, "{r}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn detect_reports_tags_and_poses_of_real_photos() {
    let v = json(&["detect", &testdata("test_image_rotation_50.png"), "--json"]);
    let d = &v["images"][0]["detections"];
    assert_eq!(d.as_array().expect("detections").len(), 1);
    assert_eq!(d[0]["id"], 76);
    assert_eq!(d[0]["family"], "tag36h11");
    assert_eq!(d[0]["corners_px"].as_array().expect("corners").len(), 4);
    assert!(
        d[0]["camera_from_tag"].is_null(),
        "no pose without a camera"
    );
    // With a camera and the tag size, the pose: the tag about 0.3 m away.
    let cam = scratch("cam");
    std::fs::create_dir_all(&cam).expect("dir");
    let yaml = "image_width: 1056\nimage_height: 792\ncamera_matrix: {rows: 3, cols: 3, data: [329.8729619143081, 0, 528, 0, 332.94611303946357, 396, 0, 0, 1]}\ndistortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n";
    std::fs::write(cam.join("camera.yaml"), yaml).expect("write");
    let c = cam.join("camera.yaml").to_string_lossy().to_string();
    let v = json(&[
        "detect",
        &testdata("test_image_rotation_50.png"),
        "--camera",
        &c,
        "--tag-size",
        "0.065",
        "--json",
    ]);
    let t = &v["images"][0]["detections"][0]["camera_from_tag"];
    let dist = (0..3).map(|i| f(&t[i][3]).powi(2)).sum::<f64>().sqrt();
    assert!((0.2..0.45).contains(&dist), "{dist}");
    // Several photos at once, several tags in one.
    let v = json(&[
        "detect",
        &testdata("test_image.png"),
        &testdata("test_image_multiple_01.png"),
        "--json",
    ]);
    assert_eq!(v["images"].as_array().expect("images").len(), 2);
    assert!(v["images"][1]["detections"].as_array().expect("d").len() >= 2);
    let _ = std::fs::remove_dir_all(&cam);
}

#[test]
fn bad_vision_input_is_refused_in_one_line() {
    assert_refused(&["detect", "/nonexistent.png"], "no such file");
    assert_refused(
        &["detect", &testdata("test_image.png"), "--family", "qr"],
        "unknown tag family",
    );
    assert_refused(
        &["detect", &testdata("test_image.png"), "--tag-size", "0.03"],
        "go together",
    );
    assert_refused(
        &["calibrate", "/nonexistent-bundle"],
        "no such bundle directory or MCAP recording",
    );
    assert_refused(
        &["recover", "/nonexistent-bundle"],
        "no such bundle directory or MCAP recording",
    );
    let bad = scratch("bad");
    std::fs::create_dir_all(&bad).expect("dir");
    let b = bad.to_string_lossy().to_string();
    assert_refused(&["calibrate", &b], "camera.yaml");
    std::fs::write(bad.join("camera.yaml"), "image_width: 640\n").expect("write");
    assert_refused(&["calibrate", &b], "not camera_info YAML");
    assert_refused(
        &[
            "simulate",
            "--joint",
            "7",
            "--angle",
            "50",
            &format!("{b}/x"),
        ],
        "unknown joint 7",
    );
    assert_refused(
        &[
            "simulate",
            "--joint",
            "2",
            "--angle",
            "20",
            &format!("{b}/x"),
        ],
        "outside its limits",
    );
    assert_refused(&["simulate", "--joint", "3", &format!("{b}/x")], "--angle");
    assert_refused(&["calibrate", &b, "--method", "magic"], "camera.yaml");
    let _ = std::fs::remove_dir_all(&bad);
}

/// `vlink export`: a recovery bundle to MCAP and back; `vlink recover` and `vlink calibrate` read
/// the MCAP recordings as they read the bundles; nothing is overwritten, junk is refused by name.
#[test]
fn export_round_trips_a_bundle_through_mcap_and_recover_reads_either() {
    let out = scratch("mcap");
    let o = out.to_string_lossy().to_string();
    let s = vlink(&[
        "simulate", "--joint", "3", "--angle", "50", "--frames", "12", "--seed", "7", &o,
    ]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    // The calibration from its MCAP recording (written beside it) is the bundle's.
    let cal_mcap = format!("{o}/calibration.mcap");
    let e = json(&["export", &format!("{o}/calibration"), &cal_mcap, "--json"]);
    assert_eq!(
        (e["format"].as_str(), e["frames"].as_u64()),
        (Some("mcap"), Some(25)),
        "{e}"
    );
    assert_eq!(e["with_calibration"], false, "{e}");
    let from_mcap = json(&["calibrate", &cal_mcap, "--json"]);
    assert!(out.join("calibration.handeye.json").is_file());
    let from_bundle = json(&["calibrate", &format!("{o}/calibration"), "--json"]);
    assert_eq!(from_mcap["residuals"], from_bundle["residuals"]);
    let he = format!("{o}/calibration/handeye.json");
    // The recovery: bundle -> MCAP (with the calibration inside) -> bundle.
    let rec_mcap = format!("{o}/recovery.mcap");
    let e = json(&[
        "export",
        &format!("{o}/recovery"),
        &rec_mcap,
        "--handeye",
        &he,
        "--json",
    ]);
    assert_eq!(e["frames"], 12, "{e}");
    assert_eq!(e["with_calibration"], true, "{e}");
    let back = format!("{o}/back");
    let b = json(&["export", &rec_mcap, &back, "--json"]);
    assert_eq!(
        (b["format"].as_str(), b["frames"].as_u64()),
        (Some("bundle"), Some(12)),
        "{b}"
    );
    assert_eq!(b["with_calibration"], true, "{b}");
    let r_bundle = json(&[
        "recover",
        &format!("{o}/recovery"),
        "--joint",
        "3",
        "--handeye",
        &he,
        "--json",
    ]);
    let r_mcap = json(&["recover", &rec_mcap, "--joint", "3", "--json"]);
    let r_back = json(&["recover", &back, "--joint", "3", "--json"]);
    assert_eq!(
        r_mcap["angle_deg"], r_bundle["angle_deg"],
        "{r_mcap} vs {r_bundle}"
    );
    assert_eq!(r_back["angle_deg"], r_bundle["angle_deg"]);
    assert!((f(&r_mcap["angle_deg"]) - 50.0).abs() < 0.15, "{r_mcap}");
    // Nothing is overwritten; a wrong name, junk and a missing file are refused in one line.
    assert_refused(
        &["export", &format!("{o}/recovery"), &rec_mcap],
        "already exists",
    );
    assert_refused(&["export", &rec_mcap, &back], "already holds a bundle");
    assert_refused(
        &["export", &format!("{o}/recovery"), &format!("{o}/x.tar")],
        "ends in .mcap",
    );
    let junk = format!("{o}/junk.mcap");
    std::fs::write(&junk, b"not mcap").expect("junk");
    assert_refused(&["recover", &junk], "junk.mcap");
    assert!(!out.join("junk-bundle").exists());
    assert_refused(&["export", &junk, &format!("{o}/junk-bundle")], "junk.mcap");
    assert!(
        !out.join("junk-bundle").exists(),
        "a half-made bundle was left"
    );
    assert_refused(
        &["recover", &format!("{o}/nowhere.mcap")],
        "no such bundle directory or MCAP recording",
    );
    let _ = std::fs::remove_dir_all(&out);
}
