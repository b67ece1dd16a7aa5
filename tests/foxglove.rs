//! The live Foxglove endpoint (`vlink serve --foxglove-addr`), from a real WebSocket client that
//! speaks the Foxglove protocol (its subprotocol, its JSON control messages, its binary message
//! frames), against the real binary: it refuses what is not a logged-in Foxglove client, streams
//! the camera and the frame tree (the tree composes to the forward kinematics of the joint state
//! it was made from), serves the URDF, and closes when the session ends.

mod common;

use common::serve::*;
use foxglove::Decode;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest, Message};

type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

fn start_live(name: &str) -> Server {
    let (_, data) = users(name);
    start_with(
        &data,
        &["--time-scale", "5", "--foxglove-addr", "127.0.0.1:0"],
    )
}

fn endpoint(server: &Server) -> String {
    server
        .foxglove
        .clone()
        .expect("the server printed its Foxglove address")
}

/// Connects to `url` asking for `protocol` (none: no subprotocol header).
async fn connect(
    url: &str,
    protocol: Option<&str>,
) -> Result<(Socket, tungstenite::handshake::client::Response), tungstenite::Error> {
    let mut req = url.into_client_request().expect("request");
    if let Some(p) = protocol {
        req.headers_mut()
            .insert("sec-websocket-protocol", p.parse().expect("header"));
    }
    tokio::time::timeout(
        Duration::from_secs(10),
        tokio_tungstenite::connect_async(req),
    )
    .await
    .expect("the handshake within 10 s")
}

/// A refused handshake's status and JSON body.
fn refusal(
    r: Result<(Socket, tungstenite::handshake::client::Response), tungstenite::Error>,
) -> (u16, Value) {
    match r {
        Err(tungstenite::Error::Http(resp)) => {
            let body = resp
                .body()
                .as_ref()
                .map(|b| serde_json::from_slice(b).unwrap_or(Value::Null))
                .unwrap_or(Value::Null);
            (resp.status().as_u16(), body)
        }
        Err(e) => panic!("refused without an HTTP answer: {e}"),
        Ok(_) => panic!("accepted"),
    }
}

