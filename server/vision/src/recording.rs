//! Recordings as MCAP (the ROS 2 default bag format, which Foxglove and Lichtblick open): a
//! bundle's frames and readings on Foxglove's well-known schemas, and back to a bundle.
//!
//! Channels:
//! - `/camera/image` (`foxglove.CompressedImage`, protobuf): each frame, PNG as the bundle has it
//!   (lossless, so a recovery from the recording is the recovery from the bundle);
//! - `/camera/calibration` (`foxglove.CameraCalibration`): the nominal intrinsics, with the
//!   first frame;
//! - `/joints` (JSON, its JSON schema `vlink.JointState`): the encoder readings of each frame,
//!   actuator degrees;
//! - `/tf` (`foxglove.FrameTransforms`): with each frame, the arm's frame tree from the forward
//!   kinematics at the readings, named as the server's URDF names its links (`base_link`,
//!   `link_1` .. `link_6`, `tool_frame`, each in its parent's frame, so Foxglove's 3D panel draws
//!   the URDF on it), and with a calibration the base to the `camera` and the tool to the `tag`.
//!
//! The live Foxglove endpoint (`vlink serve --foxglove-addr`) and the recordings of executions
//! use the same builders ([`link_transforms`], [`calibration_transforms`], [`camera_calibration`],
//! [`JointsMessage`]), so a recording and the live cell look the same in Foxglove.
//!
//! The MCAP metadata record `vlink` holds what a bundle needs besides: the tag (`tag`, as
//! `tag.json`), the nominal intrinsics (`camera`, as `camera.yaml`'s fields) and, when there is
//! one, the calibration (`handeye`, as `handeye.json`).

use crate::bundle::{Bundle, HandEyeFile, TagSpec};
use crate::error::VisionError;
use foxglove::messages::{
    CameraCalibration, CompressedImage, FrameTransform, FrameTransforms, Quaternion, Timestamp,
    Vector3,
};
use nalgebra::Isometry3;
use prost::Message as _;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use vlink_engine::camera::Intrinsics;
use vlink_engine::Robot;

/// The camera frame's id in the transforms and the images.
pub const CAMERA_FRAME: &str = "camera";
/// The arm's base frame (the URDF's root link).
pub const BASE_FRAME: &str = "base_link";
/// The tool's frame (the URDF's last link).
pub const TOOL_FRAME: &str = vlink_engine::urdf::TOOL_LINK;
/// The tag's frame, on the tool.
pub const TAG_FRAME: &str = "tag";

/// What a recording holds, once written or read.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RecordingStats {
    /// Camera frames.
    pub frames: usize,
    /// Bytes of the MCAP file.
    pub bytes: u64,
}

/// One `/joints` message. A recovery's recording has the readings of its frames; the live
/// endpoint and an execution's recording have every joint state the arm reports, with what was
/// commanded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointsMessage {
    /// The reading's time, s (the bundle's or the arm's clock).
    pub t_secs: f64,
    /// Encoder readings, actuator degrees.
    pub q_measured_deg: [f64; 6],
    /// The commanded angles, actuator degrees (live and executions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q_cmd_deg: Option<[f64; 6]>,
    /// The arm is moving (live and executions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moving: Option<bool>,
    /// The arm is e-stopped (live and executions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estopped: Option<bool>,
    /// The plan it is running, if any (live and executions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub executing: Option<String>,
}

impl JointsMessage {
    /// A frame's reading (what a recovery's recording has).
    pub fn reading(t_secs: f64, q_measured_deg: [f64; 6]) -> Self {
        Self {
            t_secs,
            q_measured_deg,
            q_cmd_deg: None,
            moving: None,
            estopped: None,
            executing: None,
        }
    }
}

