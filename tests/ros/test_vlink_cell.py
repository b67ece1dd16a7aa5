"""vlink against a ROS 1 cell: the real binary (`vlink serve --arm ros1 --camera ros:/camera`), a
real roscore, and the fake Jaco2 driver with its simulated camera (tests/ros/fake_jaco2.py). The
fake keeps the true world (its true joints, its camera's placement); vlink sees only the driver's
joint states and the camera topic, as it would on a real cell. The tests read the truth
(/fake_jaco2/true_joint_state) to judge; vlink never does.

The tests run in order on one server and one rig, as a technician's day would: the calibration
run made by the arm, the paper's fault (joint 3 locked at 50 deg) recovered and the pick at A and
place at B to verified, then the bad day: an e-stop mid-motion, a goal the driver rejects, joint
states that stop, the driver killed and restarted, the master killed and restarted.

Run: tests/ros/run_tests.sh (after the build: VLINK_BIN defaults to target/release/vlink).

Tolerances (and why):
  * the recovered angle within 0.5 deg of the truth (its 95 % interval is reported; the fake's
    camera is an independent renderer, so a few tenths of a degree of model mismatch is honest);
  * the e-stop: the TRUE joints stand still (moving under 0.05 deg) from 100 ms after the e-stop
    request was sent;
  * a lost driver: vlink says `disconnected` within 1.5 s (three 0.1 s periods, plus the poll);
  * a lost master: vlink says `disconnected` within 3 s (it asks the master every 0.25 s and two
    lookups must go unanswered, plus the poll; a loaded machine gets the rest), and a plan under
    way when it went stops: the TRUE joints still (under 0.05 deg) from 0.5 s after vlink said so
    (the stop goes over the driver's connections, which do not need the master).
"""
import bisect
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import unittest
import urllib.error
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, HERE)
import jaco2_model as model  # noqa: E402
import rig as rig_module  # noqa: E402
import wsclient  # noqa: E402

sys.path.insert(0, rig_module.GENERATED_MSGS)

BIN = os.environ.get("VLINK_BIN", os.path.join(ROOT, "target", "release", "vlink"))
PASSWORD = "correct horse"
ROBOT = "j2n6s300"
PLACE_B_M = [-0.16, -0.25, 0.02]   # where the pick and place puts its part down
# The calibration run against the fake's true camera and tag: both within this (mm), the camera's
# rotation within this (deg), the tag's within the next. Measured: see docs/BENCHMARKS.md (the
# camera 0.03-0.31 deg over eight runs; the worst with a build loading both cores, when the fake's
# camera gives each 1 s hold fewer frames).
CAMERA_MM = 6.0
CAMERA_DEG = 0.5
TAG_DEG = 0.6      # the tag's rotation: a 3 cm tag on the hand, seen from 0.6 m

RIG = None
VLINK = None
rospy = None
TRUTH = None
WIRE = None


class Vlink:
    """The real binary, its data directory, its users, and a little HTTP client."""

    START_TIMEOUT_S = 30.0

    def __init__(self, master_uri):
        self.data = tempfile.mkdtemp(prefix="vlink-ros-cell-")
        self.log = None
        self.proc = None
        self.reader = None
        self.url = None
        self.stdout_lines = []
        self.started = threading.Event()   # the URL was printed, or stdout ended
        try:
            self._start(master_uri)
        except BaseException:
            self.stop()   # neither the process nor its data directory outlives a failed start
            raise

    def _start(self, master_uri):
        for user, role in (("tech", "technician"), ("train", "trainer"), ("view", "viewer")):
            subprocess.run([BIN, "user", "add", user, "--role", role, "--data-dir", self.data],
                           input=PASSWORD + "\n", text=True, check=True, capture_output=True, timeout=60)
        self.log = open(os.path.join(self.data, "serve.log"), "w+")
        self.proc = subprocess.Popen(
            [BIN, "serve", "--addr", "127.0.0.1:0", "--data-dir", self.data, "--arm", "ros1",
             "--ros-master-uri", master_uri, "--camera", "ros:/camera",
             "--web-dir", os.path.join(self.data, "no-web")],
            stdout=subprocess.PIPE, stderr=self.log, stdin=subprocess.DEVNULL, text=True,
            env=dict(os.environ, ROS_HOSTNAME="127.0.0.1", RUST_LOG="vlink=info"))
        # stdout is read on a thread of its own, to its end: a wait for its first line has a
        # deadline, and a pipe nobody reads never blocks the server.
        self.reader = threading.Thread(target=self._read_stdout, name="vlink-stdout", daemon=True)
        self.reader.start()
        if not self.started.wait(self.START_TIMEOUT_S) or self.url is None:
            raise RuntimeError("vlink serve did not say where it serves within %.0f s (exit status %s); "
                               "stdout %r; its log ends:\n%s" % (self.START_TIMEOUT_S, self.proc.poll(),
                                                                 "".join(self.stdout_lines[-10:]),
                                                                 self.log_tail()))
        self.tokens = {u: self.call("POST", "/api/session", {"user": u, "password": PASSWORD})[1]["token"]
                       for u in ("tech", "train", "view")}

    def _read_stdout(self):
        for line in self.proc.stdout:
            self.stdout_lines.append(line)
            if self.url is None and "vlink serving on" in line:
                self.url = line.split("vlink serving on", 1)[1].strip()
                self.started.set()
        self.started.set()   # it ended without saying so

    def log_tail(self, lines=30):
        if self.log is None:
            return "(no log)"
        self.log.flush()
        with open(self.log.name, errors="replace") as f:
            text = "".join(f.readlines()[-lines:])
        return re.sub(r"\x1b\[[0-9;]*m", "", text)

    def call(self, method, path, body=None, user=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method)
        if data is not None:
            req.add_header("Content-Type", "application/json")
            req.add_header("Origin", self.url)
        if user:
            req.add_header("Authorization", "Bearer " + self.tokens[user])
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"null")

    def tech(self, method, path, body=None):
        return self.call(method, path, body, "tech")

    def state(self):
        return self.tech("GET", "/api/state")[1]

    def wait(self, predicate, timeout, what):
        deadline = time.monotonic() + timeout
        doc = None
        while time.monotonic() < deadline:
            doc = self.state()
            if predicate(doc):
                return doc
            time.sleep(0.1)
        raise AssertionError("%s: not within %.0f s; state %s\nserver log:\n%s" % (
            what, timeout, json.dumps(doc)[:1500], self.log_tail()))

    def phase(self, want, timeout=30):
        return self.wait(lambda d: d["workflow"]["phase"] in ([want] if isinstance(want, str) else want),
                         timeout, "phase %s" % want)

    def stop(self):
        """Ends the server (SIGINT, SIGKILL after 10 s) and removes its data (kept with
        VLINK_ROS_RIG_KEEP_LOGS=1); safe to call on a Vlink whose start failed half-way, and
        twice."""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(10)
            if self.reader is not None:
                self.reader.join(5)   # stdout ends with the process
            self.proc.stdout.close()
        if self.log is not None:
            self.log.close()
        if os.environ.get("VLINK_ROS_RIG_KEEP_LOGS"):   # as the rig keeps its own
            print("vlink's data and serve.log kept in %s" % self.data, file=sys.stderr)
        else:
            shutil.rmtree(self.data, ignore_errors=True)


