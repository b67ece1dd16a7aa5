//! Black-box tests of the `vlink` binary: real processes, real arguments, JSON parsed back.

use serde_json::Value;

mod common;
use common::{assert_refused, f, json, vlink};

fn vec3(v: &Value) -> [f64; 3] {
    [f(&v[0]), f(&v[1]), f(&v[2])]
}

#[test]
fn fk_of_kinova_home_matches_the_published_pose() {
    let v = json(&[
        "fk",
        "--joints",
        "275.29,167.58,57.41,240.82,82.84,75.82",
        "--json",
    ]);
    let p = vec3(&v["position_m"]);
    let expected = [0.2128, -0.2567, 0.5069];
    for i in 0..3 {
        assert!((p[i] - expected[i]).abs() < 1.5e-3, "{p:?}");
    }
    let r0 = vec3(&v["rotation"][0]);
    assert!(
        (r0[0] - 0.4357).abs() < 3e-3 && (r0[2] - 0.8985).abs() < 3e-3,
        "{r0:?}"
    );
}

#[test]
fn ik_round_trips_through_fk() {
    let target = "0.25,-0.30,0.25,180,0,30";
    let v = json(&["ik", "--target", target, "--json"]);
    assert_eq!(v["status"], "ok", "{v}");
    assert!(f(&v["position_error_mm"]) < 0.01);
    let q: Vec<String> = v["q_deg"]
        .as_array()
        .expect("q_deg")
        .iter()
        .map(|a| f(a).to_string())
        .collect();
    let fk = json(&["fk", "--joints", &q.join(","), "--json"]);
    let p = vec3(&fk["position_m"]);
    assert!(
        (p[0] - 0.25).abs() < 1e-5 && (p[1] + 0.30).abs() < 1e-5 && (p[2] - 0.25).abs() < 1e-5,
        "{p:?}"
    );
    // Tool z points down for roll 180.
    let r2 = vec3(&fk["rotation"][2]);
    assert!((r2[2] + 1.0).abs() < 1e-5, "{r2:?}");
}

#[test]
fn ik_with_a_lock_keeps_it_and_reports_the_axis() {
    let v = json(&[
        "ik",
        "--target",
        "0.16,-0.25,0.12,180,0,0",
        "--lock",
        "3=50",
        "--axis-tolerance-deg",
        "5",
        "--json",
    ]);
    assert_eq!(v["status"], "ok", "{v}");
    assert_eq!(v["required"], "axis");
    assert!((f(&v["q_deg"][2]) - 50.0).abs() < 1e-9);
    assert!(f(&v["axis_error_deg"]) < 5.0);
    // Exactly vertical is out of reach there: unreachable, with the reason and the best found.
    let v = json(&[
        "ik",
        "--target",
        "0.16,-0.25,0.12,180,0,0",
        "--lock",
        "3=50",
        "--json",
    ]);
    assert_eq!(v["status"], "unreachable");
    assert!(
        v["reason"]
            .as_str()
            .expect("reason")
            .contains("approach axis"),
        "{v}"
    );
}

#[test]
fn ik_far_target_is_unreachable_with_a_reason() {
    let v = json(&["ik", "--target", "1.5,0,0.3", "--json"]);
    assert_eq!(v["status"], "unreachable");
    assert!(
        v["reason"]
            .as_str()
            .expect("reason")
            .contains("beyond the arm's reach"),
        "{v}"
    );
    assert!(
        v["axis_error_deg"].is_null(),
        "no orientation asked, none reported"
    );
}

#[test]
fn plan_gives_three_plans_with_reports() {
    let v = json(&[
        "plan",
        "--pick",
        "0.16,-0.25,0.02",
        "--place",
        "-0.16,-0.5,0.03",
        "--lock",
        "4=30",
        "--json",
    ]);
    for name in ["healthy", "unadapted", "adapted"] {
        let p = &v[name];
        assert_eq!(p["ok"], p["report"]["ok"]);
        let wps = p["waypoints"].as_array().expect("waypoints");
        assert!(wps.len() > 100, "{name}: {}", wps.len());
        let mut t = -1.0;
        for w in wps {
            assert!(f(&w["t_secs"]) > t || f(&w["t_secs"]) == 0.0 && t < 0.0);
            t = f(&w["t_secs"]);
            assert_eq!(w["q_deg"].as_array().expect("q").len(), 6);
            vec3(&w["tool_position_m"]);
        }
    }
    assert_eq!(v["healthy"]["ok"], true, "{}", v["healthy"]["report"]);
    assert_eq!(v["unadapted"]["ok"], false);
    assert!(f(&v["unadapted"]["report"]["task_position_error_mm"]) > 20.0);
    assert_eq!(v["adapted"]["ok"], true, "{}", v["adapted"]["report"]);
    for w in v["adapted"]["waypoints"].as_array().expect("waypoints") {
        assert!(
            (f(&w["q_deg"][3]) - 30.0).abs() < 1e-9,
            "the locked joint never moves"
        );
    }
    // The grip happens at the pick point.
    let grip = v["adapted"]["waypoints"]
        .as_array()
        .expect("w")
        .iter()
        .find(|w| w["segment"] == "grip")
        .expect("a grip");
    let p = vec3(&grip["tool_position_m"]);
    assert!(
        (p[0] - 0.16).abs() < 1e-3 && (p[1] + 0.25).abs() < 1e-3 && (p[2] - 0.02).abs() < 1e-3,
        "{p:?}"
    );
}