/// `/joints`'s JSON schema.
pub const JOINTS_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"vlink.JointState","description":"The arm's joint state, actuator degrees","type":"object","properties":{"t_secs":{"type":"number","description":"the reading's time, s"},"q_measured_deg":{"type":"array","items":{"type":"number"},"minItems":6,"maxItems":6,"description":"encoder readings, joints 1 to 6, actuator degrees"},"q_cmd_deg":{"type":"array","items":{"type":"number"},"minItems":6,"maxItems":6,"description":"commanded angles, joints 1 to 6, actuator degrees"},"moving":{"type":"boolean"},"estopped":{"type":"boolean"},"executing":{"type":"string","description":"the plan being run"}},"required":["t_secs","q_measured_deg"]}"#;

/// The `/joints` channel on `ctx` (JSON with [`JOINTS_SCHEMA`]).
pub fn joints_channel(
    ctx: &std::sync::Arc<foxglove::Context>,
) -> Result<std::sync::Arc<foxglove::RawChannel>, foxglove::FoxgloveError> {
    ctx.channel_builder("/joints")
        .message_encoding("json")
        .schema(foxglove::Schema::new(
            "vlink.JointState",
            "jsonschema",
            JOINTS_SCHEMA.as_bytes().to_vec(),
        ))
        .build_raw()
}

/// The `vlink` metadata record's `recording` entry: what a bundle needs besides the frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Meta {
    tag: TagSpec,
    camera: Intrinsics,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    handeye: Option<HandEyeFile>,
}

/// The `vlink` metadata record's `recording` entry (JSON) for a recording made elsewhere (the
/// server's executions): the tag, the camera's nominal intrinsics, the calibration in use.
pub fn meta_json(
    tag: &TagSpec,
    camera: &Intrinsics,
    handeye: Option<&HandEyeFile>,
) -> Result<String, serde_json::Error> {
    serde_json::to_string(&Meta {
        tag: tag.clone(),
        camera: *camera,
        handeye: handeye.cloned(),
    })
}

/// An execution's recording has the arm's joint states at their own rate, not one a frame: a
/// frame is kept when the joint states from [`AT_REST_BEFORE_NS`] before it to
/// [`AT_REST_AFTER_NS`] after it agree: the commands the same (the arm told to hold, and settled
/// since), the encoder readings within [`AT_REST_DEG`] of the one nearest the frame, none
/// e-stopped. (The arm's own `moving` flag is not used: an arm holding still inside a plan
/// reports it moving.)
pub const AT_REST_BEFORE_NS: u64 = 300_000_000;
/// See [`AT_REST_BEFORE_NS`].
pub const AT_REST_AFTER_NS: u64 = 100_000_000;
/// How far the readings about a frame at rest may be from the nearest one, deg (encoders are
/// noisy: the simulated ones by a few hundredths of a degree; the commands tell motion).
pub const AT_REST_DEG: f64 = 0.06;

/// For each frame (its log time, ns) the reading it goes with, when the arm was at rest about it
/// (see [`AT_REST_BEFORE_NS`]): the index of the reading nearest in time. `readings` in
/// log-time order.
pub fn frames_at_rest(frames_ns: &[u64], readings: &[(u64, JointsMessage)]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (i, &t) in frames_ns.iter().enumerate() {
        let lo = readings.partition_point(|(tr, _)| *tr + AT_REST_BEFORE_NS < t);
        let hi = readings.partition_point(|(tr, _)| *tr <= t + AT_REST_AFTER_NS);
        let around = &readings[lo..hi];
        // Readings on both sides, the window's start included: a frame at the edge of the
        // recording is not known at rest.
        let covered = around
            .first()
            .is_some_and(|(tr, _)| *tr + AT_REST_BEFORE_NS <= t + 20_000_000);
        let after = around.iter().any(|(tr, _)| *tr >= t);
        if !(covered && after) {
            continue;
        }
        let nearest = (lo..hi)
            .min_by_key(|&k| readings[k].0.abs_diff(t))
            .expect("readings around the frame");
        let near = &readings[nearest].1;
        let still = around.iter().all(|(_, j)| {
            j.estopped != Some(true)
                && j.q_measured_deg.iter().all(|v| v.is_finite())
                && match (j.q_cmd_deg, near.q_cmd_deg) {
                    (Some(a), Some(b)) => a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-9),
                    (None, None) => true,
                    _ => false,
                }
                && j.q_measured_deg
                    .iter()
                    .zip(&near.q_measured_deg)
                    .all(|(a, b)| (a - b).abs() <= AT_REST_DEG)
        });
        if still {
            out.push((i, nearest));
        }
    }
    out
}

