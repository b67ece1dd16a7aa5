//! Recordings as MCAP: a simulated recovery bundle written as MCAP on Foxglove's schemas, read
//! back into a bundle frame for frame, and a recovery from either gives the same angle.

use std::path::{Path, PathBuf};
use vlink_engine::arms;
use vlink_vision::bundle::{Bundle, HandEyeFile};
use vlink_vision::detect::{DetectorConfig, TagDetector};
use vlink_vision::pipeline;
use vlink_vision::recording::{self, JointsMessage};
use vlink_vision::sim::{SimCell, SimConfig};
use vlink_vision::simulate::{write_run, SimFault};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vlink-rec-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch");
    d
}

/// A simulated run (joint 3 locked at 50 deg, 12 recovery frames) with its calibration.
fn run(root: &Path) -> (Bundle, HandEyeFile) {
    let robot = arms::jaco2();
    let cell = SimCell::new(robot.clone(), SimConfig::default()).expect("cell");
    let det = TagDetector::spawn(&DetectorConfig::default()).expect("detector");
    let fault = SimFault::Locked(vec![(2, 50f64.to_radians())]);
    write_run(&cell, &fault, 25, 12, 3, &det, root).expect("run");
    let cal = Bundle::read(&root.join("calibration")).expect("calibration bundle");
    let (c, _) = pipeline::calibrate_bundle(&robot, &cal, &det, &[], true).expect("calibrate");
    let he = HandEyeFile::new(
        &c.hand_eye,
        Some(c.chosen.clone()),
        Some(&c.intrinsics),
        c.uncertainty.as_ref(),
    )
    .with_rms_px(c.residuals.rms_px);
    (Bundle::read(&root.join("recovery")).expect("recovery"), he)
}