class Truth:
    """The fake's TRUE joints (deg), kept as they come, for the tests' judgement only, and the
    fake's trainer channel (rig.FakeControl)."""

    def __init__(self):
        from sensor_msgs.msg import JointState
        self.cond = threading.Condition()
        self.items = []
        self.fingers = []   # (monotonic, the three fingers' TRUE angles, deg)
        rospy.Subscriber("/fake_jaco2/true_joint_state", JointState, self.on_truth, queue_size=100)
        self.fake = rig_module.FakeControl()

    def on_truth(self, m):
        names = ["%s_joint_%d" % (ROBOT, i) for i in range(1, 7)]
        q = [math.degrees(m.position[m.name.index(n)]) for n in names]
        fingers = [math.degrees(m.position[m.name.index("%s_joint_finger_%d" % (ROBOT, i))])
                   for i in range(1, 4)]
        with self.cond:
            now = time.monotonic()
            self.items.append((now, q))
            del self.items[:-20000]
            self.fingers.append((now, fingers))
            del self.fingers[:-20000]
            self.cond.notify_all()

    def latest(self):
        with self.cond:
            return self.items[-1][1] if self.items else None

    def since(self, t):
        with self.cond:
            return [(ts, q) for ts, q in self.items if ts >= t]

    def fingers_since(self, t):
        with self.cond:
            return [(ts, f) for ts, f in self.fingers if ts >= t]

    def over(self, t0, secs, timeout=10.0):
        """The TRUE joints received from monotonic time t0 for `secs` s, once one came after
        that (a wait on the samples, not a sleep)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not (self.items and self.items[-1][0] >= t0 + secs):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError("no true joint state %.1f s after the mark within %.0f s"
                                         % (secs, timeout))
                self.cond.wait(left)
            return [(ts, q) for ts, q in self.items if t0 <= ts <= t0 + secs]

    def control(self, **command):
        """A command the fake must accept (its ack checked, by id); gives the ack."""
        return self.fake.control_ok(**command)


class Wire:
    """What goes over the wire between vlink and the driver, heard by this test's own rospy node
    (a second subscriber on the same topics): the goals and cancels vlink sends (arrival,
    monotonic), and the driver's joint states (their header stamps, Unix s). For the figures
    only; rospy's reading and dispatch are in them (about 1-4 ms, server/ros1/tests/README.md)."""

    def __init__(self):
        from actionlib_msgs.msg import GoalID
        from control_msgs.msg import FollowJointTrajectoryActionGoal
        from sensor_msgs.msg import JointState
        self.lock = threading.Lock()
        self.goals, self.cancels, self.stamps = [], [], []
        action = "/%s/follow_joint_trajectory" % ROBOT
        rospy.Subscriber(action + "/goal", FollowJointTrajectoryActionGoal,
                         lambda m: self._keep(self.goals, (time.monotonic(), m.goal_id.id)), queue_size=20)
        rospy.Subscriber(action + "/cancel", GoalID,
                         lambda m: self._keep(self.cancels, (time.monotonic(), m.id)), queue_size=20)
        rospy.Subscriber("/%s_driver/out/joint_state" % ROBOT, JointState,
                         lambda m: self._keep(self.stamps, (time.monotonic(), m.header.stamp.to_sec())),
                         queue_size=100)

    def _keep(self, where, item):
        with self.lock:
            where.append(item)
            del where[:-5000]

    def first_after(self, which, t0, timeout=5.0):
        """The arrival (monotonic) of the first goal or cancel heard after t0."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                got = [t for t, _ in getattr(self, which) if t >= t0]
            if got:
                return got[0]
            time.sleep(0.002)
        raise AssertionError("no %s on the wire within %.0f s" % (which, timeout))

    def heard_between(self, t0, t1):
        """The driver's joint states this node heard from t0 to t1: (arrival, stamp)."""
        with self.lock:
            return [(t, st) for t, st in self.stamps if t0 <= t <= t1]