fn io(path: &Path, e: impl std::fmt::Display) -> VisionError {
    VisionError::Io {
        path: path.to_string_lossy().into(),
        detail: e.to_string(),
    }
}

fn format(path: &Path, detail: impl Into<String>) -> VisionError {
    VisionError::Format {
        path: path.to_string_lossy().into(),
        detail: detail.into(),
    }
}

/// The frame's time as a message stamp: the same nanoseconds as its log time.
/// A Foxglove time stamp for `t_secs` (s; negative is 0).
pub fn stamp(t_secs: f64) -> Timestamp {
    let n = nanos(t_secs);
    Timestamp::new((n / 1_000_000_000) as u32, (n % 1_000_000_000) as u32)
}

/// `t_secs` (s) in whole nanoseconds (negative is 0).
pub fn nanos(t_secs: f64) -> u64 {
    (t_secs.max(0.0) * 1e9).round() as u64
}

/// `parent_from_child` as a Foxglove transform at `at` (s).
pub fn transform(parent: &str, child: &str, t: &Isometry3<f64>, at: f64) -> FrameTransform {
    let v = t.translation.vector;
    let q = t.rotation.into_inner().coords; // x, y, z, w
    FrameTransform {
        timestamp: Some(stamp(at)),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(Vector3 {
            x: v.x,
            y: v.y,
            z: v.z,
        }),
        rotation: Some(Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        }),
    }
}

/// The arm's frame tree at actuator angles `q_rad`, each link in its parent's frame as the
/// URDF chains them: `base_link` to `link_1`, ..., `link_5` to `link_6`, `link_6` to
/// `tool_frame`. Composed, they give the engine's forward kinematics.
pub fn link_transforms(
    robot: &Robot,
    q_rad: &vlink_engine::robot::Joints,
    at: f64,
) -> Vec<FrameTransform> {
    let mut out = Vec::with_capacity(robot.joints.len() + 1);
    let mut parent = BASE_FRAME.to_string();
    for (i, (j, &q)) in robot.joints.iter().zip(q_rad).enumerate() {
        let child = format!("link_{}", i + 1);
        let parent_from_child =
            j.parent_from_joint * nalgebra::UnitQuaternion::from_axis_angle(&j.axis, q);
        out.push(transform(&parent, &child, &parent_from_child, at));
        parent = child;
    }
    out.push(transform(&parent, TOOL_FRAME, &robot.flange_from_tool, at));
    out
}

/// A calibration's two transforms: the base to the `camera`, the tool to the `tag`.
pub fn calibration_transforms(
    hand_eye: &vlink_engine::handeye::HandEye,
    at: f64,
) -> [FrameTransform; 2] {
    [
        transform(BASE_FRAME, CAMERA_FRAME, &hand_eye.base_from_camera, at),
        transform(TOOL_FRAME, TAG_FRAME, &hand_eye.tool_from_tag, at),
    ]
}

