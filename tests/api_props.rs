//! Property tests of the HTTP handlers, through the real binary: plan and fault requests made of
//! arbitrary numbers (finite, huge, subnormal, overflowing to infinity in the JSON text, not
//! numbers at all) always get an answer, never a 5xx, a dropped connection or a dead server.

mod common;

use common::serve::{add_user, scratch, start, Client, Server};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestRunner};
use serde_json::{json, Value};

/// A server at `--time-scale 5` with a technician and a trainer.
fn start_server() -> Server {
    let (_, data) = scratch("fuzz");
    for (name, role) in [("tech", "technician"), ("train", "trainer")] {
        add_user(&data, name, role);
    }
    start(&data)
}

/// This suite's requests: whatever is sent, the answer's body must be JSON.
trait JsonAnswers {
    /// POSTs `body` as it is (raw JSON text); the status and the body as JSON.
    async fn post_raw(&self, path: &str, body: String) -> (u16, Value);

    async fn post_json(&self, path: &str, body: Value) -> (u16, Value) {
        self.post_raw(path, body.to_string()).await
    }
}

impl JsonAnswers for Client {
    async fn post_raw(&self, path: &str, body: String) -> (u16, Value) {
        let r = self
            .http
            .post(format!("{}{path}", self.base))
            .bearer_auth(&self.token)
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap_or_else(|e| panic!("{path}: no answer: {e}"));
        let s = r.status().as_u16();
        let text = r.text().await.expect("a body");
        let v = serde_json::from_str(&text).unwrap_or_else(|_| panic!("{path}: not JSON: {text}"));
        (s, v)
    }
}

/// A number as it may stand in a JSON text: ordinary ones, the extremes, ones that overflow to
/// infinity when read, subnormals, signed zeros, and things that are not numbers.
fn number() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => (-1.2f64..1.2).prop_map(|v| format!("{v}")),
        2 => any::<f64>().prop_filter("finite", |v| v.is_finite()).prop_map(|v| format!("{v:e}")),
        1 => prop::sample::select(vec![
            "1e999", "-1e999", "1e308", "-1e308", "1.7976931348623157e308", "5e-324", "-5e-324",
            "0", "-0.0", "1e7", "-1e7", "0.000000001",
        ])
        .prop_map(str::to_string),
        1 => prop::sample::select(vec!["null", "\"0.2\"", "[]", "{}", "true"]).prop_map(str::to_string),
    ]
}

fn point() -> impl Strategy<Value = String> {
    prop_oneof![
        8 => [number(), number(), number()].prop_map(|[x, y, z]| format!("[{x}, {y}, {z}]")),
        1 => [number(), number()].prop_map(|[x, y]| format!("[{x}, {y}]")),
        1 => Just("null".to_string()),
    ]
}

/// A plan request: half of them well formed with points about the workspace (so that the
/// planner itself is driven), half any task, any fields, any numbers.
fn plan_body() -> impl Strategy<Value = String> {
    let near = || {
        (-0.8f64..0.8, -0.8f64..0.8, -0.1f64..0.8).prop_map(|(x, y, z)| format!("[{x}, {y}, {z}]"))
    };
    let well_formed = prop_oneof![
        (near(), 0.005f64..1.1).prop_map(|(t, s)| {
            format!("{{\"task\": \"point_to_point\", \"target_m\": {t}, \"speed_scale\": {s}}}")
        }),
        (near(), near()).prop_map(|(p, q)| {
            format!("{{\"task\": \"pick_and_place\", \"pick_m\": {p}, \"place_m\": {q}, \"speed_scale\": 1.0}}")
        }),
    ];
    prop_oneof![well_formed, any_plan_body()]
}

fn any_plan_body() -> impl Strategy<Value = String> {
    (
        prop::sample::select(vec!["pick_and_place", "point_to_point", "dance"]),
        proptest::option::of(point()),
        proptest::option::of(point()),
        proptest::option::of(point()),
        proptest::option::of(number()),
    )
        .prop_map(|(task, pick, place, target, speed)| {
            let mut fields = vec![format!("\"task\": \"{task}\"")];
            for (name, v) in [("pick_m", pick), ("place_m", place), ("target_m", target)] {
                if let Some(v) = v {
                    fields.push(format!("\"{name}\": {v}"));
                }
            }
            if let Some(s) = speed {
                fields.push(format!("\"speed_scale\": {s}"));
            }
            format!("{{{}}}", fields.join(", "))
        })
}

