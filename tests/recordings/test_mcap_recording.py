"""Recordings from the real server, opened as MCAP by Python's own MCAP reader (the `mcap`
package with its protobuf decoder for Foxglove's schemas), not by vlink.

The server (VLINK_BIN, default target/release/vlink) runs the simulated cell; the trainer locks
joint 3 at 50 deg, the technician confirms it and recovers the angle; the recording is fetched
as MCAP. Each channel must be there with its schema, the frames must decode, and `vlink recover`
on the MCAP file must give the angle it gives on the same recording's bundle.

Then the technician accepts the angle and runs the paper's A to B: the execution's recording
(`plan-N`) must hold every live channel (the camera as JPEG, its overlay, the joint states with
what was commanded, the frame tree, the plan preview, the workflow's events) over the run.
"""
import io
import json
import os
import struct
import subprocess
import sys
import tarfile
import tempfile
import time
import unittest
import urllib.error
import urllib.request

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BIN = os.environ.get("VLINK_BIN", os.path.join(ROOT, "target", "release", "vlink"))
PASSWORD = "recordings password"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# The arm's frame tree as the server's URDF names its links, and the calibration's two frames.
URDF_TREE = {("base_link", "link_1"), ("link_1", "link_2"), ("link_2", "link_3"), ("link_3", "link_4"),
             ("link_4", "link_5"), ("link_5", "link_6"), ("link_6", "tool_frame")}
CALIBRATION = {("base_link", "camera"), ("tool_frame", "tag")}


class Server:
    def __init__(self):
        self.data = tempfile.mkdtemp(prefix="vlink-mcap-")
        for user, role in (("tech", "technician"), ("train", "trainer")):
            subprocess.run([BIN, "user", "add", user, "--role", role, "--data-dir", self.data],
                           input=PASSWORD + "\n", text=True, check=True, capture_output=True)
        self.log = open(os.path.join(self.data, "server.log"), "w")
        self.proc = subprocess.Popen(
            [BIN, "serve", "--addr", "127.0.0.1:0", "--data-dir", self.data, "--time-scale", "5"],
            stdout=subprocess.PIPE, stderr=self.log, text=True)
        line = self.proc.stdout.readline()
        if "vlink serving on" not in line:
            raise RuntimeError("vlink serve did not start: %r" % line)
        self.base = line.split("vlink serving on", 1)[1].strip()

    def stop(self):
        self.proc.kill()
        self.proc.wait()
        self.log.close()

    def call(self, method, path, body=None, token=None, headers=None, raw=False):
        req = urllib.request.Request(self.base + path, method=method,
                                     data=None if body is None else json.dumps(body).encode())
        req.add_header("Content-Type", "application/json")
        if token:
            req.add_header("Authorization", "Bearer " + token)
        for k, v in (headers or {}).items():
            req.add_header(k, v)
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                data = r.read()
                return r.status, r.headers, (data if raw else json.loads(data or b"null"))
        except urllib.error.HTTPError as e:
            data = e.read()
            return e.code, e.headers, json.loads(data or b"null")

    def login(self, user):
        s, _, b = self.call("POST", "/api/session", {"user": user, "password": PASSWORD})
        assert s == 200, b
        return b["token"]

    def phase(self, token):
        return self.call("GET", "/api/state", token=token)[2]["workflow"]["phase"]

    def wait_phase(self, token, want, secs=20):
        end = time.monotonic() + secs
        while time.monotonic() < end:
            p = self.phase(token)
            if p == want:
                return p
            time.sleep(0.05)
        return self.phase(token)