/// The camera's intrinsics as `foxglove.CameraCalibration` (plumb_bob), at `at` (s).
pub fn camera_calibration(k: &Intrinsics, at: f64) -> CameraCalibration {
    CameraCalibration {
        timestamp: Some(stamp(at)),
        frame_id: CAMERA_FRAME.into(),
        width: k.width,
        height: k.height,
        distortion_model: "plumb_bob".into(),
        d: k.dist.to_vec(),
        k: vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

/// Writes `bundle` (and its calibration `handeye`, when given) as an MCAP file at `out`, zstd
/// chunks; `robot` gives the transforms. `out` must not exist.
pub fn write_mcap(
    bundle: &Bundle,
    handeye: Option<&HandEyeFile>,
    robot: &Robot,
    out: &Path,
) -> Result<RecordingStats, VisionError> {
    let hand_eye = handeye
        .map(|h| h.hand_eye().map_err(|e| format(out, e)))
        .transpose()?;
    let ctx = foxglove::Context::new();
    let opts = foxglove::McapWriteOptions::new()
        .compression(Some(foxglove::McapCompression::Zstd))
        .compression_threads(0);
    let file = ctx
        .mcap_writer_with_options(opts)
        .create_new_buffered_file(out)
        .map_err(|e| io(out, e))?;
    let images = ctx
        .channel_builder("/camera/image")
        .build::<CompressedImage>();
    let calibration = ctx
        .channel_builder("/camera/calibration")
        .build::<CameraCalibration>();
    let tf = ctx.channel_builder("/tf").build::<FrameTransforms>();
    let joints = joints_channel(&ctx).map_err(|e| io(out, e))?;
    let meta = Meta {
        tag: bundle.tag.clone(),
        camera: bundle.camera,
        handeye: handeye.cloned(),
    };
    let meta_json = serde_json::to_string(&meta).map_err(|e| format(out, e.to_string()))?;
    file.write_metadata(
        "vlink",
        BTreeMap::from([("recording".to_string(), meta_json)]),
    )
    .map_err(|e| io(out, e))?;
    let k = &bundle.camera;
    for (i, s) in bundle.samples.iter().enumerate() {
        let png_path = bundle.dir.join(&s.image);
        let png = std::fs::read(&png_path).map_err(|e| io(&png_path, e))?;
        let at = nanos(s.t_secs);
        if i == 0 {
            calibration.log_with_time(&camera_calibration(k, s.t_secs), at);
        }
        images.log_with_time(
            &CompressedImage {
                timestamp: Some(stamp(s.t_secs)),
                frame_id: CAMERA_FRAME.into(),
                data: png.into(),
                format: "png".into(),
            },
            at,
        );
        let message = JointsMessage::reading(s.t_secs, s.q_deg);
        let bytes = serde_json::to_vec(&message).map_err(|e| format(out, e.to_string()))?;
        joints.log_with_meta(&bytes, foxglove::PartialMetadata::with_log_time(at));
        let q = s.q_deg.map(f64::to_radians);
        let mut transforms = link_transforms(robot, &q, s.t_secs);
        if let Some(he) = &hand_eye {
            transforms.extend(calibration_transforms(he, s.t_secs));
        }
        tf.log_with_time(&FrameTransforms { transforms }, at);
    }
    let mut w = file.close().map_err(|e| io(out, e))?;
    std::io::Write::flush(&mut w).map_err(|e| io(out, e))?;
    drop(w);
    let bytes = std::fs::metadata(out).map_err(|e| io(out, e))?.len();
    Ok(RecordingStats {
        frames: bundle.samples.len(),
        bytes,
    })
}

/// Reads an MCAP recording written by [`write_mcap`] into a new bundle at `dir` (which must not
/// hold one), with its `handeye.json` when the recording has a calibration. Frames pair with the
/// readings of the same log time.
pub fn read_mcap(mcap: &Path, dir: &Path) -> Result<RecordingStats, VisionError> {
    let existed = dir.exists();
    let result = read_mcap_into(mcap, dir);
    if result.is_err() && !existed {
        // Nothing half-made is left behind.
        let _ = std::fs::remove_dir_all(dir);
    }
    result
}

/// One record of an MCAP file that [`each_record`] hands on.
enum Item<'a> {
    /// A metadata record.
    Metadata(&'a mcap::records::Metadata),
    /// A message, on its channel's topic.
    Message {
        topic: &'a str,
        log_time: u64,
        data: &'a [u8],
    },
}

/// The most a chunk of a recording may hold uncompressed (the SDK writes chunks of a few MB).
const MAX_CHUNK_BYTES: u64 = 256 << 20;

/// Reads the MCAP file `path` from start to end a piece at a time (a 10-minute recording is
/// hundreds of megabytes: it is never held whole), handing each metadata record and each message
/// with its channel's topic to `on`.
///
/// A damaged file is refused, not read and never a hang: the data and summary sections'
/// checksums are checked, no more is read than the file holds (a corrupted length is not a
/// request for that much memory), and the chunks are decompressed
/// here, bounded by the size their header states and checked against their checksum. (mcap
/// 0.25's own reader loops forever on a chunk that claims more than it holds: see the test
/// `a_damaged_recording_is_refused_by_name_never_a_crash`.)
fn each_record(
    path: &Path,
    mut on: impl FnMut(Item<'_>) -> Result<(), VisionError>,
) -> Result<(), VisionError> {
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    use std::io::Read as _;
    let file = std::fs::File::open(path).map_err(|e| io(path, e))?;
    let file_bytes = file.metadata().map_err(|e| io(path, e))?.len();
    let mut file = std::io::BufReader::with_capacity(1 << 18, file);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(usize::try_from(file_bytes).unwrap_or(usize::MAX)),
    );
    let mut topics: std::collections::HashMap<u16, String> = std::collections::HashMap::new();
    let mut read_bytes: u64 = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| format(path, e.to_string()))? {
            LinearReadEvent::ReadRequest(need) => {
                // Never more than the file has left (and one byte more, to see its end).
                let left = file_bytes.saturating_sub(read_bytes);
                let want = need.min(
                    usize::try_from(left)
                        .unwrap_or(usize::MAX)
                        .saturating_add(1),
                );
                let n = file
                    .read(reader.insert(want.max(1)))
                    .map_err(|e| io(path, e))?;
                read_bytes += n as u64;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record =
                    mcap::parse_record(opcode, data).map_err(|e| format(path, e.to_string()))?;
                if let mcap::records::Record::Chunk { header, data } = record {
                    for_each_in_chunk(path, &header, &data, |r| {
                        dispatch(path, r, &mut topics, &mut on)
                    })?;
                } else {
                    dispatch(path, record, &mut topics, &mut on)?;
                }
            }
        }
    }
    Ok(())
}