def setUpModule():
    global RIG, VLINK, rospy, TRUTH, WIRE
    RIG = rig_module.Rig(fake_args=["--camera", "--seed", "11"])
    try:
        RIG.up()
        os.environ.update({k: RIG.env[k] for k in ("ROS_MASTER_URI", "ROS_HOME", "ROS_LOG_DIR", "ROS_HOSTNAME")})
        import rospy as _rospy
        rospy = _rospy
        rospy.init_node("test_vlink_cell", anonymous=True, disable_signals=True)
        TRUTH = Truth()
        WIRE = Wire()
        VLINK = Vlink(RIG.master_uri)
    except BaseException:
        tearDownModule()
        raise


def tearDownModule():
    if VLINK is not None:
        VLINK.stop()
    if rospy is not None:
        rospy.signal_shutdown("tests done")
    if RIG is not None:
        RIG.down()


def pose_error(found_rows, truth):
    """How far a 4x4 transform (rows, m) is from the truth: (mm, deg)."""
    import numpy as np
    d = np.linalg.inv(np.asarray(truth, float)) @ np.asarray(found_rows, float)
    cos = max(-1.0, min(1.0, (np.trace(d[:3, :3]) - 1.0) / 2.0))
    return float(np.linalg.norm(d[:3, 3]) * 1e3), math.degrees(math.acos(cos))


MCAP_MAGIC = b"\x89MCAP0\r\n"