/// The next control (text) message, skipping binary ones, within `secs`.
async fn next_text(ws: &mut Socket, secs: u64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return serde_json::from_str(&t).expect("json"),
            Ok(Some(Ok(_))) => continue,
            other => panic!("no control message: {other:?}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_foxglove_endpoint_refuses_what_is_not_a_logged_in_foxglove_client() {
    let server = start_live("refuses");
    let url = endpoint(&server);
    let view = Client::login(&server.base, "view").await;

    // No token, a wrong one: 401 with the reason, before any WebSocket.
    let (s, body) = refusal(connect(&url, Some("foxglove.sdk.v1")).await);
    assert_eq!(s, 401, "{body}");
    assert!(
        body["detail"].as_str().unwrap_or("").contains("?token="),
        "{body}"
    );
    let (s, body) = refusal(
        connect(
            &format!("{url}?token=not-a-session"),
            Some("foxglove.sdk.v1"),
        )
        .await,
    );
    assert_eq!(s, 401, "{body}");
    // The session cookie is not enough: a web page must not ride a logged-in browser.
    let mut req = url.as_str().into_client_request().expect("request");
    req.headers_mut()
        .insert("sec-websocket-protocol", "foxglove.sdk.v1".parse().unwrap());
    req.headers_mut()
        .insert("cookie", view.cookie.parse().expect("cookie"));
    let (s, body) = refusal(tokio_tungstenite::connect_async(req).await);
    assert_eq!(s, 401, "{body}");
    // Logged in, but not asking for the Foxglove subprotocol.
    let with_token = format!("{url}?token={}", view.token);
    let (s, body) = refusal(connect(&with_token, None).await);
    assert_eq!(s, 400, "{body}");
    assert!(
        body["detail"]
            .as_str()
            .unwrap_or("")
            .contains("foxglove.sdk.v1"),
        "{body}"
    );
    let (s, body) = refusal(connect(&with_token, Some("json")).await);
    assert_eq!(s, 400, "{body}");
    // Not a WebSocket at all: a JSON 400 that says what the port is.
    let r = http()
        .get(with_token.replace("ws://", "http://"))
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status().as_u16(), 400);
    let body: Value = r.json().await.expect("json");
    assert!(
        body["detail"].as_str().unwrap_or("").contains("Foxglove"),
        "{body}"
    );
    // And the console's port has no Foxglove endpoint: the two stay apart.
    let r = http()
        .get(format!("{}/foxglove", server.base))
        .send()
        .await
        .expect("GET");
    assert_eq!(r.status().as_u16(), 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_foxglove_client_gets_the_camera_the_frame_tree_and_the_urdf() {
    let server = start_live("streams");
    let tech = Client::login(&server.base, "tech").await;
    // A calibration, so that the tree has the camera and the tag.
    let (s, v) = tech.post("/api/calibration/hand-eye", json!({})).await;
    assert_eq!(s, 200, "{v}");
    let view = Client::login(&server.base, "view").await;
    // The older subprotocol name, as Lichtblick asks.
    let url = format!("{}?token={}", endpoint(&server), view.token);
    let (mut ws, resp) = connect(&url, Some("foxglove.websocket.v1"))
        .await
        .expect("connect");
    assert_eq!(
        resp.headers()
            .get("sec-websocket-protocol")
            .and_then(|v| v.to_str().ok()),
        Some("foxglove.websocket.v1")
    );
    let info = next_text(&mut ws, 10).await;
    assert_eq!(info["op"], "serverInfo", "{info}");
    assert!(
        info["capabilities"]
            .as_array()
            .expect("capabilities")
            .iter()
            .any(|c| c == "assets"),
        "{info}"
    );
    // Every channel advertised, on its schema.
    let mut channels: HashMap<String, Value> = HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while channels.len() < 7 && Instant::now() < deadline {
        let m = next_text(&mut ws, 10).await;
        if m["op"] == "advertise" {
            for c in m["channels"].as_array().expect("channels") {
                channels.insert(c["topic"].as_str().expect("topic").into(), c.clone());
            }
        }
    }
    let want = [
        ("/camera/image", "foxglove.CompressedImage", "protobuf"),
        (
            "/camera/calibration",
            "foxglove.CameraCalibration",
            "protobuf",
        ),
        (
            "/camera/annotations",
            "foxglove.ImageAnnotations",
            "protobuf",
        ),
        ("/tf", "foxglove.FrameTransforms", "protobuf"),
        ("/joints", "vlink.JointState", "json"),
        ("/plan", "foxglove.SceneUpdate", "protobuf"),
        ("/events", "foxglove.Log", "protobuf"),
    ];
    for (topic, schema, encoding) in want {
        let c = channels
            .get(topic)
            .unwrap_or_else(|| panic!("{topic} not advertised: {channels:?}"));
        assert_eq!(c["schemaName"], schema, "{c}");
        assert_eq!(c["encoding"], encoding, "{c}");
    }
    let id = |t: &str| channels[t]["id"].clone();
    ws.send(Message::Text(
        json!({"op": "subscribe", "subscriptions": [
            {"id": 1, "channelId": id("/camera/image")},
            {"id": 2, "channelId": id("/tf")},
            {"id": 3, "channelId": id("/joints")},
            {"id": 4, "channelId": id("/camera/calibration")},
        ]})
        .to_string()
        .into(),
    ))
    .await
    .expect("subscribe");
    ws.send(Message::Text(
        json!({"op": "fetchAsset", "uri": "package://vlink/robot.urdf", "requestId": 7})
            .to_string()
            .into(),
    ))
    .await
    .expect("fetch");

    let robot = vlink_engine::arms::jaco2();
    let mut images = 0;
    let mut last_stamp = 0u64;
    let mut trees_checked = 0;
    let mut calibrations = 0;
    let mut urdf: Option<String> = None;
    let mut last_joints: Option<Value> = None;
    let deadline = Instant::now() + Duration::from_secs(30);
    while (images < 5 || trees_checked < 5 || calibrations < 1 || urdf.is_none())
        && Instant::now() < deadline
    {
        let m = match tokio::time::timeout(Duration::from_secs(10), ws.next()).await {
            Ok(Some(Ok(Message::Binary(b)))) => b,
            Ok(Some(Ok(_))) => continue,
            other => panic!("the stream ended: {other:?}"),
        };
        match m[0] {
            // Message data: op, subscription (u32), log time (u64), payload.
            1 => {
                let sub = u32::from_le_bytes(m[1..5].try_into().unwrap());
                let payload = &m[13..];
                match sub {
                    1 => {
                        let img = foxglove::messages::CompressedImage::decode(payload)
                            .expect("a CompressedImage");
                        assert_eq!(img.format, "jpeg");
                        assert_eq!(img.frame_id, "camera");
                        assert!(img.data.starts_with(&[0xFF, 0xD8]), "a JPEG");
                        assert!(img.data.ends_with(&[0xFF, 0xD9]), "a whole JPEG");
                        let ts = img.timestamp.expect("stamp");
                        let ns = ts.sec() as u64 * 1_000_000_000 + ts.nsec() as u64;
                        assert!(ns > last_stamp, "frames in order");
                        last_stamp = ns;
                        images += 1;
                    }
                    2 => {
                        let tf = foxglove::messages::FrameTransforms::decode(payload)
                            .expect("FrameTransforms");
                        let by_child: HashMap<&str, &foxglove::messages::FrameTransform> = tf
                            .transforms
                            .iter()
                            .map(|t| (t.child_frame_id.as_str(), t))
                            .collect();
                        // The chain base_link -> link_1 .. link_6 -> tool_frame, and the
                        // calibration's camera and tag.
                        let mut chain = nalgebra::Isometry3::identity();
                        let mut parent = "base_link".to_string();
                        for child in [
                            "link_1",
                            "link_2",
                            "link_3",
                            "link_4",
                            "link_5",
                            "link_6",
                            "tool_frame",
                        ] {
                            let t = by_child
                                .get(child)
                                .unwrap_or_else(|| panic!("no {child} in {tf:?}"));
                            assert_eq!(t.parent_frame_id, parent);
                            chain *= iso(t);
                            parent = child.to_string();
                        }
                        // The calibration's transforms come once the server's pipeline has
                        // it (within a tenth of a second of the calibration).
                        let calibrated = by_child.contains_key("camera");
                        if calibrated {
                            assert_eq!(by_child["camera"].parent_frame_id, "base_link");
                            assert_eq!(by_child["tag"].parent_frame_id, "tool_frame");
                        }
                        // Made from the joint state just before it: its forward kinematics.
                        if let (Some(j), true) = (&last_joints, calibrated) {
                            let q: Vec<f64> = j["q_measured_deg"]
                                .as_array()
                                .expect("q")
                                .iter()
                                .map(|v| v.as_f64().expect("deg").to_radians())
                                .collect();
                            let fk = robot.fk(&q.try_into().expect("six"));
                            let err_mm =
                                (fk.translation.vector - chain.translation.vector).norm() * 1e3;
                            assert!(err_mm < 1e-3, "the tree is {err_mm} mm off the FK");
                            trees_checked += 1;
                        }
                    }
                    3 => {
                        let j: Value = serde_json::from_slice(payload).expect("json");
                        assert_eq!(j["q_measured_deg"].as_array().map(Vec::len), Some(6), "{j}");
                        assert_eq!(j["q_cmd_deg"].as_array().map(Vec::len), Some(6), "{j}");
                        last_joints = Some(j);
                    }
                    4 => {
                        let c = foxglove::messages::CameraCalibration::decode(payload)
                            .expect("CameraCalibration");
                        assert_eq!((c.width, c.height), (640, 480));
                        assert_eq!(c.k.len(), 9);
                        assert!(c.k[0] > 100.0, "{c:?}");
                        calibrations += 1;
                    }
                    other => panic!("a message for subscription {other}"),
                }
            }
            // The asset: op, request id (u32), status (u8), error length (u32), error, data.
            4 => {
                let request = u32::from_le_bytes(m[1..5].try_into().unwrap());
                assert_eq!(request, 7);
                let status = m[5];
                let err_len = u32::from_le_bytes(m[6..10].try_into().unwrap()) as usize;
                let err = String::from_utf8_lossy(&m[10..10 + err_len]);
                assert_eq!(status, 0, "the URDF: {err}");
                urdf = Some(String::from_utf8_lossy(&m[10 + err_len..]).into_owned());
            }
            _ => {}
        }
    }
    assert!(images >= 5, "{images} frames in 30 s");
    assert!(trees_checked >= 5, "{trees_checked} trees checked");
    assert!(calibrations >= 1, "no camera calibration");
    let urdf = urdf.expect("the URDF");
    assert!(urdf.contains("<robot") && urdf.contains("link_6") && urdf.contains("tool_frame"));

    // An asset it does not have: refused by name.
    ws.send(Message::Text(
        json!({"op": "fetchAsset", "uri": "file:///etc/passwd", "requestId": 8})
            .to_string()
            .into(),
    ))
    .await
    .expect("fetch");
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        assert!(Instant::now() < deadline, "no answer for the second asset");
        let Ok(Some(Ok(Message::Binary(m)))) =
            tokio::time::timeout(Duration::from_secs(10), ws.next()).await
        else {
            continue;
        };
        if m[0] == 4 {
            assert_eq!(u32::from_le_bytes(m[1..5].try_into().unwrap()), 8);
            assert_eq!(m[5], 1, "refused");
            let err_len = u32::from_le_bytes(m[6..10].try_into().unwrap()) as usize;
            let err = String::from_utf8_lossy(&m[10..10 + err_len]);
            assert!(err.contains("package://vlink/robot.urdf"), "{err}");
            break;
        }
    }

    // Its session ends: the socket is closed (4001) within a few seconds.
    let (s, v) = view.delete("/api/session").await;
    assert_eq!(s, 204, "{v}");
    let deadline = Instant::now() + Duration::from_secs(5);
    let code = loop {
        assert!(Instant::now() < deadline, "still open 5 s after the logout");
        match tokio::time::timeout(Duration::from_secs(5), ws.next()).await {
            Ok(Some(Ok(Message::Close(Some(f))))) => break u16::from(f.code),
            Ok(Some(Ok(_))) => continue,
            other => panic!("ended without a Close: {other:?}"),
        }
    };
    assert_eq!(code, 4001);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hostile_foxglove_client_breaks_nothing() {
    let server = start_live("hostile");
    let view = Client::login(&server.base, "view").await;
    let url = format!("{}?token={}", endpoint(&server), view.token);
    let (mut ws, _) = connect(&url, Some("foxglove.sdk.v1"))
        .await
        .expect("connect");
    assert_eq!(next_text(&mut ws, 10).await["op"], "serverInfo");
    // Junk, unknown ops, unknown channels, a client publish it never advertised, an oversized
    // message: none of it may take the server down.
    for junk in [
        "not json".to_string(),
        json!({"op": "nonsense"}).to_string(),
        json!({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999_999}]}).to_string(),
        json!({"op": "unsubscribe", "subscriptionIds": [42]}).to_string(),
        json!({"op": "setParameters", "parameters": [{"name": "x", "value": 1}]}).to_string(),
        json!({"op": "subscribe", "subscriptions": "x"}).to_string(),
    ] {
        let _ = ws.send(Message::Text(junk.into())).await;
    }
    let _ = ws
        .send(Message::Binary(vec![1, 0, 0, 0, 0, 0xff].into()))
        .await;
    let _ = ws.send(Message::Text("x".repeat(2 << 20).into())).await;
    // The oversized message ends that socket; the server serves on.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let r = http()
        .get(format!("{}/api/health", server.base))
        .send()
        .await
        .expect("health");
    assert_eq!(r.status().as_u16(), 200);
    let (mut again, _) = connect(&url, Some("foxglove.sdk.v1"))
        .await
        .expect("a new client after the hostile one");
    assert_eq!(next_text(&mut again, 10).await["op"], "serverInfo");
}