/// A small vlink recording at `path`: the tag and camera as metadata, `frames` PNG-headed frames
/// at log times 10, 11, ... ns, each with its `/joints` reading at its time when `readings`.
fn tiny_recording(path: &Path, frames: u64, readings: bool) {
    let ctx = foxglove::Context::new();
    let w = ctx
        .mcap_writer()
        .create_new_buffered_file(path)
        .expect("create");
    let meta = r#"{"tag": {"family": "tag36h11", "id": 0, "size_m": 0.03}, "camera": {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, "dist": [0.0, 0.0, 0.0, 0.0, 0.0]}}"#;
    w.write_metadata(
        "vlink",
        std::collections::BTreeMap::from([("recording".to_string(), meta.to_string())]),
    )
    .expect("metadata");
    let image = ctx
        .channel_builder("/camera/image")
        .build::<foxglove::messages::CompressedImage>();
    let joints = recording::joints_channel(&ctx).expect("joints channel");
    for i in 0..frames {
        image.log_with_time(
            &foxglove::messages::CompressedImage {
                data: b"\x89PNG\r\n\x1a\n and some pixels".to_vec().into(),
                format: "png".into(),
                ..Default::default()
            },
            10 + i,
        );
        if readings {
            let j = format!(r#"{{"t_secs": {i}.0, "q_measured_deg": [1, 2, 3, 4, 5, {i}]}}"#);
            joints.log_with_meta(
                j.as_bytes(),
                foxglove::PartialMetadata::with_log_time(10 + i),
            );
        }
    }
    w.close().expect("close");
}

#[test]
fn a_bundle_goes_to_mcap_and_back_frame_for_frame_and_recovers_the_same_angle() {
    let root = scratch("roundtrip");
    let (bundle, he) = run(&root);
    let robot = arms::jaco2();
    let out = root.join("recovery.mcap");
    let stats = recording::write_mcap(&bundle, Some(&he), &robot, &out).expect("write");
    assert_eq!(stats.frames, bundle.samples.len());
    assert!(stats.bytes > 0);
    // It will not overwrite a file.
    let again = recording::write_mcap(&bundle, Some(&he), &robot, &out);
    assert!(again.is_err(), "an existing recording was overwritten");

    // What a reader of MCAP finds: each channel with its schema, a message per frame.
    let bytes = std::fs::read(&out).expect("read");
    let mut per_topic: std::collections::BTreeMap<String, (String, String, usize)> =
        Default::default();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        let e = per_topic.entry(m.channel.topic.clone()).or_insert((
            schema.name.clone(),
            m.channel.message_encoding.clone(),
            0,
        ));
        e.2 += 1;
        if m.channel.topic == "/joints" {
            let j: JointsMessage = serde_json::from_slice(&m.data).expect("json");
            assert!(j.q_measured_deg.iter().all(|v| v.is_finite()));
        }
    }
    let n = bundle.samples.len();
    let want = [
        (
            "/camera/calibration",
            "foxglove.CameraCalibration",
            "protobuf",
            1,
        ),
        ("/camera/image", "foxglove.CompressedImage", "protobuf", n),
        ("/joints", "vlink.JointState", "json", n),
        ("/tf", "foxglove.FrameTransforms", "protobuf", n),
    ];
    assert_eq!(per_topic.len(), want.len(), "{per_topic:?}");
    for (topic, schema, encoding, count) in want {
        let got = &per_topic[topic];
        assert_eq!(
            (got.0.as_str(), got.1.as_str(), got.2),
            (schema, encoding, count),
            "{topic}"
        );
    }

    // Back to a bundle: the same frames (byte for byte), times, readings and calibration.
    let back_dir = root.join("back");
    let back_stats = recording::read_mcap(&out, &back_dir).expect("read back");
    assert_eq!(back_stats.frames, n);
    let back = Bundle::read(&back_dir).expect("bundle");
    assert_eq!(back.camera, bundle.camera);
    assert_eq!(back.tag, bundle.tag);
    for (a, b) in bundle.samples.iter().zip(&back.samples) {
        assert_eq!(a.t_secs, b.t_secs);
        assert_eq!(a.q_deg, b.q_deg);
        assert_eq!(
            std::fs::read(bundle.dir.join(&a.image)).expect("a"),
            std::fs::read(back.dir.join(&b.image)).expect("b"),
            "frame {}",
            a.image
        );
    }
    let back_he = HandEyeFile::read(&back.handeye_path()).expect("handeye.json");
    assert_eq!(back_he, he);

    // The same recovery from either.
    let det = TagDetector::spawn(&DetectorConfig::default()).expect("detector");
    let recover = |b: &Bundle| {
        let cell = pipeline::cell_from(b, &he).expect("cell");
        let seen = pipeline::observe_bundle(b, &det, &cell.intrinsics, None).expect("observe");
        pipeline::recover(&robot, &cell, &seen, &[2], pipeline::FaultKind::Locked, 0.1)
            .expect("recover")
    };
    let (a, b) = (recover(&bundle), recover(&back));
    assert_eq!(a, b, "the recording recovers another angle than its bundle");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn what_is_not_a_vlink_recording_is_refused_by_name() {
    let root = scratch("refused");
    let junk = root.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").expect("write");
    let err = recording::read_mcap(&junk, &root.join("b1"))
        .expect_err("junk")
        .to_string();
    assert!(err.contains("junk.mcap"), "{err}");
    // An MCAP file without vlink's metadata (another tool's recording).
    let other = root.join("other.mcap");
    {
        let ctx = foxglove::Context::new();
        let w = ctx
            .mcap_writer()
            .create_new_buffered_file(&other)
            .expect("create");
        let ch = ctx
            .channel_builder("/log")
            .build::<foxglove::messages::Log>();
        ch.log(&foxglove::messages::Log {
            message: "hello".into(),
            ..Default::default()
        });
        w.close().expect("close");
    }
    let err = recording::read_mcap(&other, &root.join("b2"))
        .expect_err("other")
        .to_string();
    assert!(err.contains("not a vlink recording"), "{err}");
    assert!(
        !root.join("b2").join("samples.jsonl").exists(),
        "a bundle was left half-made"
    );
    // A vlink recording whose frame has no reading: refused, and no bundle is left.
    let orphan = root.join("orphan.mcap");
    tiny_recording(&orphan, 1, false);
    let err = recording::read_mcap(&orphan, &root.join("b3"))
        .expect_err("orphan")
        .to_string();
    assert!(err.contains("each frame needs its reading"), "{err}");
    assert!(!root.join("b3").exists(), "a half-made bundle was left");
    // A recording cut short (a disk that filled, a copy interrupted): refused by name, no bundle.
    let bytes = std::fs::read(&orphan).expect("read");
    for keep in [bytes.len() / 3, bytes.len() - 9] {
        let cut = root.join(format!("cut-{keep}.mcap"));
        std::fs::write(&cut, &bytes[..keep]).expect("write");
        let out = root.join(format!("b-cut-{keep}"));
        let err = recording::read_mcap(&cut, &out)
            .expect_err("a recording cut short")
            .to_string();
        assert!(err.contains(&format!("cut-{keep}.mcap")), "{err}");
        assert!(!out.exists(), "a half-made bundle was left: {err}");
    }
    let missing = recording::open(&root.join("nowhere"));
    assert!(missing.is_err());
    let _ = std::fs::remove_dir_all(&root);
}

/// An execution's frames are kept only where the arm held still about them: the commands the
/// same and the readings within 0.06 deg of the nearest from 300 ms before to 100 ms after, none
/// e-stopped; a frame at the edge of the readings is not known still.
#[test]
fn an_executions_frames_at_rest_are_the_ones_with_still_readings_around_them() {
    use vlink_vision::recording::frames_at_rest;
    let ms = 1_000_000u64;
    // Joint states every 10 ms for 2 s: moving until 0.8 s, still until 1.5 s, e-stopped after.
    let readings: Vec<(u64, JointsMessage)> = (0..=200u64)
        .map(|k| {
            let t = k * 10 * ms;
            let secs = t as f64 / 1e9;
            let q1 = if secs < 0.8 { 10.0 * secs } else { 8.0 };
            let mut j = JointsMessage::reading(secs, [q1, 1.0, 2.0, 3.0, 4.0, 5.0]);
            j.q_cmd_deg = Some([q1, 1.0, 2.0, 3.0, 4.0, 5.0]);
            j.estopped = Some(secs > 1.5);
            // A still encoder's noise, within the tolerance.
            j.q_measured_deg[2] += if k % 2 == 0 { 0.025 } else { -0.025 };
            (t, j)
        })
        .collect();
    let frames: Vec<u64> = [0, 250, 400, 850, 1050, 1150, 1200, 1390, 1450, 1700, 2000]
        .iter()
        .map(|t| t * ms)
        .collect();
    let kept = frames_at_rest(&frames, &readings);
    let kept_ms: Vec<u64> = kept.iter().map(|&(i, _)| frames[i] / ms).collect();
    // 850 and 1050: the motion ended 50 and 250 ms before (not yet settled); 1450: the e-stop
    // 50 ms after; 0, 250 and 2000: the edges (and the motion).
    assert_eq!(kept_ms, [1150, 1200, 1390]);
    for &(i, k) in &kept {
        assert!(
            readings[k].0.abs_diff(frames[i]) <= 5 * ms,
            "the nearest reading"
        );
    }
    // A command that changes within the window (an arm creeping at constant readings) is not still.
    let mut creeping = readings.clone();
    for (t, j) in creeping.iter_mut() {
        if let Some(c) = j.q_cmd_deg.as_mut() {
            c[5] += *t as f64 * 1e-12;
        }
    }
    assert!(frames_at_rest(&frames, &creeping).is_empty());
}

/// A recording damaged anywhere (one byte flipped, at each position in turn) is refused with its
/// name or read whole, never a crash and never a request for the memory a corrupted length
/// claims: each chunk's checksum is checked before it is used, and no record may be longer than
/// the file.
#[test]
fn a_damaged_recording_is_refused_by_name_never_a_crash() {
    let root = scratch("damaged");
    let good = root.join("good.mcap");
    tiny_recording(&good, 3, true);
    let stats = recording::read_mcap(&good, &root.join("intact")).expect("the intact recording");
    assert_eq!(stats.frames, 3);
    let bytes = std::fs::read(&good).expect("read");
    let (mut refused, mut read) = (0, 0);
    for at in 0..bytes.len() {
        let mut damaged = bytes.clone();
        damaged[at] ^= 0xff;
        let path = root.join("damaged.mcap");
        std::fs::write(&path, &damaged).expect("write");
        let out = root.join(format!("b-{at}"));
        match recording::read_mcap(&path, &out) {
            Ok(s) => {
                read += 1;
                assert_eq!(
                    s.frames, 3,
                    "byte {at}: a damaged recording read as another"
                );
                let _ = std::fs::remove_dir_all(&out);
            }
            Err(e) => {
                refused += 1;
                assert!(e.to_string().contains("damaged.mcap"), "byte {at}: {e}");
                assert!(!out.exists(), "byte {at}: a half-made bundle was left");
            }
        }
    }
    // The file's checksums cover all but its few framing bytes (the magic's, the footer's
    // offsets): nearly every damaged copy is refused, and the rest read the same.
    eprintln!(
        "{refused} of {} damaged copies refused, {read} read the same",
        bytes.len()
    );
    assert!(
        refused * 100 >= bytes.len() * 95,
        "{refused} of {} damaged copies refused, {read} read",
        bytes.len()
    );
    // Last, as its thread spins on: the `mcap` crate's own reader on a chunk that claims more
    // bytes than it holds never returns (0.25), which is why recording.rs reads the chunks
    // itself; vlink refuses the file. When this fails, the crate has mended it and its reader
    // could do the chunks again.
    let summary = mcap::Summary::read(&bytes)
        .expect("summary")
        .expect("a summary");
    let at = summary.chunk_indexes[0].chunk_start_offset as usize + 1 + 8 + 8 + 8;
    let mut claims_more = bytes.clone();
    let size = u64::from_le_bytes(claims_more[at..at + 8].try_into().expect("8 bytes"));
    claims_more[at..at + 8].copy_from_slice(&(size + 1000).to_le_bytes());
    let path = root.join("claims-more.mcap");
    std::fs::write(&path, &claims_more).expect("write");
    let err = recording::read_mcap(&path, &root.join("b-claims"))
        .expect_err("a chunk that claims more than it holds")
        .to_string();
    assert!(err.contains("damaged chunk"), "{err}");
    let (done, finished) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader};
        let mut reader = LinearReader::new();
        let mut fed = 0;
        while let Some(event) = reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(n)) => {
                    let n = n.min(claims_more.len() - fed);
                    reader.insert(n).copy_from_slice(&claims_more[fed..fed + n]);
                    reader.notify_read(n);
                    fed += n;
                }
                Ok(LinearReadEvent::Record { .. }) => {}
                Err(_) => break,
            }
        }
        let _ = done.send(());
    });
    assert!(
        finished
            .recv_timeout(std::time::Duration::from_secs(2))
            .is_err(),
        "mcap's own reader now returns on a chunk that claims more than it holds"
    );
    let _ = std::fs::remove_dir_all(&root);
}