/// The records of a chunk: decompressed (zstd, or none) to the size its header states, no more,
/// and checked against its checksum.
fn for_each_in_chunk(
    path: &Path,
    header: &mcap::records::ChunkHeader,
    data: &[u8],
    mut each: impl FnMut(mcap::records::Record<'_>) -> Result<(), VisionError>,
) -> Result<(), VisionError> {
    let damaged = |detail: String| format(path, format!("a damaged chunk: {detail}"));
    if header.uncompressed_size > MAX_CHUNK_BYTES {
        return Err(damaged(format!(
            "it claims {} bytes uncompressed, more than the {} MB vlink reads",
            header.uncompressed_size,
            MAX_CHUNK_BYTES >> 20
        )));
    }
    let size = header.uncompressed_size as usize;
    let records: std::borrow::Cow<'_, [u8]> = match header.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(data),
        "zstd" => std::borrow::Cow::Owned(
            zstd::bulk::decompress(data, size).map_err(|e| damaged(e.to_string()))?,
        ),
        other => {
            return Err(format(
                path,
                format!("a chunk compressed with {other:?}: vlink reads zstd or uncompressed"),
            ))
        }
    };
    if records.len() != size {
        return Err(damaged(format!(
            "it holds {} bytes, its header says {size}",
            records.len()
        )));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&records) != header.uncompressed_crc {
        return Err(damaged("its checksum does not match".into()));
    }
    let mut rest: &[u8] = &records;
    while !rest.is_empty() {
        let (op, len) = match rest {
            [op, l0, l1, l2, l3, l4, l5, l6, l7, ..] => (
                *op,
                u64::from_le_bytes([*l0, *l1, *l2, *l3, *l4, *l5, *l6, *l7]),
            ),
            _ => return Err(damaged("a record cut short".into())),
        };
        let body = usize::try_from(len)
            .ok()
            .and_then(|len| rest.get(9..9usize.checked_add(len)?))
            .ok_or_else(|| damaged("a record longer than its chunk".into()))?;
        rest = &rest[9 + body.len()..];
        each(mcap::parse_record(op, body).map_err(|e| format(path, e.to_string()))?)?;
    }
    Ok(())
}

