//! vlink-ros1 against a real roscore and a rospy peer speaking kinova-ros's interfaces.
//! Needs Debian's ROS 1 packages (the tests fail, naming them, without).

mod rig;

use rig::{Peer, Roscore};
use std::time::{Duration, Instant, SystemTime};
use vlink_ros1::{
    ActionClient, ActionSettings, CameraConfig, Connection, FollowJointTrajectory, GoalState,
    KinovaLink, LinkConfig, LinkError, LinkState, RosCamera,
};

const HOME_DEG: [f64; 6] = [275.29, 167.58, 57.41, 240.82, 82.84, 75.82];
const WAIT: Duration = Duration::from_secs(10);

fn config(master: &Roscore) -> LinkConfig {
    LinkConfig::jaco2(&master.uri())
}

async fn connected(link: &KinovaLink) -> Connection {
    link.wait_connected(WAIT).await.expect("the link connects")
}

/// The latest joint positions (after waiting for a sample).
async fn positions(link: &KinovaLink) -> Vec<f64> {
    let mut rx = link.joint_states();
    let s = rx
        .wait_for(Option::is_some)
        .await
        .expect("joint states")
        .clone();
    s.expect("a sample").positions_rad
}

/// A move of joint 1 by `delta_rad` over `duration_s`, in three points from where the arm is.
async fn move_joint1(
    link: &KinovaLink,
    delta_rad: f64,
    duration_s: f64,
) -> (Vec<f64>, Vec<Vec<f64>>) {
    let q0 = positions(link).await;
    let mut q1 = q0.clone();
    q1[0] += delta_rad / 2.0;
    let mut q2 = q0.clone();
    q2[0] += delta_rad;
    (vec![0.0, duration_s / 2.0, duration_s], vec![q0, q1, q2])
}