def mcap_message_counts(data):
    """{topic: messages} from an MCAP file's summary (its Channel and Statistics records), read by
    the format's specification with no library: the footer gives where the summary starts."""
    import struct
    if not (data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC)):
        raise ValueError("not a whole MCAP file")
    opcode, length, summary_start, _offsets_start, _crc = struct.unpack("<BQQQI", data[-37:-8])
    if (opcode, length) != (0x02, 20) or summary_start == 0:
        raise ValueError("no footer with a summary")
    topics, counts, at, end = {}, None, summary_start, len(data) - 37

    def text(content, i):
        (n,) = struct.unpack_from("<I", content, i)
        return content[i + 4:i + 4 + n].decode(), i + 4 + n

    while at < end:
        opcode, length = struct.unpack_from("<BQ", data, at)
        content = data[at + 9:at + 9 + length]
        at += 9 + length
        if opcode == 0x04:   # Channel: id, schema id, topic, ...
            channel_id, _schema = struct.unpack_from("<HH", content, 0)
            topics[channel_id], _ = text(content, 4)
        elif opcode == 0x0B:   # Statistics: ..., then the message count of each channel
            (n,) = struct.unpack_from("<I", content, 42)
            counts = dict(struct.unpack_from("<HQ", content, 46 + k * 10) for k in range(n // 10))
    if counts is None:
        raise ValueError("no statistics in the summary")
    return {topics.get(c, "channel %d" % c): m for c, m in counts.items()}


def approve_and_execute(plan):
    v = VLINK
    s, b = v.tech("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]})
    assert s == 200, (s, b)
    s, b = v.tech("POST", "/api/plans/%s/execute" % plan["id"])
    assert s == 200, (s, b, v.log_tail())
    return b


JOINT_3_LOCK = {"joint": 3, "at_deg": 50.0}   # the paper's fault, from test_03 on


def bring_the_cell_back(where):
    """After the master or the driver was killed: the master back on its port (this node
    registered with it again: rospy does not), the driver relaunched where the arm stood with
    joint 3 locked (kinova-ros registers with a master only when it starts, so a real driver is
    relaunched too). Does nothing when the master runs and knows the driver. As a cleanup it
    keeps one test's failure from taking the next ones' cell."""
    if RIG.master is None:
        RIG.start_master()
        rig_module.reregister_rospy_node()
    if not RIG.fake_registered():
        RIG.restart_fake()
        TRUTH.control(set_joints_deg=where)
        dead = TRUTH.control(lock=JOINT_3_LOCK)["reading_deg"]
        # vlink reads the arm where it stands (not the relaunched driver's home) before anything
        # is planned from its readings; joint 3 reads its dead encoder.
        expected = list(where[:2]) + [dead] + list(where[3:])
        VLINK.wait(lambda d: all(q is not None and abs(q - e) < 0.1
                                 for q, e in zip(d["joints"]["q_measured_deg"], expected)),
                   30, "vlink reading the relaunched driver where the arm stood")


def release_if_estopped():
    """The e-stop released, if it is set (a test that stopped the arm and failed before its
    release would leave the next one a cell that refuses everything)."""
    v = VLINK
    if not v.state()["joints"]["estopped"]:
        return
    v.wait(lambda d: d["link"]["connected"], 30, "connected, to release the e-stop")
    s, b = v.tech("POST", "/api/estop/release", {})
    assert s == 200, (s, b)


def connected(doc):
    return doc["link"]["connected"]


def driver_stopped(timeout=5.0):
    """Whether the driver's in/stop was called (and no in/start since), as the fake says, within
    `timeout` s: vlink calls it in the background of a stop."""
    deadline = time.monotonic() + timeout
    while not TRUTH.control(status=True)["stopped"]:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


class VlinkOnARosCell(unittest.TestCase):
    def setUp(self):
        # Each test starts from a connected cell that is not e-stopped, whatever the one before
        # it left behind (that one's failure is reported there, not again here).
        VLINK.wait(connected, 30, "connected, before the test")
        release_if_estopped()

    def test_01_the_driver_is_connected_and_a_real_arm_refuses_simulation(self):
        v = VLINK
        doc = v.wait(lambda d: d["link"]["connected"] and d["joints"]["q_measured_deg"][0] is not None,
                     15, "connected with joint states")
        s, h = v.call("GET", "/api/health")
        self.assertEqual(s, 200)
        self.assertTrue(h["link"]["connected"], h)
        self.assertIn("ROS 1", h["driver"])
        self.assertFalse(h["capabilities"]["stage_faults"])
        # The readings are the driver's, in actuator degrees: within 0.1 deg of the truth.
        truth = TRUTH.latest()
        for i in range(6):
            self.assertLess(abs(doc["joints"]["q_measured_deg"][i] - truth[i]), 0.1, (doc["joints"], truth))
        # Faults cannot be staged on a real arm.
        s, b = v.call("POST", "/api/faults", {"joint": 3, "kind": "locked", "angle_deg": 50}, "train")
        self.assertEqual(s, 409, b)

    def test_02_the_calibration_run_is_made_by_the_arm(self):
        v = VLINK
        # The first run chooses its poses from one view and the nominal tag mount, which this
        # cell's tag does not follow exactly: a run that sees too few poses stores nothing but
        # leaves a better guess, and the next run is planned from it. At most four runs; a run
        # that ends any other way fails the test at once.
        too_few_poses = re.compile(r"saw the tag at rest at \d+ of")
        reasons = []
        for attempt in range(4):
            v.wait(lambda d: d["camera"]["tag_in_view"], 20, "the camera sees the tag")
            s, run = v.tech("POST", "/api/calibration/run", {"poses": 16, "speed_scale": 0.3, "hold_secs": 1.0})
            self.assertEqual(s, 201, run)
            self.assertTrue(run["ok"], run["plans"]["adapted"]["report"])
            before = TRUTH.latest()
            approve_and_execute(run)
            # The arm moves (the truth says so).
            v.wait(lambda d: max(abs(a - b) for a, b in zip(TRUTH.latest(), before)) > 2, 20, "the arm moving")
            doc = v.phase(["normal", "aborted"], timeout=240)
            if doc["workflow"]["phase"] == "normal":
                break
            reason = doc["workflow"]["abort_reason"] or ""
            reasons.append(reason)
            if not too_few_poses.search(reason):
                self.fail("calibration run %d aborted: %s\nearlier: %s\nserver log:\n%s"
                          % (attempt + 1, reason, reasons[:-1], v.log_tail()))
        self.assertEqual(doc["workflow"]["phase"], "normal", (reasons, v.log_tail()))
        cal = doc["workflow"]["calibration"]
        self.assertIsNotNone(cal)
        self.assertLess(cal["rms_px"], 1.0, cal)
        # Against the fake's true camera and tag mount, which the test reads from the fake's model
        # and vlink was never told: an independent renderer with its own lens (its true
        # intrinsics 0.5-0.8 % off the camera_info's) and its own forward kinematics.
        camera_mm, camera_deg = pose_error(cal["base_from_camera"],
                                           model.look_at(model.CAMERA_POSITION_M, model.CAMERA_LOOK_AT_M))
        # The tag: the fake's tag frame has x along the top edge, y up the face, z out of it;
        # vlink's is AprilTag's (x right, y down, z into the face), half a turn about x from the
        # fake's. The fake's texture, drawn by OpenCV 4's aruco module, comes out turned half a
        # turn in its plane (about z), so the two together are half a turn about y: what the
        # measurement shows (0.12-0.15 deg from it). A fake that draws its tag otherwise changes
        # this line.
        import numpy as np
        true_tag = model.tool_from_tag_default() @ np.diag([-1.0, 1.0, -1.0, 1.0])
        tag_mm, tag_deg = pose_error(cal["tool_from_tag"], true_tag)
        print("\n  calibrated after %d run(s) (%s, %.3f px RMS; earlier: %s): camera %.2f mm, %.3f deg "
              "and the tag %.2f mm, %.3f deg from the fake's truth"
              % (attempt + 1, cal["method"], cal["rms_px"], reasons, camera_mm, camera_deg, tag_mm,
                 tag_deg), file=sys.stderr)
        self.assertLess(camera_mm, CAMERA_MM, cal)
        self.assertLess(camera_deg, CAMERA_DEG, cal)
        self.assertLess(tag_mm, CAMERA_MM, cal)
        self.assertLess(tag_deg, TAG_DEG, cal)

    def test_03_the_papers_fault_is_recovered(self):
        v = VLINK
        # Joint 3 locks at 50 deg, its encoder dead.
        ack = TRUTH.control(lock=JOINT_3_LOCK)
        v.wait(lambda d: abs(d["joints"]["q_measured_deg"][2] - ack["reading_deg"]) < 1e-6, 10,
               "vlink reading joint 3's dead encoder")
        s, b = v.tech("POST", "/api/fault/report", {"joint": 3})
        self.assertEqual(s, 200, b)
        s, b = v.tech("POST", "/api/fault/confirm", {"joint": 3})
        self.assertEqual(s, 200, b)
        s, b = v.tech("POST", "/api/calibration/hand-eye")
        self.assertEqual(s, 200, b)
        self.assertFalse(b["ran"])
        v.wait(lambda d: d["camera"]["tag_in_view"], 10, "the camera sees the tag")
        s, r = v.tech("POST", "/api/recovery")
        self.assertEqual(s, 200, r)
        truth = TRUTH.latest()[2]
        self.assertLess(abs(r["angle_deg"] - truth), 0.5, (r["angle_deg"], r["ci95_deg"], truth))
        # The look motion, made by the driver: the healthy joints visit 3 more views (approved by
        # its hash like any plan), joint 3 never commanded to move; the angle is recovered again
        # over every view held still.
        s, look = v.tech("POST", "/api/recovery/look", {"speed_scale": 0.3})
        self.assertEqual(s, 201, look)
        self.assertTrue(look["ok"], look["plans"]["adapted"]["report"]["reasons"])
        planned_with = look["plans"]["planned_with_deg"]
        self.assertAlmostEqual(planned_with, r["angle_deg"], places=9)
        for w in look["plans"]["adapted"]["waypoints"]:
            self.assertAlmostEqual(w["q_deg"][2], planned_with, places=9)
        approve_and_execute(look)
        doc = v.phase(["angle_recovered", "aborted"], timeout=120)
        self.assertEqual(doc["workflow"]["phase"], "angle_recovered",
                         (doc["workflow"]["abort_reason"], v.log_tail()))
        s, r2 = v.tech("GET", "/api/recovery")
        self.assertEqual(s, 200, r2)
        self.assertGreaterEqual(r2["configurations"], 3, r2)
        self.assertLess(abs(r2["angle_deg"] - truth), 0.5, (r2["angle_deg"], r2["ci95_deg"], truth))
        print("recovery at rest %.3f +- %.3f deg (%d views), over the look %.3f +- %.3f deg (%d views); "
              "the fake's truth %.3f deg" % (r["angle_deg"], r["ci95_deg"], r["configurations"],
                                             r2["angle_deg"], r2["ci95_deg"], r2["configurations"], truth),
              file=sys.stderr)
        self.assertLess(abs(TRUTH.latest()[2] - 50.0), 0.05, "joint 3 moved")
        s, b = v.tech("POST", "/api/recovery/accept")
        self.assertEqual(s, 200, b)

    def test_04_pick_at_a_place_at_b_is_verified(self):
        v = VLINK
        s, plan = v.tech("POST", "/api/plans", {"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02],
                                                "place_m": PLACE_B_M, "speed_scale": 0.5})
        self.assertEqual(s, 201, plan)
        self.assertTrue(plan["ok"], plan["plans"]["adapted"]["report"]["reasons"])
        # The state stream read as the console reads it, through the whole motion.
        host, port = v.url.split("//", 1)[1].split(":")
        stream = wsclient.StateStream(host, int(port), "/ws/state?token=" + v.tokens["tech"])
        try:
            s, b = v.tech("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]})
            self.assertEqual(s, 200, b)
            t_request = time.monotonic()
            s, b = v.tech("POST", "/api/plans/%s/execute" % plan["id"])
            t_answer = time.monotonic()
            self.assertEqual(s, 200, (s, b, v.log_tail()))
            t_goal = WIRE.first_after("goals", t_request)
            doc = v.phase(["verified", "aborted"], timeout=180)
            t_end = time.monotonic()
        finally:
            stream.close()
        self.assertEqual(doc["workflow"]["phase"], "verified",
                         (doc["workflow"]["abort_reason"], doc["workflow"]["verification"], v.log_tail()))
        # Joint 3 never moved.
        self.assertLess(abs(TRUTH.latest()[2] - 50.0), 0.05)
        # The fingers closed at A through the driver's finger action (kinova-ros: 6800 units,
        # 80 deg of its finger joints) and opened at B: the TRUE fingers, and where the arm was.
        fingers = TRUTH.fingers_since(t_request)
        closed = [ts for ts, f in fingers if min(f) > 79.0]
        self.assertTrue(closed, "the fake's fingers never closed: %s" % fingers[-1:])
        self.assertLess(max(fingers[-1][1]), 1.0, "the fingers did not open again: %s" % fingers[-1:])
        truth_at = lambda t: min(TRUTH.since(t), key=lambda x: x[0])[1]   # noqa: E731
        closing_began = next(ts for ts, f in fingers if min(f) > 1.0)
        opening_began = next(ts for ts, f in fingers if ts > closed[0] and max(f) < 79.0)
        for when, where in ((closing_began, "A"), (opening_began, "B")):
            q = truth_at(when)
            moving = max(abs(a - b) for a, b in zip(truth_at(when - 0.3), q))
            self.assertLess(moving, 0.05, "the arm moved %.3f deg as the fingers began at %s" % (moving, where))
        ver = doc["workflow"]["verification"]
        print("\n  verified: %s; at the grip and the release: %s" % (
            {k: ver.get(k) for k in ("frames", "tool_vs_model_mm", "end_error_mm", "end_camera_frames", "grips_seen")},
            ver.get("grips")), file=sys.stderr)
        self.assertEqual([g["at"] for g in ver["grips"]], ["grip", "release"], ver)
        # This cell's camera sees the tag at A and at B: the grip and the release are verified by
        # the camera at rest there (within the verification's 10 mm), not only on the way.
        self.assertEqual(ver["grips_seen"], 2, ver["grips"])
        for g in ver["grips"]:
            self.assertGreater(g["frames_at_rest"], 10, ("the arm held still there", g))
            self.assertLess(g["camera_error_mm"], 10.0, g)
        # The state stream says so too.
        pcts = [d["joints"].get("fingers_closed_pct") for _, _, d in stream.since(t_request)]
        self.assertGreater(max(p for p in pcts if p is not None), 99.0, "vlink never reported the fingers closed")
        self.assertLess(pcts[-1], 1.0, "vlink's last report of the fingers")
        # Every joint state the driver sent during the motion reached /ws/state (the stream sends
        # each as it comes: none skipped), and the stream carries the driver's own stamp.
        seen = {}   # stamp -> its first arrival (Unix s, monotonic)
        for at_unix, at_mono, d in stream.since(t_request):
            st = d["joints"].get("driver_stamp_unix")
            if st is not None:
                seen.setdefault(st, (at_unix, at_mono))
        seen_stamps = sorted(seen)

        def arrival(st):   # the same stamp, as vlink's f64 of secs and nsecs gives it
            i = bisect.bisect_left(seen_stamps, st)
            near = [x for x in seen_stamps[max(i - 1, 0):i + 1] if abs(x - st) < 2e-5]
            return seen[near[0]] if near else None

        heard = WIRE.heard_between(t_request + 0.5, t_end - 0.5)   # [(arrival here, stamp)]
        sent = [st for _, st in heard]
        self.assertGreater(len(sent), 20, "the driver's joint states heard by this node")
        # The stream sends at most every 10 ms (ws.rs), and the link keeps only the newest joint
        # state: one followed within 15 ms by the next (the fake publishing a late one and its
        # successor back to back on a loaded machine) may be superseded. None other may be lost.
        missing = [st for st in sent if arrival(st) is None]
        later = {a: b for a, b in zip(sent, sent[1:])}
        lost = [st for st in missing if not (st in later and later[st] - st < 0.015)]
        self.assertEqual(len(lost), 0, "%d of %d joint states never reached /ws/state and were not superseded "
                         "within 15 ms (%s)" % (len(lost), len(sent), lost[:5]))
        self.assertLess(len(missing), max(3, len(sent) // 20), "%d of %d superseded" % (len(missing), len(sent)))
        sent = [st for st in sent if arrival(st) is not None]
        heard = [(here, st) for here, st in heard if arrival(st) is not None]
        lat_ms = sorted((arrival(st)[0] - st) * 1e3 for st in sent)
        # The same joint state through vlink to /ws/state, against this node's own rospy
        # subscriber (one process, one clock: the Python side's delays mostly cancel).
        over_ms = sorted((arrival(st)[1] - here) * 1e3 for here, st in heard)
        pct = lambda v, q: v[min(int(len(v) * q), len(v) - 1)]   # noqa: E731
        print("\n  execute request to the goal on the wire %.1f ms (answered in %.1f ms); "
              "joint state (driver's stamp) to /ws/state: median %.2f ms, p95 %.2f ms, max %.2f ms "
              "over %d states (%d superseded in a burst); later than a direct rospy subscriber by median %.2f ms, p95 %.2f ms, "
              "max %.2f ms" % ((t_goal - t_request) * 1e3, (t_answer - t_request) * 1e3,
                               pct(lat_ms, 0.5), pct(lat_ms, 0.95), lat_ms[-1], len(lat_ms), len(missing),
                               pct(over_ms, 0.5), pct(over_ms, 0.95), over_ms[-1]), file=sys.stderr)

    def _plan_back(self):
        s, plan = VLINK.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": [0.0, -0.35, 0.15],
                                                    "speed_scale": 0.3})
        self.assertEqual(s, 201, plan)
        self.assertTrue(plan["ok"], plan["plans"]["adapted"]["report"]["reasons"])
        return plan

    def test_05_the_estop_stops_the_real_arm_within_100_ms(self):
        v = VLINK
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None and d["joints"]["executing"]["fraction"] > 0.2,
               30, "a fifth of the plan")
        sent = time.monotonic()
        s, b = v.tech("POST", "/api/estop", {})
        answered = time.monotonic()
        self.assertEqual(s, 200, b)
        cancel_heard = WIRE.first_after("cancels", sent)
        after = [q for ts, q in TRUTH.over(sent + 0.1, 1.0)]
        self.assertGreater(len(after), 20)
        moved = max(max(abs(a - b) for a, b in zip(q, after[0])) for q in after)
        self.assertLess(moved, 0.05, "the true arm moved %.3f deg after 100 ms" % moved)
        doc = v.state()
        self.assertEqual(doc["workflow"]["phase"], "aborted")
        self.assertTrue(doc["joints"]["estopped"])
        self.assertTrue(driver_stopped(), "the driver's in/stop was not called")
        print("\n  e-stop request answered in %.1f ms, its cancel on the wire after %.1f ms"
              % ((answered - sent) * 1e3, (cancel_heard - sent) * 1e3), file=sys.stderr)
        # Nothing runs until the e-stop is released (the driver's start service).
        s, b = v.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": [0.0, -0.35, 0.15]})
        self.assertEqual(s, 409, b)
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)
        self.assertEqual(b, {"estopped": False})

    def test_06_a_goal_the_driver_rejects_ends_aborted(self):
        v = VLINK
        plan = self._plan_back()
        TRUTH.control(reject_next_goal="the fake refuses")
        self.addCleanup(TRUTH.control, reject_next_goal=None)   # not left armed by a failure
        approve_and_execute(plan)
        doc = v.phase("aborted", timeout=15)
        self.assertIn("rejected", doc["workflow"]["abort_reason"])

    def test_07_joint_states_that_stop_abort_the_plan(self):
        v = VLINK
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None, 15, "executing")
        TRUTH.control(silence=True)
        self.addCleanup(TRUTH.control, silence=False)   # the driver speaks again, whatever fails
        doc = v.phase("aborted", timeout=10)
        TRUTH.control(silence=False)
        self.assertTrue("no joint state" in doc["workflow"]["abort_reason"]
                        or "driver was lost" in doc["workflow"]["abort_reason"], doc["workflow"]["abort_reason"])
        v.wait(connected, 10, "connected again")
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)
        self.assertEqual(b, {"estopped": False})

    def test_08_a_killed_driver_aborts_and_nothing_approved_before_runs_after(self):
        v = VLINK
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None, 15, "executing")
        where = TRUTH.latest()
        RIG.stop_fake(signal.SIGKILL)
        killed = time.monotonic()
        self.addCleanup(bring_the_cell_back, where)
        doc = v.wait(lambda d: not d["link"]["connected"], 5, "disconnected")
        lost_after = time.monotonic() - killed
        self.assertLess(lost_after, 1.5)
        doc = v.phase("aborted", timeout=5)
        # Whichever saw it first: the plan's watch (no joint state) or the link (lost).
        self.assertTrue("no joint state" in doc["workflow"]["abort_reason"]
                        or "driver was lost" in doc["workflow"]["abort_reason"], doc["workflow"]["abort_reason"])
        self.refuses_while_disconnected()
        # The driver comes back (where the arm was, joint 3 still locked).
        bring_the_cell_back(where)
        v.wait(connected, 15, "reconnected")
        self.refuses_the_plan_from_before(plan)
        # The plan was stopped by the loss, so the arm is e-stopped: its release is taken, by the
        # new driver's start service.
        self.assertTrue(v.state()["joints"]["estopped"])
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)
        self.assertEqual(b, {"estopped": False})

    # -- the master killed and restarted ---------------------------------------------------
    def refuses_while_disconnected(self):
        """Nothing can be planned (so nothing approved or run) while the link is down."""
        s, b = VLINK.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": [0.0, -0.35, 0.15]})
        self.assertEqual(s, 409, b)
        self.assertEqual(b["error"], "refused", b)
        self.assertIn("planning is not possible while the arm's driver is disconnected", b["detail"])

    def refuses_the_plan_from_before(self, plan):
        """A plan approved (or under way) before the loss was aborted by it: it never runs
        after, only a new plan approved afresh does."""
        s, b = VLINK.tech("POST", "/api/plans/%s/execute" % plan["id"])
        self.assertEqual(s, 409, b)
        self.assertEqual(b, {"error": "refused", "detail": "%s is not approved (state Aborted)" % plan["id"]})

    def lose_the_master(self):
        """Kills the master; gives vlink's state once it says disconnected (with the health)."""
        v = VLINK
        RIG.kill_master()
        killed = time.monotonic()
        doc = v.wait(lambda d: not d["link"]["connected"], 10, "disconnected after the master was killed")
        lost_after = time.monotonic() - killed
        self.assertLess(lost_after, 3.0)
        reason = doc["link"]["reason"]
        self.assertIn("the ROS master at %s is unreachable" % RIG.master_uri, reason)
        s, h = v.call("GET", "/api/health")
        self.assertEqual(s, 200, h)
        self.assertFalse(h["link"]["connected"], h)
        self.assertIn("is unreachable", h["link"]["reason"])
        print("\n  the master's loss seen in %.2f s" % lost_after, file=sys.stderr)
        return doc

    def test_09_the_master_killed_while_idle_then_restarted(self):
        v = VLINK
        v.wait(connected, 15, "connected")
        # vlink holds a connection to this driver's stop service, as after any stop (here an
        # e-stop and its release): test_10 shows that a stop without a master reaches the
        # driver relaunched below, not this one.
        s, b = v.tech("POST", "/api/estop", {})
        self.assertEqual(s, 200, b)
        self.assertTrue(driver_stopped(), "the driver's in/stop was not called")
        release_if_estopped()
        self.assertFalse(TRUTH.control(status=True)["stopped"])
        plan = self._plan_back()
        s, b = v.tech("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]})
        self.assertEqual(s, 200, b)
        epoch = v.state()["link"]["epoch"]
        where = TRUTH.latest()
        self.addCleanup(bring_the_cell_back, where)
        doc = self.lose_the_master()
        # The plan approved before is aborted by the loss; nothing moved.
        doc = v.phase("aborted", timeout=5)
        self.assertIn("the arm's driver was lost: the ROS master", doc["workflow"]["abort_reason"])
        self.assertFalse(doc["joints"]["estopped"])   # nothing was under way to stop
        self.refuses_while_disconnected()
        self.refuses_the_plan_from_before(plan)
        # The master comes back: vlink registers with it again by itself, and is connected (a
        # new epoch) over the driver's connections, which outlived the master.
        RIG.start_master()
        rig_module.reregister_rospy_node()
        doc = v.wait(lambda d: connected(d) and d["link"]["epoch"] > epoch, 20,
                     "connected again once the master is back")
        epoch = doc["link"]["epoch"]
        # The driver is relaunched (it registers with the new master); vlink finds it there.
        bring_the_cell_back(where)
        doc = v.wait(lambda d: connected(d) and d["link"]["epoch"] > epoch, 20,
                     "connected to the relaunched driver")
        self.refuses_the_plan_from_before(plan)
        self.a_fresh_plan_runs()

    def test_10_the_master_killed_mid_motion_then_restarted(self):
        v = VLINK
        v.wait(connected, 15, "connected")
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None and d["joints"]["executing"]["fraction"] > 0.1,
               30, "a tenth of the plan")
        self.addCleanup(bring_the_cell_back, TRUTH.latest())   # where it stood, if all else fails
        self.lose_the_master()
        seen = time.monotonic()
        doc = v.phase("aborted", timeout=5)
        self.assertIn("the arm's driver was lost: the ROS master", doc["workflow"]["abort_reason"])
        # The plan was stopped over the driver's connections: the true arm stands still.
        after = [q for ts, q in TRUTH.over(seen + 0.5, 1.0)]
        self.assertGreater(len(after), 20)
        moved = max(max(abs(a - b) for a, b in zip(q, after[0])) for q in after)
        self.assertLess(moved, 0.05, "the true arm moved %.3f deg after the master was lost" % moved)
        self.assertTrue(v.state()["joints"]["estopped"])
        # Its stop service was called too, without a master: over the connection vlink keeps to
        # the driver that runs (the one relaunched in test_09, not the one before it).
        self.assertTrue(driver_stopped(), "the driver's in/stop was not called")
        self.refuses_while_disconnected()
        # The master comes back and the driver is relaunched where the arm stands.
        bring_the_cell_back(TRUTH.latest())
        v.wait(connected, 30, "connected again")
        self.refuses_the_plan_from_before(plan)
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)
        self.assertEqual(b, {"estopped": False})
        self.a_fresh_plan_runs()

    def a_fresh_plan_runs(self):
        """A new plan, approved now, runs to the end and is verified: the link is whole again
        (joint states, the trajectory action, the camera)."""
        v = VLINK
        s, plan = v.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": PLACE_B_M,
                                                "speed_scale": 0.5})
        self.assertEqual(s, 201, plan)
        self.assertTrue(plan["ok"], plan["plans"]["adapted"]["report"]["reasons"])
        before = TRUTH.latest()
        approve_and_execute(plan)
        doc = v.phase(["verified", "aborted"], timeout=120)
        self.assertEqual(doc["workflow"]["phase"], "verified",
                         (doc["workflow"]["abort_reason"], doc["workflow"]["verification"], v.log_tail()))
        self.assertGreater(max(abs(a - b) for a, b in zip(TRUTH.latest(), before)), 1.0)   # it moved

    def test_11_the_real_arms_runs_are_recorded_as_mcap(self):
        """The calibration run and the tasks the real arm ran are each kept as an MCAP recording,
        as in the simulated cell: the recorder reads the arm's interface, not the simulator."""
        v = VLINK
        deadline = time.monotonic() + 90
        while True:
            s, b = v.tech("GET", "/api/recordings")
            self.assertEqual(s, 200, b)
            kinds = {(r["kind"], (r.get("execution") or {}).get("plan_kind")) for r in b["recordings"]}
            if {("execution", "calibration"), ("execution", "task"), ("recovery", None)} <= kinds:
                break
            if time.monotonic() > deadline:
                self.fail("recordings kept: %s" % json.dumps(b)[:2000])
            time.sleep(0.5)
        task = next(r for r in b["recordings"] if (r.get("execution") or {}).get("plan_kind") == "task")
        self.assertGreater(task["execution"]["ended_unix"], task["execution"]["started_unix"])
        req = urllib.request.Request(v.url + "/api/recordings/" + task["id"])
        req.add_header("Authorization", "Bearer " + v.tokens["tech"])
        with urllib.request.urlopen(req, timeout=60) as r:
            self.assertEqual(r.headers.get("Content-Type"), "application/x-mcap")
            data = r.read()
        self.assertTrue(data.startswith(MCAP_MAGIC), data[:8])
        self.assertTrue(data.endswith(MCAP_MAGIC), "not a whole MCAP file")
        # The camera's channel is in it (its schema in the file's summary), with the frames of
        # the run: the fake's camera gives 30 a second, fewer on a loaded machine.
        self.assertIn(b"foxglove.CompressedImage", data)
        counts = mcap_message_counts(data)
        secs = task["execution"]["ended_unix"] - task["execution"]["started_unix"]
        frames = counts.get("/camera/image", 0)
        print("\n  the task's recording: %.2f MB over %.1f s, %d camera frames (%.1f a second), %s"
              % (len(data) / 1e6, secs, frames, frames / max(secs, 1e-9), counts), flush=True)
        self.assertGreater(frames, 5 * secs, counts)
        self.assertGreater(counts.get("/joints", 0), 5 * secs, counts)

    def test_12_a_camera_that_stops_is_said_so_and_not_looked_through(self):
        """A real camera that goes quiet (its cable out, its driver hung) is not taken for one that
        still sees the tag: the state says how old its last frame is; an approved plan's
        execution, the look motion and the recovery are refused with that reason; and all is
        well again once frames come back."""
        v = VLINK
        v.wait(lambda d: d["camera"]["tag_in_view"], 20, "the camera sees the tag")
        plan = self._plan_back()
        s, b = v.tech("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]})
        self.assertEqual(s, 200, b)
        TRUTH.control(camera_silence=True)
        self.addCleanup(TRUTH.control, camera_silence=False)   # frames again, whatever fails
        doc = v.wait(lambda d: (d["camera"]["frame_age_secs"] or 0) > 1.0, 10, "the camera's frames stop")
        self.assertFalse(doc["camera"]["tag_in_view"], doc["camera"])
        self.assertGreater(doc["camera"]["frames"], 0, doc["camera"])
        stopped = r" needs the camera's frames, and the camera \S+ has given no frame for \d+\.\d s: check that it is connected and running$"
        before = TRUTH.latest()
        s, b = v.tech("POST", "/api/plans/%s/execute" % plan["id"])
        self.assertEqual(s, 409, b)
        self.assertRegex(b["detail"], "^executing" + stopped)
        time.sleep(0.5)
        self.assertLess(max(abs(x - y) for x, y in zip(TRUTH.latest(), before)), 0.05, "the arm moved")
        s, b = v.tech("POST", "/api/plans/%s/withdraw" % plan["id"])
        self.assertEqual(s, 200, b)
        s, b = v.tech("POST", "/api/recovery/look", {})
        self.assertEqual(s, 409, b)
        self.assertRegex(b["detail"], "^a look motion" + stopped)
        s, b = v.tech("POST", "/api/recovery", {})
        self.assertEqual(s, 409, b)
        self.assertRegex(b["detail"], "^recovering the angle" + stopped)
        TRUTH.control(camera_silence=False)
        v.wait(lambda d: d["camera"]["tag_in_view"] and d["camera"]["frame_age_secs"] < 0.5, 20,
               "the camera's frames again")
        s, b = v.tech("POST", "/api/recovery", {})
        self.assertEqual(s, 200, b)
        truth = TRUTH.latest()[2]
        self.assertLess(abs(b["angle_deg"] - truth), 0.5, (b["angle_deg"], b["ci95_deg"], truth))

if __name__ == "__main__":
    unittest.main(verbosity=2)