/// One record: a channel remembered, metadata and messages handed to `on`.
fn dispatch(
    path: &Path,
    record: mcap::records::Record<'_>,
    topics: &mut std::collections::HashMap<u16, String>,
    on: &mut impl FnMut(Item<'_>) -> Result<(), VisionError>,
) -> Result<(), VisionError> {
    match record {
        mcap::records::Record::Channel(c) => {
            topics.insert(c.id, c.topic);
        }
        mcap::records::Record::Metadata(m) => on(Item::Metadata(&m))?,
        mcap::records::Record::Message { header, data } => {
            let topic = topics.get(&header.channel_id).ok_or_else(|| {
                format(
                    path,
                    format!(
                        "a message on channel {} before the channel's record",
                        header.channel_id
                    ),
                )
            })?;
            on(Item::Message {
                topic,
                log_time: header.log_time,
                data: &data,
            })?;
        }
        _ => {}
    }
    Ok(())
}

/// A `/camera/image` message.
fn image_of(mcap: &Path, data: &[u8]) -> Result<CompressedImage, VisionError> {
    CompressedImage::decode(data).map_err(|e| format(mcap, format!("/camera/image: {e}")))
}

fn read_mcap_into(mcap: &Path, dir: &Path) -> Result<RecordingStats, VisionError> {
    let file_bytes = std::fs::metadata(mcap).map_err(|e| io(mcap, e))?.len();
    // The first pass: the metadata (before or after the messages), the frames' times and
    // formats, the readings. The images are read again, one at a time, by the second.
    let mut meta: Option<Result<Meta, String>> = None;
    let mut execution = false;
    let mut frames: Vec<(u64, String)> = Vec::new();
    let mut readings: Vec<(u64, JointsMessage)> = Vec::new();
    each_record(mcap, |item| {
        match item {
            Item::Metadata(m) if m.name == "vlink" => {
                execution = m.metadata.get("kind").map(String::as_str) == Some("execution");
                meta = Some(match m.metadata.get("recording") {
                    None => Err("its vlink metadata has no recording entry".into()),
                    Some(text) => {
                        serde_json::from_str(text).map_err(|e| format!("its vlink metadata: {e}"))
                    }
                });
            }
            Item::Metadata(_) => {}
            Item::Message {
                topic: "/camera/image",
                log_time,
                data,
            } => frames.push((log_time, image_of(mcap, data)?.format)),
            Item::Message {
                topic: "/joints",
                log_time,
                data,
            } => readings.push((
                log_time,
                serde_json::from_slice(data).map_err(|e| format(mcap, format!("/joints: {e}")))?,
            )),
            Item::Message { .. } => {}
        }
        Ok(())
    })?;
    let meta = match meta {
        Some(m) => m.map_err(|e| format(mcap, e))?,
        None => {
            return Err(format(
                mcap,
                "not a vlink recording: no vlink metadata (the tag and the camera)",
            ))
        }
    };
    if frames.is_empty() {
        return Err(format(
            mcap,
            "no /camera/image frames in it: nothing to calibrate or recover from",
        ));
    }
    if let Some((_, f)) = frames
        .iter()
        .find(|(_, f)| f != "png" && !(execution && f == "jpeg"))
    {
        return Err(format(
            mcap,
            format!("/camera/image: {f} frames; vlink reads png (and an execution's jpeg)"),
        ));
    }
    // Which frames go into the bundle, each with its reading (an index into `readings`).
    let chosen: Vec<(usize, usize)> = if execution {
        readings.sort_by_key(|(t, _)| *t);
        let times: Vec<u64> = frames.iter().map(|(t, _)| *t).collect();
        let pairs = frames_at_rest(&times, &readings);
        if pairs.is_empty() {
            return Err(format(
                mcap,
                format!(
                    "none of its {} camera frames was taken with the arm at rest (the joint states from {} ms before a frame to {} ms after it all still): nothing to calibrate or recover from",
                    frames.len(),
                    AT_REST_BEFORE_NS / 1_000_000,
                    AT_REST_AFTER_NS / 1_000_000
                ),
            ));
        }
        pairs
    } else {
        // A recovery's: each frame with the reading logged at its time (the writer logs them
        // together), every frame.
        if frames.len() != readings.len() {
            return Err(format(
                mcap,
                format!(
                    "{} frames but {} /joints readings: each frame needs its reading",
                    frames.len(),
                    readings.len()
                ),
            ));
        }
        for ((t_image, _), (t_joints, j)) in frames.iter().zip(&readings) {
            if t_image != t_joints {
                return Err(format(
                    mcap,
                    format!("the frame at {t_image} ns has no /joints reading at its time"),
                ));
            }
            if !j.t_secs.is_finite() || j.q_measured_deg.iter().any(|v| !v.is_finite()) {
                return Err(format(mcap, "/joints: a non-finite number"));
            }
        }
        (0..frames.len()).map(|i| (i, i)).collect()
    };
    // The second pass: the chosen frames into the bundle, in order.
    // Times from the earliest frame (a wall clock stepped back mid-run gives no negative time).
    let t0 = frames.iter().map(|(t, _)| *t).min().unwrap_or(0);
    let mut w = crate::bundle::BundleWriter::create(dir, &meta.camera, &meta.tag)?;
    let mut next = chosen.iter().peekable();
    let mut index = 0usize;
    each_record(mcap, |item| {
        let Item::Message {
            topic: "/camera/image",
            log_time,
            data,
        } = item
        else {
            return Ok(());
        };
        let i = index;
        index += 1;
        let Some(&(_, k)) = next.next_if(|(f, _)| *f == i) else {
            return Ok(());
        };
        let img = image_of(mcap, data)?;
        if execution {
            let t_secs = log_time.saturating_sub(t0) as f64 / 1e9;
            let q = readings[k].1.q_measured_deg;
            if img.format == "png" {
                w.push_png(&img.data, t_secs, q)
            } else {
                let image = crate::image::GrayImage::decode(&img.data)
                    .map_err(|e| format(mcap, format!("/camera/image at {log_time} ns: {e}")))?;
                w.push(&image, t_secs, q)
            }
        } else {
            let j = &readings[k].1;
            w.push_png(&img.data, j.t_secs, j.q_measured_deg)
        }
    })?;
    if next.peek().is_some() {
        return Err(format(
            mcap,
            "the file changed while it was read (fewer frames the second time)",
        ));
    }
    if let Some(he) = &meta.handeye {
        he.write(&dir.join("handeye.json"))?;
    }
    Ok(RecordingStats {
        frames: chosen.len(),
        bytes: file_bytes,
    })
}

/// A bundle to read: the directory given, or for an MCAP recording a scratch copy as a bundle
/// (removed when this is dropped).
pub struct Opened {
    /// The bundle's directory.
    pub dir: std::path::PathBuf,
    scratch: bool,
}

impl Drop for Opened {
    fn drop(&mut self) {
        if self.scratch {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// `path` as a bundle: a directory is one; a file is read as an MCAP recording into a scratch
/// bundle.
pub fn open(path: &Path) -> Result<Opened, VisionError> {
    if path.is_dir() {
        return Ok(Opened {
            dir: path.to_path_buf(),
            scratch: false,
        });
    }
    if !path.is_file() {
        return Err(io(path, "no such bundle directory or MCAP recording"));
    }
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "vlink-recording-{}-{}",
        std::process::id(),
        N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let opened = Opened {
        dir: dir.clone(),
        scratch: true,
    };
    let _ = std::fs::remove_dir_all(&dir);
    read_mcap(path, &dir)?;
    Ok(opened)
}
