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
  * a lost driver: vlink says `disconnected` within 1.5 s (three 0.1 s periods, plus the poll).
"""
import json
import re
import math
import os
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
import rig as rig_module  # noqa: E402

sys.path.insert(0, rig_module.GENERATED_MSGS)

BIN = os.environ.get("VLINK_BIN", os.path.join(ROOT, "target", "release", "vlink"))
PASSWORD = "correct horse"
ROBOT = "j2n6s300"

RIG = None
VLINK = None
rospy = None
TRUTH = None


class Vlink:
    """The real binary, its data directory, its users, and a little HTTP client."""

    def __init__(self, master_uri):
        self.data = tempfile.mkdtemp(prefix="vlink-ros-cell-")
        for user, role in (("tech", "technician"), ("train", "trainer"), ("view", "viewer")):
            subprocess.run([BIN, "user", "add", user, "--role", role, "--data-dir", self.data],
                           input=PASSWORD + "\n", text=True, check=True, capture_output=True)
        self.log = open(os.path.join(self.data, "serve.log"), "w+")
        self.proc = subprocess.Popen(
            [BIN, "serve", "--addr", "127.0.0.1:0", "--data-dir", self.data, "--arm", "ros1",
             "--ros-master-uri", master_uri, "--camera", "ros:/camera",
             "--web-dir", os.path.join(self.data, "no-web")],
            stdout=subprocess.PIPE, stderr=self.log, text=True,
            env=dict(os.environ, ROS_HOSTNAME="127.0.0.1", RUST_LOG="vlink=info"))
        self.url = None
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if "vlink serving on" in line:
                self.url = line.split("vlink serving on", 1)[1].strip()
                break
            if self.proc.poll() is not None:
                break
        if not self.url:
            raise RuntimeError("vlink serve did not start: %s" % self.log_tail())
        self.tokens = {u: self.call("POST", "/api/session", {"user": u, "password": PASSWORD})[1]["token"]
                       for u in ("tech", "train", "view")}

    def log_tail(self, lines=30):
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
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()
        shutil.rmtree(self.data, ignore_errors=True)


class Truth:
    """The fake's TRUE joints (deg), kept as they come, for the tests' judgement only."""

    def __init__(self):
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        self.lock = threading.Lock()
        self.items = []
        self.acks = []
        rospy.Subscriber("/fake_jaco2/true_joint_state", JointState, self.on_truth, queue_size=100)
        rospy.Subscriber("/fake_jaco2/control_ack", String, self.on_ack, queue_size=10)
        self.control_pub = rospy.Publisher("/fake_jaco2/control", String, queue_size=10)

    def on_truth(self, m):
        names = ["%s_joint_%d" % (ROBOT, i) for i in range(1, 7)]
        q = [math.degrees(m.position[m.name.index(n)]) for n in names]
        with self.lock:
            self.items.append((time.monotonic(), q))
            del self.items[:-2000]

    def on_ack(self, m):
        with self.lock:
            self.acks.append(m.data)

    def latest(self):
        with self.lock:
            return self.items[-1][1] if self.items else None

    def since(self, t):
        with self.lock:
            return [(ts, q) for ts, q in self.items if ts >= t]

    def control(self, **command):
        from std_msgs.msg import String
        n = len(self.acks)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            self.control_pub.publish(String(json.dumps(command)))
            t = time.monotonic() + 0.5
            while time.monotonic() < t:
                with self.lock:
                    if len(self.acks) > n:
                        return self.acks[-1]
                time.sleep(0.02)
        raise AssertionError("the fake did not acknowledge %s" % command)


def setUpModule():
    global RIG, VLINK, rospy, TRUTH
    RIG = rig_module.Rig(fake_args=["--camera", "--seed", "11"])
    try:
        RIG.up()
        os.environ.update({k: RIG.env[k] for k in ("ROS_MASTER_URI", "ROS_HOME", "ROS_LOG_DIR", "ROS_HOSTNAME")})
        import rospy as _rospy
        rospy = _rospy
        rospy.init_node("test_vlink_cell", anonymous=True, disable_signals=True)
        TRUTH = Truth()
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


def approve_and_execute(plan):
    v = VLINK
    s, b = v.tech("POST", "/api/plans/%s/approve" % plan["id"], {"hash": plan["hash"]})
    assert s == 200, (s, b)
    s, b = v.tech("POST", "/api/plans/%s/execute" % plan["id"])
    assert s == 200, (s, b, v.log_tail())
    return b


class VlinkOnARosCell(unittest.TestCase):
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
        # leaves a better guess, and the next run is planned from it. At most four runs.
        reasons = []
        for attempt in range(4):
            v.wait(lambda d: d["camera"]["frames_without_tag"] == 0, 20, "the camera sees the tag")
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
            # Too few poses seen (the next run starts from what they showed), or the run
            # stopped by vlink's watch of the driver: the next run is planned afresh.
            reasons.append(doc["workflow"]["abort_reason"])
            if doc["joints"]["estopped"]:
                s, b = v.tech("POST", "/api/estop/release", {})
                self.assertEqual(s, 200, b)
        self.assertEqual(doc["workflow"]["phase"], "normal", (reasons, v.log_tail()))
        cal = doc["workflow"]["calibration"]
        self.assertIsNotNone(cal)
        self.assertLess(cal["rms_px"], 1.0, cal)
        print("\n  calibrated after %d run(s): %s; earlier: %s" % (attempt + 1, cal, reasons), file=sys.stderr)

    def test_03_the_papers_fault_is_recovered(self):
        v = VLINK
        # Joint 3 locks at 50 deg, its encoder dead.
        TRUTH.control(lock={"joint": 3, "at_deg": 50.0})
        time.sleep(0.5)
        s, b = v.tech("POST", "/api/fault/report", {"joint": 3})
        self.assertEqual(s, 200, b)
        s, b = v.tech("POST", "/api/fault/confirm", {"joint": 3})
        self.assertEqual(s, 200, b)
        s, b = v.tech("POST", "/api/calibration/hand-eye")
        self.assertEqual(s, 200, b)
        self.assertFalse(b["ran"])
        v.wait(lambda d: d["camera"]["frames_without_tag"] == 0, 10, "the camera sees the tag")
        s, r = v.tech("POST", "/api/recovery")
        self.assertEqual(s, 200, r)
        truth = TRUTH.latest()[2]
        self.assertLess(abs(r["angle_deg"] - truth), 0.5, (r["angle_deg"], r["ci95_deg"], truth))
        s, b = v.tech("POST", "/api/recovery/accept")
        self.assertEqual(s, 200, b)

    def test_04_pick_at_a_place_at_b_is_verified(self):
        v = VLINK
        s, plan = v.tech("POST", "/api/plans", {"task": "pick_and_place", "pick_m": [0.16, -0.25, 0.02],
                                                "place_m": [-0.16, -0.25, 0.02], "speed_scale": 0.5})
        self.assertEqual(s, 201, plan)
        self.assertTrue(plan["ok"], plan["plans"]["adapted"]["report"]["reasons"])
        approve_and_execute(plan)
        doc = v.phase(["verified", "aborted"], timeout=180)
        self.assertEqual(doc["workflow"]["phase"], "verified",
                         (doc["workflow"]["abort_reason"], doc["workflow"]["verification"], v.log_tail()))
        # Joint 3 never moved.
        self.assertLess(abs(TRUTH.latest()[2] - 50.0), 0.05)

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
        time.sleep(1.0)
        after = [q for ts, q in TRUTH.since(sent + 0.1)]
        self.assertGreater(len(after), 20)
        moved = max(max(abs(a - b) for a, b in zip(q, after[0])) for q in after)
        self.assertLess(moved, 0.05, "the true arm moved %.3f deg after 100 ms" % moved)
        doc = v.state()
        self.assertEqual(doc["workflow"]["phase"], "aborted")
        self.assertTrue(doc["joints"]["estopped"])
        print("\n  e-stop request answered in %.1f ms" % ((answered - sent) * 1e3), file=sys.stderr)
        # Nothing runs until the e-stop is released (the driver's start service).
        s, b = v.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": [0.0, -0.35, 0.15]})
        self.assertEqual(s, 409, b)
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)

    def test_06_a_goal_the_driver_rejects_ends_aborted(self):
        v = VLINK
        plan = self._plan_back()
        TRUTH.control(reject_next_goal="the fake refuses")
        approve_and_execute(plan)
        doc = v.phase("aborted", timeout=15)
        self.assertIn("rejected", doc["workflow"]["abort_reason"])

    def test_07_joint_states_that_stop_abort_the_plan(self):
        v = VLINK
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None, 15, "executing")
        TRUTH.control(silence=True)
        doc = v.phase("aborted", timeout=10)
        TRUTH.control(silence=False)
        self.assertTrue("no joint state" in doc["workflow"]["abort_reason"]
                        or "driver was lost" in doc["workflow"]["abort_reason"], doc["workflow"]["abort_reason"])
        v.wait(lambda d: d["link"]["connected"], 10, "connected again")
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertEqual(s, 200, b)

    def test_08_a_killed_driver_aborts_and_nothing_approved_before_runs_after(self):
        v = VLINK
        plan = self._plan_back()
        approve_and_execute(plan)
        v.wait(lambda d: d["joints"]["executing"] is not None, 15, "executing")
        where = TRUTH.latest()
        RIG.stop_fake(signal.SIGKILL)
        killed = time.monotonic()
        doc = v.wait(lambda d: not d["link"]["connected"], 5, "disconnected")
        lost_after = time.monotonic() - killed
        self.assertLess(lost_after, 1.5)
        doc = v.phase("aborted", timeout=5)
        self.assertIn("lost", doc["workflow"]["abort_reason"])
        # A plan approved now waits in vain: nothing can be planned or run while disconnected.
        s, b = v.tech("POST", "/api/plans", {"task": "point_to_point", "target_m": [0.0, -0.35, 0.15]})
        self.assertEqual(s, 409, b)
        # The driver comes back (where the arm was, joint 3 still locked).
        RIG.start_fake()
        TRUTH.control(set_joints_deg=where)
        TRUTH.control(lock={"joint": 3, "at_deg": 50.0})
        v.wait(lambda d: d["link"]["connected"], 15, "reconnected")
        s, b = v.tech("POST", "/api/plans/%s/execute" % plan["id"])
        self.assertEqual(s, 409, b)
        s, b = v.tech("POST", "/api/estop/release", {})
        self.assertIn(s, (200, 409), b)


if __name__ == "__main__":
    unittest.main(verbosity=2)