/// Every answer: a status below 500 and a JSON body that is either an error `{error, detail}` or
/// the plan.
fn check_answer(what: &str, body: &str, (s, v): &(u16, Value)) -> Result<(), TestCaseError> {
    prop_assert!(*s < 500, "{what} {body} -> {s} {v}");
    if *s >= 400 {
        prop_assert!(
            v["error"].is_string() && v["detail"].is_string(),
            "{what} {body} -> {s} {v}"
        );
    }
    Ok(())
}

#[test]
fn plan_and_fault_requests_made_of_any_numbers_always_get_an_answer() {
    let server = start_server();
    let base = server.base.clone();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let (tech, train) = rt.block_on(async {
        let tech = Client::login(&base, "tech").await;
        let train = Client::login(&base, "train").await;
        // To angle_accepted, so that a request within bounds reaches the planner.
        let (s, v) = tech.post_json("/api/calibration/hand-eye", json!({})).await;
        assert_eq!(s, 200, "{v}");
        let (s, v) = train
            .post_json(
                "/api/faults",
                json!({"joint": 4, "kind": "locked", "angle_deg": 200.0}),
            )
            .await;
        assert_eq!(s, 200, "{v}");
        assert_eq!(
            tech.wait_phase(&["fault_suspected"], 10).await,
            "fault_suspected",
            "never reached fault_suspected"
        );
        for (path, body) in [
            ("/api/fault/confirm", json!({"joint": 4})),
            ("/api/calibration/hand-eye", json!({})),
            ("/api/recovery", json!({})),
            ("/api/recovery/accept", json!({})),
        ] {
            let (s, v) = tech.post_json(path, body).await;
            assert_eq!(s, 200, "{path}: {v}");
        }
        (tech, train)
    });
    let config = |cases| Config {
        cases,
        rng_seed: RngSeed::Fixed(0x9e),
        failure_persistence: None,
        ..Config::default()
    };
    let planned = std::cell::Cell::new(0usize);
    TestRunner::new(config(64))
        .run(&plan_body(), |body| {
            let answer = rt.block_on(tech.post_raw("/api/plans", body.clone()));
            planned.set(planned.get() + usize::from(answer.0 == 201));
            check_answer("POST /api/plans", &body, &answer)
        })
        .expect("every plan request answered");
    eprintln!("{} of 64 plan requests reached a plan", planned.get());
    assert!(
        planned.get() >= 1,
        "no request reached the planner: the test tests nothing"
    );
    // Faults, with any numbers (the trainer's staging).
    let fault_body = (
        prop::sample::select(vec!["locked", "encoder_offset", "melted"]),
        number(),
        proptest::option::of(number()),
        proptest::option::of(number()),
    )
        .prop_map(|(kind, joint, angle, offset)| {
            let mut fields = vec![
                format!("\"kind\": \"{kind}\""),
                format!("\"joint\": {joint}"),
            ];
            if let Some(a) = angle {
                fields.push(format!("\"angle_deg\": {a}"));
            }
            if let Some(o) = offset {
                fields.push(format!("\"offset_deg\": {o}"));
            }
            format!("{{{}}}", fields.join(", "))
        });
    TestRunner::new(config(48))
        .run(&fault_body, |body| {
            let answer = rt.block_on(train.post_raw("/api/faults", body.clone()));
            // A fault that was staged is cleared again, so the next one may be staged.
            if answer.0 == 200 {
                let _ = rt.block_on(
                    train
                        .http
                        .delete(format!("{}/api/faults", train.base))
                        .bearer_auth(&train.token)
                        .send(),
                );
            }
            check_answer("POST /api/faults", &body, &answer)
        })
        .expect("every fault request answered");
    // And the server is alive.
    let health = rt.block_on(async {
        reqwest::get(format!("{base}/api/health"))
            .await
            .expect("health")
            .status()
    });
    assert_eq!(health, 200);
}