/// Bad `--foxglove-addr` and `--recordings-max-mb` values stop the server at once, in one line
/// that names the flag; a Foxglove port that is taken too.
#[test]
fn bad_foxglove_and_retention_flags_are_refused_in_one_line() {
    let (_, data) = scratch("flags");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let taken_addr = taken.local_addr().expect("addr").to_string();
    for (args, needle) in [
        (
            vec!["--foxglove-addr", "nonsense"],
            "--foxglove-addr 'nonsense' is not host:port",
        ),
        (
            vec![
                "--addr",
                "127.0.0.1:8123",
                "--foxglove-addr",
                "127.0.0.1:8123",
            ],
            "the console's own address",
        ),
        (
            vec!["--foxglove-addr", taken_addr.as_str()],
            "--foxglove-addr: cannot listen on",
        ),
        (vec!["--recordings-max-mb", "1"], "--recordings-max-mb"),
        (vec!["--recordings-max-mb", "lots"], "--recordings-max-mb"),
    ] {
        let out = std::process::Command::new(BIN)
            .args(["serve", "--data-dir", &data.to_string_lossy()])
            .args(&args)
            .output()
            .expect("run");
        assert!(!out.status.success(), "{args:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

fn iso(t: &foxglove::messages::FrameTransform) -> nalgebra::Isometry3<f64> {
    let v = t.translation.as_ref().expect("translation");
    let q = t.rotation.as_ref().expect("rotation");
    nalgebra::Isometry3::from_parts(
        nalgebra::Translation3::new(v.x, v.y, v.z),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}