#[test]
fn sweep_reports_cells_with_the_papers_verdict() {
    let v = json(&["sweep", "--joints", "2,6", "--angles", "30,90", "--json"]);
    let cells = v["cells"].as_array().expect("cells");
    assert_eq!(cells.len(), 4);
    assert_eq!(cells[0]["joint"], 2);
    assert_eq!(cells[0]["success"], false);
    assert!(cells[0]["reason"]
        .as_str()
        .expect("r")
        .contains("outside its limits"));
    assert!(
        cells[0]["paper_success"].is_null(),
        "the paper did not test joint 2"
    );
    assert_eq!(cells[2]["joint"], 6);
    assert_eq!(cells[2]["success"], true, "{}", cells[2]);
}

#[test]
fn urdf_asset_is_exactly_what_vlink_urdf_prints() {
    for arm in ["jaco2", "ur5e"] {
        let out = vlink(&["urdf", "--arm", arm]);
        assert!(out.status.success());
        let path = format!("{}/../../assets/{arm}.urdf", env!("CARGO_MANIFEST_DIR"));
        let committed = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        assert_eq!(
            String::from_utf8_lossy(&out.stdout),
            committed,
            "regenerate with: vlink urdf --arm {arm} > assets/{arm}.urdf"
        );
    }
}

#[test]
fn a_urdf_file_drives_the_same_kinematics() {
    let path = format!("{}/../../assets/ur5e.urdf", env!("CARGO_MANIFEST_DIR"));
    let a = json(&[
        "fk",
        "--joints",
        "10,-80,70,-90,-90,20",
        "--urdf",
        &path,
        "--json",
    ]);
    let b = json(&[
        "fk",
        "--joints",
        "10,-80,70,-90,-90,20",
        "--arm",
        "ur5e",
        "--json",
    ]);
    let (pa, pb) = (vec3(&a["position_m"]), vec3(&b["position_m"]));
    for i in 0..3 {
        assert!((pa[i] - pb[i]).abs() < 1e-9);
    }
    let v = json(&[
        "ik",
        "--target",
        "0.4,-0.2,0.3,180,0,0",
        "--urdf",
        &path,
        "--json",
    ]);
    assert_eq!(v["status"], "ok", "{v}");
}

#[test]
fn bench_runs_small_and_reports_every_case() {
    let v = json(&["bench", "ik", "--samples", "20", "--json"]);
    let rows = v["ik"].as_array().expect("rows");
    let cases: Vec<&str> = rows
        .iter()
        .map(|r| r["case"].as_str().expect("case"))
        .collect();
    for c in ["healthy", "locked_1", "locked_6"] {
        assert!(cases.contains(&c), "{cases:?}");
    }
    for solver in ["vlink", "paper", "k"] {
        assert!(
            rows.iter()
                .any(|r| r["case"] == "healthy" && r["solver"] == solver),
            "{solver}"
        );
    }
    for r in rows {
        let rate = f(&r["solve_rate"]);
        assert!((0.0..=1.0).contains(&rate));
        assert!(f(&r["mean_us"]) > 0.0 && f(&r["median_us"]) > 0.0);
        assert_eq!(r["samples"], 20);
    }
    let vlink_healthy = rows
        .iter()
        .find(|r| r["case"] == "healthy" && r["solver"] == "vlink")
        .expect("row");
    assert!(f(&vlink_healthy["solve_rate"]) >= 0.9, "{vlink_healthy}");
    let v = json(&["bench", "plan", "--runs", "1", "--json"]);
    assert!(f(&v["plan"]["median_ms"]) > 0.0);
    assert!(f(&v["sweep"]["secs"]) > 0.0);
    assert_eq!(v["sweep"]["cells"], 42);
}

#[test]
fn bad_input_is_refused_in_one_line() {
    assert_refused(&["fk", "--joints", "1,2,3"], "expected 6");
    assert_refused(&["fk", "--joints", "0,nan,0,0,0,0"], "not a finite number");
    assert_refused(
        &["fk", "--joints", "0,20,50,0,0,0"],
        "joint 2 angle 20.000 deg is outside its limits",
    );
    assert_refused(&["fk", "--joints", "0,a,0,0,0,0"], "'a' is not a number");
    assert_refused(&["ik", "--target", "0.1,0.2"], "expected 3 or 6");
    assert_refused(
        &["ik", "--target", "0.1,0.2,0.3", "--lock", "7=10"],
        "unknown joint 7",
    );
    assert_refused(
        &["ik", "--target", "0.1,0.2,0.3", "--lock", "3=400"],
        "outside its limits",
    );
    assert_refused(
        &["ik", "--target", "0.1,0.2,0.3", "--lock", "3"],
        "JOINT=DEGREES",
    );
    assert_refused(
        &["ik", "--target", "0.1,0.2,0.3", "--require", "full"],
        "need roll,pitch,yaw",
    );
    assert_refused(
        &["plan", "--pick", "0.1,0.2,0.3"],
        "give --pick and --place",
    );
    assert_refused(
        &["plan", "--pick", "0.1,0.2,0.3", "--place", "0,0,inf"],
        "not a finite number",
    );
    assert_refused(
        &["plan", "--to", "0.3,0.1,0.1", "--speed-scale", "2"],
        "--speed-scale",
    );
    assert_refused(&["sweep", "--joints", "0"], "unknown joint 0");
    assert_refused(
        &["fk", "--joints", "0,0,0,0,0,0", "--arm", "puma"],
        "unknown arm 'puma'",
    );
    assert_refused(
        &[
            "fk",
            "--joints",
            "0,0,0,0,0,0",
            "--urdf",
            "/nonexistent.urdf",
        ],
        "cannot read",
    );
    assert_refused(&["frobnicate"], "unrecognized subcommand");
    assert_refused(&["bench", "ik", "--samples", "0"], "at least 1");
}