async fn wait_state(
    rx: &mut tokio::sync::watch::Receiver<Connection>,
    what: &str,
    timeout: Duration,
    f: impl Fn(&Connection) -> bool,
) -> Connection {
    let got = tokio::time::timeout(timeout, async {
        rx.wait_for(|c| f(c)).await.map(|c| c.clone())
    })
    .await;
    match got {
        Ok(Ok(c)) => c,
        _ => panic!("{what} within {timeout:?}; the link is {:?}", rx.borrow()),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn joint_states_are_picked_by_name_in_radians() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let c = connected(&link).await;
    assert_eq!(c.epoch, 1);

    let mut rx = link.joint_states();
    let mut latencies_ms = Vec::new();
    let mut last_seq = 0;
    while latencies_ms.len() < 20 {
        tokio::time::timeout(Duration::from_secs(2), rx.changed())
            .await
            .expect("a joint state every 0.1 s")
            .unwrap();
        let now = SystemTime::now();
        let s = rx.borrow_and_update().clone().unwrap();
        assert!(s.seq > last_seq, "seq increases");
        last_seq = s.seq;
        // The peer stamps each message with its wall clock just before publishing it.
        latencies_ms.push(
            now.duration_since(s.stamp)
                .unwrap_or_default()
                .as_secs_f64()
                * 1e3,
        );

        // The peer publishes kinova-ros's 12 names in a shuffled order: by name, the arm
        // joints are Kinova's home pose in radians, the fingers open.
        for (i, deg) in HOME_DEG.iter().enumerate() {
            assert!(
                (s.positions_rad[i] - deg.to_radians()).abs() < 1e-9,
                "joint {} is {} rad, expected {} rad",
                i + 1,
                s.positions_rad[i],
                deg.to_radians()
            );
        }
        let efforts = s.efforts_nm.clone().unwrap();
        for (i, e) in efforts.iter().enumerate() {
            assert!(
                (e - 0.1 * (i + 1) as f64).abs() < 1e-12,
                "effort of joint {}",
                i + 1
            );
        }
        assert_eq!(s.fingers_rad, Some(vec![0.0; 3]));
        assert_eq!(s.velocities_rad_s, Some(vec![0.0; 6]));
        assert_eq!(s.epoch, 1);
    }
    latencies_ms.sort_by(f64::total_cmp);
    let median = latencies_ms[latencies_ms.len() / 2];
    let max = latencies_ms[latencies_ms.len() - 1];
    println!(
        "joint state publish -> watch: median {median:.2} ms, max {max:.2} ms over 20 samples"
    );
    assert!(median < 50.0, "median latency {median:.1} ms");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_goal_is_accepted_and_succeeds_with_segment_velocities() {
    let master = Roscore::start();
    let peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;

    let (times, q) = move_joint1(&link, 0.2, 0.6).await;
    let wall = SystemTime::now();
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let mut states = goal.watch();
    let seen = tokio::spawn(async move {
        let mut names = vec![states.borrow().name()];
        while states.changed().await.is_ok() {
            let n = states.borrow().name();
            if names.last() != Some(&n) {
                names.push(n);
            }
        }
        names
    });
    let end = goal.wait_terminal(Duration::from_secs(5)).await.unwrap();
    match &end {
        GoalState::Succeeded { result, text } => {
            assert_eq!(text, "trajectory done");
            assert_eq!(result.as_ref().map(|r| r.error_code), Some(0));
        }
        other => panic!("expected Succeeded, got {other:?}"),
    }
    let names = seen.await.unwrap();
    assert!(
        names.contains(&"active"),
        "states went through active: {names:?}"
    );

    // What reached the driver: the six joints in Kinova's order, with the segment velocities
    // Kinova's controller integrates: 0, then 0.1 rad / 0.3 s on joint 1 for both segments.
    let ev = peer
        .wait_event("goal_received", WAIT, |e| e["id"] == goal.id())
        .await;
    // A figure (docs/BENCHMARKS.md), not a pass mark.
    let wire_ms = (ev["t"].as_f64().unwrap()
        - wall
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64())
        * 1e3;
    println!("execute(): the goal received by the rospy peer {wire_ms:.2} ms after the call");
    assert!(
        wire_ms > -50.0,
        "the peer's clock is this machine's: {wire_ms} ms"
    );
    let names: Vec<String> = serde_json::from_value(ev["names"].clone()).unwrap();
    assert_eq!(names, link.config().arm_joints);
    let v: Vec<Vec<f64>> = serde_json::from_value(ev["velocities"].clone()).unwrap();
    assert_eq!(v.len(), 3);
    assert!(v[0].iter().all(|x| *x == 0.0), "{v:?}");
    for row in &v[1..] {
        assert!((row[0] - 0.1 / 0.3).abs() < 1e-9, "{v:?}");
        assert!(row[1..].iter().all(|x| *x == 0.0), "{v:?}");
    }
    let t: Vec<f64> = serde_json::from_value(ev["times"].clone()).unwrap();
    assert_eq!(t, times);

    // And the arm moved there (the peer follows the trajectory).
    tokio::time::sleep(Duration::from_millis(250)).await;
    let now = positions(&link).await;
    assert!(
        (now[0] - q[2][0]).abs() < 1e-9,
        "joint 1 at {} rad, expected {}",
        now[0],
        q[2][0]
    );

    // A second goal on the wired link: what an execute costs once connected (a figure).
    let (times, q) = move_joint1(&link, 0.1, 0.4).await;
    let wall = SystemTime::now();
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let ev = peer
        .wait_event("goal_received", WAIT, |e| e["id"] == goal.id())
        .await;
    let warm_ms = (ev["t"].as_f64().unwrap()
        - wall
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64())
        * 1e3;
    println!(
        "execute(), wired: the goal received by the rospy peer {warm_ms:.2} ms after the call"
    );
    assert!(matches!(
        goal.wait_terminal(Duration::from_secs(5)).await.unwrap(),
        GoalState::Succeeded { .. }
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_first_goal_is_resent_until_the_server_lists_it() {
    let master = Roscore::start();
    let peer = Peer::start(&master, &["--drop-first-goal"]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;
    let (times, q) = move_joint1(&link, 0.1, 0.3).await;
    let sent = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let end = goal.wait_terminal(Duration::from_secs(5)).await.unwrap();
    assert!(matches!(end, GoalState::Succeeded { .. }), "{end:?}");
    let dropped = peer.wait_event("goal_dropped", WAIT, |_| true).await;
    let received = peer.wait_event("goal_received", WAIT, |_| true).await;
    assert_eq!(dropped["id"], goal.id());
    assert_eq!(received["id"], goal.id(), "the same goal, resent");
    // The copy the server took is a resend: at least one resend interval (0.25 s) after the
    // first send (the peer's own delivery delay only adds to it).
    let after = received["t"].as_f64().unwrap() - sent;
    assert!(
        (0.24..1.5).contains(&after),
        "taken {after:.3} s after the first send"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rejections_reach_the_caller_with_their_text() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;

    // Through the link: a trajectory the driver refuses (longer than its 30 s).
    let (_, q) = move_joint1(&link, 0.1, 1.0).await;
    let mut goal = link
        .execute(epoch, &[0.0, 20.0, 45.0], &q, None)
        .await
        .unwrap();
    match goal.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Rejected { text, .. } => {
            assert_eq!(
                text,
                "trajectory lasts 45.0 s, more than this driver's 30 s"
            )
        }
        other => panic!("expected Rejected, got {other:?}"),
    }

    // Through the generic action client: joint names that are not the arm's, as kinova-ros's
    // server rejects (joint_trajectory_action_server.cpp:148-152).
    let node = roslibrust::ros1::NodeHandle::new(&master.uri(), "raw_client")
        .await
        .unwrap();
    let client = ActionClient::<FollowJointTrajectory>::new(
        "/j2n6s300/follow_joint_trajectory",
        "/raw_client",
        ActionSettings::default(),
    );
    let _tasks = client.wire(&node).await.unwrap();
    let mut goal_msg = vlink_ros1::msgs::control_msgs::FollowJointTrajectoryGoal::default();
    goal_msg.trajectory.joint_names = vec!["shoulder_pan_joint".into()];
    let mut g = client.send_goal(goal_msg).await.unwrap();
    match g.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Rejected { text, result } => {
            assert!(
                text.starts_with("Joints on incoming goal don't match our joints"),
                "{text}"
            );
            assert!(result.is_some(), "the result message arrived too");
        }
        other => panic!("expected Rejected, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abort_carries_error_code_and_string() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;
    let q0 = positions(&link).await;
    let mut q1 = q0.clone();
    q1[1] = 30f64.to_radians(); // joint 2 below its 47 deg stop
    let mut goal = link
        .execute(epoch, &[0.0, 2.0], &[q0, q1], None)
        .await
        .unwrap();
    match goal.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Aborted {
            result: Some(r),
            text,
        } => {
            assert_eq!(r.error_code, -4);
            assert_eq!(r.error_name(), "PATH_TOLERANCE_VIOLATED");
            assert_eq!(
                r.error_string,
                "joint 2 would leave its 47..313 deg range at point 1 (30.0 deg)"
            );
            assert_eq!(text, "path tolerance violated");
        }
        other => panic!("expected Aborted with a result, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_preempts_the_active_goal() {
    let master = Roscore::start();
    let peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;
    assert_eq!(link.cancel().await.unwrap(), None, "nothing to cancel yet");
    let (times, q) = move_joint1(&link, 0.5, 10.0).await;
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let mut w = goal.watch();
    tokio::time::timeout(
        WAIT,
        w.wait_for(|s| matches!(s, GoalState::Active { feedback: Some(_) })),
    )
    .await
    .expect("active with feedback")
    .unwrap();
    assert_eq!(link.cancel().await.unwrap().as_deref(), Some(goal.id()));
    match goal.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Preempted { text, .. } => assert_eq!(text, "canceled by a client"),
        other => panic!("expected Preempted, got {other:?}"),
    }
    let ev = peer.wait_event("cancel_received", WAIT, |_| true).await;
    assert_eq!(ev["id"], goal.id(), "a cancel of this goal only");
    assert_eq!(link.cancel().await.unwrap(), None, "the goal is finished");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stop_cancels_everything_calls_the_stop_service_and_latches() {
    let master = Roscore::start();
    let peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;
    let (times, q) = move_joint1(&link, 0.5, 10.0).await;
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let mut w = goal.watch();
    tokio::time::timeout(WAIT, w.wait_for(|s| matches!(s, GoalState::Active { .. })))
        .await
        .expect("active")
        .unwrap();

    let wall = SystemTime::now();
    let t0 = Instant::now();
    let report = link.stop().await;
    let returned = t0.elapsed();
    report.cancel.clone().expect("cancel queued");
    let service = report.service.expect("a stop service is configured");
    assert_eq!(service.wait().await.unwrap(), "Arm stopped");
    match goal.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Preempted { .. } => {}
        other => panic!("expected Preempted, got {other:?}"),
    }
    let cancel = peer
        .wait_event("cancel_received", WAIT, |e| e["id"] == "")
        .await;
    let wire_ms = (cancel["t"].as_f64().unwrap()
        - wall
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64())
        * 1e3;
    let stop_ev = peer.wait_event("stop_service", WAIT, |_| true).await;
    let service_ms = (stop_ev["t"].as_f64().unwrap()
        - wall
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64())
        * 1e3;
    println!(
        "stop(): returned after {:.3} ms; cancel-all received by the rospy peer {wire_ms:.2} ms \
         after the call; stop service ran {service_ms:.2} ms after it",
        returned.as_secs_f64() * 1e3
    );
    assert!(
        returned < Duration::from_millis(20),
        "stop() took {returned:?}"
    );
    assert!(
        (0.0..100.0).contains(&wire_ms),
        "cancel arrived {wire_ms:.1} ms after stop()"
    );

    // Latched: no motion until start().
    assert!(link.is_stopped());
    let (times, q) = move_joint1(&link, 0.1, 0.3).await;
    assert_eq!(
        link.execute(epoch, &times, &q, None).await.err(),
        Some(LinkError::Stopped)
    );
    assert_eq!(link.start().await.unwrap(), "Arm started");
    peer.wait_event("start_service", WAIT, |_| true).await;
    let mut goal = link.execute(epoch, &times, &q, None).await.unwrap();
    let end = goal.wait_terminal(Duration::from_secs(5)).await.unwrap();
    assert!(matches!(end, GoalState::Succeeded { .. }), "{end:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fingers_move_through_the_finger_action() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let epoch = connected(&link).await.epoch;
    let mut g = link.grip(epoch, 3400.0).await.unwrap();
    match g.wait_terminal(Duration::from_secs(5)).await.unwrap() {
        GoalState::Succeeded {
            result: Some(r), ..
        } => assert_eq!(r.finger_units, [3400.0; 3]),
        other => panic!("expected Succeeded, got {other:?}"),
    }
    // The joint state reports the fingers in radians: units * 80 / 6800 * pi / 180.
    tokio::time::sleep(Duration::from_millis(250)).await;
    let s = link.joint_states().borrow().clone().unwrap();
    let rad = 3400.0 * 80.0 / 6800.0 * std::f64::consts::PI / 180.0;
    for f in s.fingers_rad.unwrap() {
        assert!((f - rad).abs() < 1e-6, "finger at {f} rad, expected {rad}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dead_driver_disconnects_within_three_periods_and_its_return_is_a_new_epoch() {
    let master = Roscore::start();
    let mut peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let first = connected(&link).await.epoch;
    let mut rx = link.connection();
    // Kill right after a sample, so the measured time is the staleness limit, not luck.
    let mut js = link.joint_states();
    js.borrow_and_update();
    js.changed().await.unwrap();
    let killed = Instant::now();
    peer.kill();
    let c = wait_state(&mut rx, "disconnected", Duration::from_secs(3), |c| {
        !c.is_connected()
    })
    .await;
    let after = killed.elapsed();
    println!(
        "driver killed -> disconnected after {:.0} ms",
        after.as_secs_f64() * 1e3
    );
    // Never before 3 periods of 0.1 s after the last sample (checked every 10 ms); how soon
    // after is a figure (docs/BENCHMARKS.md: about 0.3 s), not a pass mark: a loaded machine
    // delays the check, so the bound here only says "seconds, not never".
    assert!(
        after >= Duration::from_millis(250) && after <= Duration::from_secs(2),
        "disconnected {after:?} after the kill"
    );
    match &c.state {
        LinkState::Disconnected { reason } => assert!(
            reason.starts_with(
                "no joint state on /j2n6s300_driver/out/joint_state for more than 0.30 s"
            ),
            "{reason}"
        ),
        other => panic!("{other:?}"),
    }
    let (times, q) = move_joint1(&link, 0.1, 0.3).await;
    assert!(matches!(
        link.execute(first, &times, &q, None).await,
        Err(LinkError::NotConnected(_))
    ));

    let _peer = Peer::start(&master, &[]);
    let c = wait_state(&mut rx, "reconnected", WAIT, Connection::is_connected).await;
    assert_eq!(c.epoch, first + 1);
    assert_eq!(
        link.execute(first, &times, &q, None).await.err(),
        Some(LinkError::StaleEpoch {
            approved: first,
            current: first + 1
        })
    );
    let mut goal = link.execute(c.epoch, &times, &q, None).await.unwrap();
    let end = goal.wait_terminal(Duration::from_secs(5)).await.unwrap();
    assert!(matches!(end, GoalState::Succeeded { .. }), "{end:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_roscore_is_registered_with_again() {
    let mut master = Roscore::start();
    let mut peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let first = connected(&link).await.epoch;
    let mut rx = link.connection();
    // Let the link open its persistent stop-service connection (it does within a second).
    tokio::time::sleep(Duration::from_millis(1500)).await;

    master.kill();
    let c = wait_state(&mut rx, "disconnected", Duration::from_secs(3), |c| {
        !c.is_connected()
    })
    .await;
    match &c.state {
        LinkState::Disconnected { reason } => assert!(
            reason.starts_with(&format!(
                "the ROS master at {} is unreachable",
                master.uri()
            )),
            "{reason}"
        ),
        other => panic!("{other:?}"),
    }
    // Without a master, the existing connections still work: joint states flow, and a stop
    // still cancels and reaches the stop service.
    let seq = link.joint_states().borrow().as_ref().unwrap().seq;
    tokio::time::sleep(Duration::from_millis(350)).await;
    assert!(link.joint_states().borrow().as_ref().unwrap().seq >= seq + 2);
    let report = link.stop().await;
    report.cancel.clone().expect("cancel queued");
    assert_eq!(report.service.unwrap().wait().await.unwrap(), "Arm stopped");
    peer.wait_event("cancel_received", WAIT, |e| e["id"] == "")
        .await;

    // A new roscore on the same port: the link registers again (the peer, like any ROS 1 node,
    // does not), keeps its connections to the old peer, and is connected in a new epoch.
    master.restart();
    let c = wait_state(&mut rx, "connected again", WAIT, Connection::is_connected).await;
    assert_eq!(c.epoch, first + 1);

    // A driver restarted after the master is found through the new master.
    peer.kill();
    let peer = Peer::start(&master, &[]);
    let c = wait_state(&mut rx, "connected to the new driver", WAIT, |c| {
        c.is_connected() && c.epoch > first + 1
    })
    .await;
    assert_eq!(link.start().await.unwrap(), "Arm started");
    let (times, q) = move_joint1(&link, 0.1, 0.3).await;
    let mut goal = link.execute(c.epoch, &times, &q, None).await.unwrap();
    let end = goal.wait_terminal(Duration::from_secs(5)).await.unwrap();
    assert!(matches!(end, GoalState::Succeeded { .. }), "{end:?}");
    peer.wait_event("goal_succeeded", WAIT, |e| e["id"] == goal.id())
        .await;
}

/// A stop while the master is down, after the master restarted (the driver kept running, and
/// the new master does not know its stop service) and after the driver was relaunched (its old
/// stop-service connection is dead): both times the stop service of the driver that runs is
/// reached.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stop_without_a_master_reaches_the_driver_that_runs() {
    let mut master = Roscore::start();
    let mut old_peer = Peer::start(&master, &[]);
    let link = KinovaLink::connect(config(&master)).await.unwrap();
    let first = connected(&link).await.epoch;
    let mut rx = link.connection();
    // The stop-service connection is looked up within a second of a connection.
    let warm = Duration::from_millis(1500);
    tokio::time::sleep(warm).await;

    // The master restarts; the driver keeps running (unknown to the new master).
    master.restart();
    let c = wait_state(&mut rx, "connected again", WAIT, |c| {
        c.is_connected() && c.epoch > first
    })
    .await;
    tokio::time::sleep(warm).await; // its lookup at the new master fails: the old one is kept
    master.kill();
    wait_state(&mut rx, "disconnected", Duration::from_secs(3), |c| {
        !c.is_connected()
    })
    .await;
    let report = link.stop().await;
    assert_eq!(report.service.unwrap().wait().await.unwrap(), "Arm stopped");
    old_peer.wait_event("stop_service", WAIT, |_| true).await;

    // The master comes back and the driver is relaunched: found through the new master.
    master.restart();
    let c = wait_state(&mut rx, "connected again", WAIT, |x| {
        x.is_connected() && x.epoch > c.epoch
    })
    .await;
    old_peer.kill();
    let peer = Peer::start(&master, &[]);
    wait_state(&mut rx, "connected to the relaunched driver", WAIT, |x| {
        x.is_connected() && x.epoch > c.epoch
    })
    .await;
    tokio::time::sleep(warm).await;
    master.kill();
    wait_state(&mut rx, "disconnected", Duration::from_secs(3), |c| {
        !c.is_connected()
    })
    .await;
    let report = link.stop().await;
    report.cancel.clone().expect("cancel queued");
    // The relaunched driver's stop service, over the connection looked up in its epoch (the
    // old driver's is dead, and no lookup is possible without a master).
    assert_eq!(report.service.unwrap().wait().await.unwrap(), "Arm stopped");
    peer.wait_event("stop_service", WAIT, |_| true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unreachable_master_is_reported_and_waited_for() {
    let port = rig::free_port();
    let mut cfg = LinkConfig::jaco2(&format!("http://127.0.0.1:{port}"));
    cfg.retry_interval = Duration::from_millis(200);
    let link = KinovaLink::connect(cfg).await.unwrap();
    let mut rx = link.connection();
    let c = wait_state(&mut rx, "disconnected", Duration::from_secs(3), |c| {
        matches!(c.state, LinkState::Disconnected { .. })
    })
    .await;
    match &c.state {
        LinkState::Disconnected { reason } => assert!(
            reason.starts_with(&format!(
                "registering node /vlink with the ROS master at http://127.0.0.1:{port}"
            )),
            "{reason}"
        ),
        other => panic!("{other:?}"),
    }
    assert_eq!(c.epoch, 0);
    // stop() is never refused: it reports what it could not do.
    let r = link.stop().await;
    assert!(
        matches!(r.cancel, Err(LinkError::NotConnected(_))),
        "{:?}",
        r.cancel.err()
    );
    assert!(r.service.unwrap().wait().await.is_err());
    // Bad configuration is refused up front.
    let mut bad = LinkConfig::jaco2("127.0.0.1:11311");
    assert!(matches!(
        KinovaLink::connect(bad.clone()).await,
        Err(LinkError::Config(_))
    ));
    bad.master_uri = "http://127.0.0.1:11311".into();
    bad.trajectory_action = "relative/name".into();
    let e = KinovaLink::connect(bad).await.err().unwrap();
    assert_eq!(
        e.to_string(),
        "invalid configuration: trajectory_action \"relative/name\" must be a global name (start with '/')"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_images_are_decoded_to_grey() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &["--camera"]);
    let (w, h) = (64usize, 48usize);
    // The peer's pattern: rgb = (4x, 5y, x + y) mod 256; mono = x + 2y mod 256.
    let luma = |r: u32, g: u32, b: u32| ((r * 4899 + g * 9617 + b * 1868 + 8192) >> 14) as u8;
    let expected_colour: Vec<u8> = (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| {
                luma(
                    ((x * 4) % 256) as u32,
                    ((y * 5) % 256) as u32,
                    ((x + y) % 256) as u32,
                )
            })
        })
        .collect();
    let expected_mono: Vec<u8> = (0..h)
        .flat_map(|y| (0..w).map(move |x| ((x + 2 * y) % 256) as u8))
        .collect();

    for (topic, node, expected, encoding) in [
        ("/camera/image_raw", "cam_rgb", &expected_colour, "rgb8"),
        ("/camera/image_bgr", "cam_bgr", &expected_colour, "bgr8"),
        ("/camera/image_mono", "cam_mono", &expected_mono, "mono8"),
    ] {
        let mut cfg = CameraConfig::new(&master.uri(), "/camera");
        cfg.node_name = node.into();
        cfg.image_topic = Some(topic.into());
        cfg.compressed_topic = Some("/camera/image_raw/compressed".into());
        let cam = RosCamera::connect(cfg).await.unwrap();
        let mut frames = cam.frames();
        let f = tokio::time::timeout(WAIT, frames.wait_for(Option::is_some))
            .await
            .unwrap_or_else(|_| panic!("a frame on {topic}; last error {:?}", cam.last_error()))
            .unwrap()
            .clone()
            .unwrap();
        assert_eq!((f.width_px, f.height_px), (w as u32, h as u32));
        assert_eq!(f.source_encoding, encoding);
        assert_eq!(f.frame_id, "camera_optical");
        assert_eq!(&f.pixels, expected, "{topic}");
        let age = SystemTime::now()
            .duration_since(f.stamp)
            .unwrap_or_default();
        assert!(age < Duration::from_secs(2), "stamp {age:?} old");

        let mut info = cam.camera_info();
        let i = tokio::time::timeout(WAIT, info.wait_for(Option::is_some))
            .await
            .unwrap()
            .unwrap()
            .clone()
            .unwrap();
        assert_eq!((i.width_px, i.height_px), (640, 480));
        assert_eq!(
            i.k_px,
            [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]
        );
        assert_eq!(i.distortion_model, "plumb_bob");
        assert_eq!(i.distortion, vec![0.1, -0.2, 0.001, 0.002, 0.0]);

        let mut comp = cam.compressed();
        let c = tokio::time::timeout(WAIT, comp.wait_for(Option::is_some))
            .await
            .unwrap()
            .unwrap()
            .clone()
            .unwrap();
        assert_eq!(c.format, "jpeg");
        assert_eq!(c.data, b"\xff\xd8\xff\xe0fake-jpeg-body\xff\xd9".to_vec());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_arm_is_a_matter_of_configuration() {
    let master = Roscore::start();
    let _peer = Peer::start(&master, &[]);
    // An arm whose action server is not there (a UR's name), without fingers or stop service.
    let joints: Vec<String> = (1..=6).map(|i| format!("j2n6s300_joint_{i}")).collect();
    let names: Vec<&str> = joints.iter().map(String::as_str).collect();
    let mut cfg = LinkConfig::follow_joint_trajectory_arm(
        &master.uri(),
        "/j2n6s300_driver/out/joint_state",
        "/scaled_pos_joint_traj_controller/follow_joint_trajectory",
        &names,
    );
    cfg.node_name = "vlink_ur".into();
    let link = KinovaLink::connect(cfg).await.unwrap();
    let epoch = connected(&link).await.epoch;
    let (times, q) = move_joint1(&link, 0.1, 0.3).await;
    let t0 = Instant::now();
    match link.execute(epoch, &times, &q, None).await {
        Err(LinkError::ActionServerUnavailable { action, detail }) => {
            assert_eq!(
                action,
                "/scaled_pos_joint_traj_controller/follow_joint_trajectory"
            );
            assert_eq!(
                detail,
                "no message on /scaled_pos_joint_traj_controller/follow_joint_trajectory/status within 2s"
            );
        }
        other => panic!(
            "expected ActionServerUnavailable, got {:?}",
            other.map(|g| g.state())
        ),
    }
    assert!(t0.elapsed() >= Duration::from_secs(2));
    assert!(matches!(
        link.grip(epoch, 10.0).await,
        Err(LinkError::NotConfigured(_))
    ));
    let r = link.stop().await;
    assert!(r.service.is_none() && r.finger_cancel.is_none());
    assert!(
        r.cancel.is_ok(),
        "the cancel is published even with no server listening"
    );

    // Joint names the driver does not publish: never connected, and the reason says why.
    let mut cfg = LinkConfig::follow_joint_trajectory_arm(
        &master.uri(),
        "/j2n6s300_driver/out/joint_state",
        "/scaled_pos_joint_traj_controller/follow_joint_trajectory",
        &["shoulder_pan_joint"],
    );
    cfg.node_name = "vlink_wrong".into();
    let link = KinovaLink::connect(cfg).await.unwrap();
    let mut rx = link.connection();
    let c = wait_state(
        &mut rx,
        "refusing the joint state",
        WAIT,
        |c| matches!(&c.state, LinkState::Disconnected { reason } if reason.contains("refused")),
    )
    .await;
    match &c.state {
        LinkState::Disconnected { reason } => assert!(
            reason.starts_with(
                "no joint state on /j2n6s300_driver/out/joint_state yet; the last message was \
                 refused: joint state lacks joint \"shoulder_pan_joint\""
            ),
            "{reason}"
        ),
        other => panic!("{other:?}"),
    }
}