def recover_json(path):
    out = subprocess.run([BIN, "recover", path, "--joint", "3", "--json"],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise AssertionError("vlink recover %s: %s" % (path, out.stderr))
    return json.loads(out.stdout)


class McapRecordingTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = Server()
        cls.scratch = tempfile.mkdtemp(prefix="vlink-mcap-out-")
        try:
            s = cls.server
            tech, train = s.login("tech"), s.login("train")
            st, _, b = s.call("POST", "/api/calibration/hand-eye", {}, tech)
            assert st == 200, b
            st, _, b = s.call("POST", "/api/faults", {"joint": 3, "kind": "locked", "angle_deg": 50}, train)
            assert st == 200, b
            assert s.wait_phase(tech, "fault_suspected") == "fault_suspected"
            st, _, b = s.call("POST", "/api/fault/confirm", {"joint": 3}, tech)
            assert st == 200, b
            st, _, b = s.call("POST", "/api/calibration/hand-eye", {}, tech)
            assert st == 200, b
            st, _, rec = s.call("POST", "/api/recovery", {}, tech)
            assert st == 200, rec
            cls.tech, cls.recovery = tech, rec
            cls.recording = rec["recording"]
            st, headers, cls.mcap_bytes = s.call(
                "GET", "/api/recordings/%s?format=mcap" % cls.recording, token=tech, raw=True)
            assert st == 200, (st, cls.mcap_bytes[:200])
            cls.mcap_headers = headers
            cls.mcap_path = os.path.join(cls.scratch, cls.recording + ".mcap")
            with open(cls.mcap_path, "wb") as f:
                f.write(cls.mcap_bytes)
        except BaseException:
            cls.server.stop()
            raise

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()

    def test_the_recording_is_mcap_with_every_channel_on_its_schema(self):
        self.assertEqual(self.mcap_headers.get("Content-Type"), "application/x-mcap")
        self.assertTrue(self.mcap_bytes.startswith(b"\x89MCAP0\r\n"), self.mcap_bytes[:8])
        reader = make_reader(io.BytesIO(self.mcap_bytes), decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding, c.message_encoding)
                  for c in summary.channels.values()}
        self.assertEqual(topics, {
            "/camera/image": ("foxglove.CompressedImage", "protobuf", "protobuf"),
            "/camera/calibration": ("foxglove.CameraCalibration", "protobuf", "protobuf"),
            "/tf": ("foxglove.FrameTransforms", "protobuf", "protobuf"),
            "/joints": ("vlink.JointState", "jsonschema", "json"),
        })
        counts = summary.statistics.channel_message_counts
        by_topic = {summary.channels[cid].topic: n for cid, n in counts.items()}
        frames = by_topic["/camera/image"]
        self.assertGreaterEqual(frames, 2)
        self.assertEqual(by_topic["/joints"], frames)
        self.assertEqual(by_topic["/tf"], frames)
        self.assertEqual(by_topic["/camera/calibration"], 1)
        # Chunks compressed (zstd).
        self.assertTrue(all(ci.compression == "zstd" for ci in summary.chunk_indexes), summary.chunk_indexes[:2])

        cal = None
        images = 0
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/camera/calibration", "/camera/image", "/tf"]):
            if channel.topic == "/camera/calibration":
                cal = decoded
                self.assertEqual((decoded.width, decoded.height), (640, 480))
                self.assertEqual(len(decoded.K), 9)   # Foxglove's field names: K, P, D
                self.assertEqual(len(decoded.P), 12)
                self.assertEqual(len(decoded.D), 5)
                self.assertEqual(decoded.frame_id, "camera")
            elif channel.topic == "/camera/image":
                images += 1
                self.assertEqual(decoded.format, "png")
                self.assertTrue(decoded.data.startswith(PNG_MAGIC))
                width, height = struct.unpack(">II", decoded.data[16:24])   # the PNG's IHDR
                self.assertEqual((width, height), (640, 480))
                self.assertEqual(decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos, message.log_time)
            else:
                pairs = {(t.parent_frame_id, t.child_frame_id) for t in decoded.transforms}
                self.assertEqual(pairs, URDF_TREE | CALIBRATION)
                for t in decoded.transforms:
                    q = t.rotation
                    self.assertAlmostEqual(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2, 1.0, places=9)
        self.assertIsNotNone(cal, "no camera calibration message")
        self.assertEqual(images, frames)
        joints = 0
        for schema, channel, message in make_reader(io.BytesIO(self.mcap_bytes)).iter_messages(topics=["/joints"]):
            j = json.loads(message.data)
            self.assertEqual(len(j["q_measured_deg"]), 6)
            self.assertTrue(all(isinstance(v, float) for v in j["q_measured_deg"]))
            joints += 1
        self.assertEqual(joints, frames)

    def test_vlink_recovers_the_same_angle_from_the_mcap_as_from_its_bundle(self):
        st, headers, tar = self.server.call("GET", "/api/recordings/%s" % self.recording, token=self.tech, raw=True)
        self.assertEqual(st, 200)
        self.assertEqual(headers.get("Content-Type"), "application/x-tar")
        with tarfile.open(fileobj=io.BytesIO(tar)) as t:
            names = t.getnames()
            self.assertFalse(any(n.endswith(".mcap") for n in names), names)
            self.assertTrue(all(n == self.recording or n.startswith(self.recording + "/") for n in names), names)
            self.assertFalse(any(".." in n.split("/") or n.startswith("/") for n in names), names)
            t.extractall(self.scratch)
        from_bundle = recover_json(os.path.join(self.scratch, self.recording))
        from_mcap = recover_json(self.mcap_path)
        self.assertEqual(from_mcap["angle_deg"], from_bundle["angle_deg"], (from_mcap, from_bundle))
        self.assertAlmostEqual(from_mcap["angle_deg"], 50.0, delta=0.15)

    def test_the_format_is_asked_for_by_accept_and_bad_asks_are_refused(self):
        s = self.server
        st, headers, body = s.call("GET", "/api/recordings/%s" % self.recording, token=self.tech,
                                   headers={"Accept": "application/x-mcap"}, raw=True)
        self.assertEqual(st, 200)
        self.assertEqual(body, self.mcap_bytes)
        st, _, body = s.call("GET", "/api/recordings/%s?format=zip" % self.recording, token=self.tech)
        self.assertEqual(st, 400)
        self.assertIn("bundle or mcap", body["detail"])
        st, _, body = s.call("GET", "/api/recordings/rec-999?format=mcap", token=self.tech)
        self.assertEqual(st, 404, body)
        st, _, body = s.call("GET", "/api/recordings/%s?format=mcap" % self.recording)
        self.assertEqual(st, 401, body)


class ExecutionRecordingTest(unittest.TestCase):
    """The paper's A to B after the recovery, and its recording."""

    @classmethod
    def setUpClass(cls):
        cls.server = Server()
        try:
            s = cls.server
            tech, train = s.login("tech"), s.login("train")
            for path, body, who in (("/api/calibration/hand-eye", {}, tech),
                                    ("/api/faults", {"joint": 3, "kind": "locked", "angle_deg": 50}, train)):
                st, _, b = s.call("POST", path, body, who)
                assert st == 200, b
            assert s.wait_phase(tech, "fault_suspected") == "fault_suspected"
            for path in ("/api/fault/confirm", "/api/calibration/hand-eye", "/api/recovery", "/api/recovery/accept"):
                st, _, b = s.call("POST", path, {"joint": 3} if path.endswith("confirm") else {}, tech)
                assert st == 200, (path, b)
            st, _, plan = s.call("POST", "/api/plans", {"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02],
                                                        "place_m": [-0.16, -0.25, 0.02], "speed_scale": 1.0}, tech)
            assert st == 201 and plan["ok"], plan
            cls.plan = plan
            st, _, b = s.call("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]}, tech)
            assert st == 200, b
            st, _, b = s.call("POST", "/api/plans/%s/execute" % plan["id"], {}, tech)
            assert st == 200, b
            phase = s.wait_phase(tech, "verified", secs=120)
            assert phase == "verified", phase
            # The recording ends a second after the arm stops, then it is listed.
            end = time.monotonic() + 30
            listed = None
            while time.monotonic() < end and listed is None:
                st, _, b = s.call("GET", "/api/recordings", token=tech)
                assert st == 200, b
                listed = next((r for r in b["recordings"] if r["id"] == plan["id"]), None)
                time.sleep(0.2)
            assert listed is not None, b
            cls.listing, cls.listed, cls.tech = b, listed, tech
            st, headers, cls.mcap_bytes = s.call("GET", "/api/recordings/%s" % plan["id"], token=tech, raw=True)
            assert st == 200, cls.mcap_bytes[:200]
            cls.headers = headers
            cls.figures = []
        except BaseException:
            cls.server.stop()
            raise

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        for line in cls.figures:
            sys.stderr.write("\n  %s\n" % line)

    def test_the_execution_is_listed_beside_the_recovery(self):
        kinds = {r["id"]: r["kind"] for r in self.listing["recordings"]}
        self.assertEqual(kinds[self.plan["id"]], "execution")
        self.assertIn("recovery", kinds.values())
        self.assertEqual(self.listed["formats"], ["mcap"])
        self.assertEqual(self.listed["execution"]["plan_kind"], "task")
        self.assertEqual(self.listed["execution"]["plan_hash"], self.plan["hash"])
        self.assertEqual(self.listed["bytes"] >= len(self.mcap_bytes), True)
        self.assertEqual(self.headers.get("Content-Type"), "application/x-mcap")
        # No bundle of an execution: refused by name.
        st, _, body = self.server.call("GET", "/api/recordings/%s?format=bundle" % self.plan["id"], token=self.tech)
        self.assertEqual(st, 404, body)
        self.assertIn("MCAP only", body["detail"])
        st, _, body = self.server.call("GET", "/api/recordings/plan-x", token=self.tech)
        self.assertEqual(st, 400, body)

    def test_the_recording_has_every_live_channel_over_the_run(self):
        reader = make_reader(io.BytesIO(self.mcap_bytes), decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        self.assertEqual(topics, {
            "/camera/image": "foxglove.CompressedImage",
            "/camera/calibration": "foxglove.CameraCalibration",
            "/camera/annotations": "foxglove.ImageAnnotations",
            "/tf": "foxglove.FrameTransforms",
            "/joints": "vlink.JointState",
            "/plan": "foxglove.SceneUpdate",
            "/events": "foxglove.Log",
        })
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        self.assertEqual(meta["vlink"]["kind"], "execution")
        self.assertEqual(json.loads(meta["vlink"]["execution"])["plan_id"], self.plan["id"])
        self.assertIn("base_from_camera", json.loads(meta["vlink"]["handeye"]))
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        secs = (summary.statistics.message_end_time - summary.statistics.message_start_time) / 1e9
        duration = self.plan["plans"]["adapted"]["report"]["duration_secs"] / 5.0   # --time-scale 5
        self.assertGreater(secs, duration, counts)
        # Said after the class's tests (a line of its own: the test command counts "... ok" lines).
        self.figures.append("execution recording: %.2f MB over %.1f s (%.0f MB per minute), %d camera frames (%.1f per s; %d skipped by the publisher), %d joint states" % (
            len(self.mcap_bytes) / 1e6, secs, len(self.mcap_bytes) / 1e6 / secs * 60, counts["/camera/image"],
            counts["/camera/image"] / secs, self.listed["execution"]["camera_frames_skipped"], counts["/joints"]))
        # The camera over the run (30 fps simulated; a loaded machine draws fewer).
        self.assertGreater(counts["/camera/image"], 5 * secs, counts)
        self.assertGreater(counts["/joints"], counts["/camera/image"], counts)
        executing, commanded_moves = 0, set()
        for _, channel, message in make_reader(io.BytesIO(self.mcap_bytes)).iter_messages(topics=["/joints"]):
            j = json.loads(message.data)
            if j.get("executing") == self.plan["id"]:
                executing += 1
                commanded_moves.add(round(j["q_cmd_deg"][0], 1))
        self.assertGreater(executing, 10)
        self.assertGreater(len(commanded_moves), 5, "joint 1's command should move from A to B")
        seen = {"jpeg": 0, "paths": 0, "log": []}
        for _, channel, message, decoded in reader.iter_decoded_messages(
                topics=["/camera/image", "/plan", "/events", "/tf"]):
            if channel.topic == "/camera/image":
                self.assertEqual(decoded.format, "jpeg")
                self.assertTrue(decoded.data.startswith(b"\xff\xd8"))
                seen["jpeg"] += 1
            elif channel.topic == "/plan":
                if decoded.entities:
                    lines = decoded.entities[0].lines
                    # The three tool paths and the ghost.
                    self.assertEqual(len(lines), 4, decoded)
                    self.assertEqual(decoded.entities[0].frame_id, "base_link")
                    seen["paths"] += 1
            elif channel.topic == "/events":
                seen["log"].append(decoded.message)
            else:
                pairs = {(t.parent_frame_id, t.child_frame_id) for t in decoded.transforms}
                self.assertEqual(pairs, URDF_TREE | CALIBRATION)
        self.assertGreater(seen["jpeg"], 0)
        self.assertGreater(seen["paths"], 0)
        self.assertTrue(any(m.startswith("verified") for m in seen["log"]), seen["log"])

    def test_vlink_reads_the_frames_at_rest_of_an_execution_recording(self):
        """`vlink export` (what `vlink recover` and `vlink calibrate` read through) makes a bundle
        of the frames taken while the arm held still: here the gripper's holds at A and B and
        the rest after the run."""
        scratch = tempfile.mkdtemp(prefix="vlink-exec-")
        path = os.path.join(scratch, "run.mcap")
        with open(path, "wb") as f:
            f.write(self.mcap_bytes)
        out_dir = os.path.join(scratch, "bundle")
        out = subprocess.run([BIN, "export", path, out_dir, "--json"], capture_output=True, text=True, timeout=300)
        self.assertEqual(out.returncode, 0, out.stderr)
        made = json.loads(out.stdout)
        self.assertEqual(made["format"], "bundle")
        self.assertGreater(made["frames"], 5, made)
        with open(os.path.join(out_dir, "samples.jsonl")) as f:
            samples = [json.loads(line) for line in f if line.strip()]
        self.assertEqual(len(samples), made["frames"])
        frames = sorted(os.listdir(os.path.join(out_dir, "frames")))
        self.assertEqual(len(frames), made["frames"])
        with open(os.path.join(out_dir, "frames", frames[0]), "rb") as f:
            png = f.read()
        self.assertTrue(png.startswith(PNG_MAGIC))
        self.assertEqual(struct.unpack(">II", png[16:24]), (640, 480))
        self.assertTrue(os.path.isfile(os.path.join(out_dir, "handeye.json")))
        # Each sample's readings are a joint state of the run (the one nearest its frame).
        states = set()
        for _, channel, message in make_reader(io.BytesIO(self.mcap_bytes)).iter_messages(topics=["/joints"]):
            states.add(tuple(json.loads(message.data)["q_measured_deg"]))
        for sm in samples:
            self.assertIn(tuple(sm["q_deg"]), states)

if __name__ == "__main__":
    unittest.main(verbosity=2)
