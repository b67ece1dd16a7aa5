#!/usr/bin/python3
"""Tests of the fake Jaco2 against a real roscore, with rospy and actionlib clients.

Run: tests/ros/run_tests.sh  (or, after setup.sh: /usr/bin/python3 tests/ros/test_fake_jaco2.py -v)

Tolerances (and why):
  * joint_state: 10 Hz +-0.5 Hz over 2 s; encoder noise 1 sigma in [0.003, 0.03] deg for the
    default 0.01 deg; readings within 0.06 deg (6 sigma) of the TRUE joints.
  * a trajectory with segment-average velocities ends within 0.5 deg of its last point on
    every joint, never strays more than 0.3 deg from the straight joint-space segments between
    its points, and moves no joint faster than its Jaco2 limit (+5 % for sampling jitter).
  * stop: the TRUE joints stand still from 100 ms after the stop call began.
  * camera: >= 20 frames/s over 1.5 s; tag corners detected within 2 px of the projection of
    the TRUE joints (cv2.aruco without corner refinement lands within about 1.3 px).
"""
import collections
import math
import os
import signal
import sys
import threading
import time
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import rig as rig_module  # noqa: E402

sys.path.insert(0, rig_module.GENERATED_MSGS)

import numpy as np  # noqa: E402

import jaco2_model as model  # noqa: E402

ROBOT = "j2n6s300"
DRIVER = "/%s_driver" % ROBOT
ARM_JOINTS = ["%s_joint_%d" % (ROBOT, i) for i in range(1, 7)]
DEG = math.pi / 180.0
HOME = np.array(model.HOME_DEG)

RIG = None
rospy = actionlib = None
msg = {}


def setUpModule():
    global RIG, rospy, actionlib
    RIG = rig_module.Rig(fake_args=["--camera", "--seed", "7"])
    try:
        RIG.up()
    except BaseException:
        RIG.down()   # tearDownModule does not run when setUpModule fails
        raise
    os.environ.update({k: RIG.env[k] for k in ("ROS_MASTER_URI", "ROS_HOME", "ROS_LOG_DIR", "ROS_HOSTNAME")})
    import rospy as _rospy
    import actionlib as _actionlib
    rospy, actionlib = _rospy, _actionlib
    from std_msgs.msg import String
    from sensor_msgs.msg import CameraInfo, Image, JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from control_msgs.msg import (FollowJointTrajectoryAction, FollowJointTrajectoryFeedback,
                                  FollowJointTrajectoryGoal)
    from kinova_msgs.msg import (FingerPosition, JointAngles, JointVelocity, SetFingersPositionAction,
                                 SetFingersPositionGoal)
    from kinova_msgs.srv import HomeArm, Start, Stop
    msg.update(locals())   # the message classes above, by name (imported once rospy can be found)
    rospy.init_node("test_fake_jaco2", anonymous=True, disable_signals=True)
    Client.instance = Client()


def tearDownModule():
    if rospy is not None:
        rospy.signal_shutdown("tests done")
    if RIG is not None:
        RIG.down()


class Recorder:
    """Keeps (receipt time, message) of a topic; waits are woken by each message."""

    def __init__(self, topic, msg_type, keep=4000):
        self.cond = threading.Condition()
        self.items = collections.deque(maxlen=keep)
        self.sub = rospy.Subscriber(topic, msg_type, self.on_msg, queue_size=100)

    def on_msg(self, m):
        with self.cond:
            self.items.append((time.monotonic(), m))
            self.cond.notify_all()

    def since(self, t):
        with self.cond:
            return [(ts, m) for ts, m in self.items if ts >= t]

    def latest(self):
        with self.cond:
            return self.items[-1][1] if self.items else None

    def _wait_for(self, find, timeout):
        """find(items) until it gives something other than None, at most `timeout` s."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                found = find(self.items)
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def fresh(self, predicate=lambda m: True, timeout=3.0):
        """The first message STAMPED after this call (header.stamp > ROS time now) for
        which predicate holds, or None. Receipt order across topics is not send order;
        stamps tell what was measured after an acknowledged command."""
        since = rospy.Time.now()
        return self._wait_for(lambda items: next(
            (m for _, m in items if m.header.stamp > since and predicate(m)), None), timeout)

    def wait(self, predicate=lambda m: True, timeout=3.0, after=None):
        """The first message received after monotonic time `after` (default: now) for which
        predicate holds, or None."""
        after = time.monotonic() if after is None else after
        return self._wait_for(lambda items: next(
            (m for ts, m in items if ts >= after and predicate(m)), None), timeout)

    def next_n(self, n, timeout, after=None):
        """The first `n` messages received after monotonic time `after` (default: now); fails
        the test when they do not come within `timeout` s."""
        after = time.monotonic() if after is None else after

        def enough(items):
            got = [m for ts, m in items if ts >= after]
            return got[:n] if len(got) >= n else None

        got = self._wait_for(enough, timeout)
        if got is None:
            raise AssertionError("%d messages on %s not received within %.1f s (got %d)" % (
                n, self.sub.resolved_name, timeout, len(self.since(after))))
        return got


def rate_hz(messages):
    """The rate of `messages` by their header stamps (what the publisher measured)."""
    stamps = np.array([m.header.stamp.to_sec() for m in messages])
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def pick_and_place_poses():
    """Tool-down poses (deg) above A, at A, above B, at B: the pick-and-place's."""
    above_a = model.solve_tool_down((0.16, -0.25, 0.12), model.HOME_DEG)
    at_a = model.solve_tool_down((0.16, -0.25, 0.02), above_a)
    above_b = model.solve_tool_down((-0.16, -0.25, 0.12), above_a)
    at_b = model.solve_tool_down((-0.16, -0.25, 0.02), above_b)
    return above_a, at_a, above_b, at_b


class Client:
    """What a test needs to talk to the fake."""
    instance = None

    def __init__(self):
        M = msg
        from actionlib_msgs.msg import GoalStatus
        self.S = GoalStatus
        self.joint_state = Recorder(DRIVER + "/out/joint_state", M["JointState"])
        self.joint_angles = Recorder(DRIVER + "/out/joint_angles", M["JointAngles"])
        self.truth = Recorder("/fake_jaco2/true_joint_state", M["JointState"])
        self.controller_state = Recorder(DRIVER + "/trajectory_controller/state",
                                         M["FollowJointTrajectoryFeedback"])
        self.images = Recorder("/camera/image_raw", M["Image"], keep=100)
        self.camera_info = Recorder("/camera/camera_info", M["CameraInfo"], keep=200)
        self.fake = rig_module.FakeControl()
        self.velocity_pub = rospy.Publisher(DRIVER + "/in/joint_velocity", M["JointVelocity"], queue_size=10)
        self.trajectory = actionlib.SimpleActionClient("/%s/follow_joint_trajectory" % ROBOT,
                                                       M["FollowJointTrajectoryAction"])
        self.trajectory_b = actionlib.SimpleActionClient("/%s/follow_joint_trajectory" % ROBOT,
                                                         M["FollowJointTrajectoryAction"])
        self.fingers = actionlib.SimpleActionClient(DRIVER + "/fingers_action/finger_positions",
                                                    M["SetFingersPositionAction"])
        self.connect()

    def action_connections(self):
        """The trajectory clients' goal and cancel connections (rospy's objects) as they are now:
        a restarted server connects with new ones."""
        return [c for client in (self.trajectory, self.trajectory_b)
                for pub in (client.action_client.pub_goal, client.action_client.pub_cancel)
                for c in pub.impl.connections]

    def connect(self, stale=()):
        """Waits for the fake's servers, services and channels; `stale`: connections from
        action_connections() before a restart, which do not count."""
        for client in (self.trajectory, self.trajectory_b, self.fingers):
            assert client.wait_for_server(rospy.Duration(10)), "action server not found"
        for service in ("in/stop", "in/start", "in/home_arm"):
            rospy.wait_for_service(DRIVER + "/" + service, timeout=10)
        assert self.fake.wait_connected(10), "fake's control channel not connected"
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and self.velocity_pub.get_num_connections() == 0:
            time.sleep(0.05)
        assert self.velocity_pub.get_num_connections() > 0, "fake's joint velocity input not connected"
        assert self.truth.wait(timeout=5) is not None, "no true joint state"
        def connected(pub):   # a live connection of the server's, not one from before a restart
            return any(all(c is not old for old in stale) for c in pub.impl.connections)

        for client in (self.trajectory, self.trajectory_b):   # goals and cancels reach the server
            pubs = (client.action_client.pub_goal, client.action_client.pub_cancel)
            while time.monotonic() < deadline and not all(connected(p) for p in pubs):
                time.sleep(0.05)
            assert all(connected(p) for p in pubs), "the action server is not connected to our goals"

    # -- trainer channel (rig.FakeControl: ids, acks, resent when lost) ---------
    def control(self, **command):
        return self.fake.control(**command)

    def control_ok(self, **command):
        return self.fake.control_ok(**command)

    # -- services -----------------------------------------------------------------
    def call(self, name, srv_type):
        return rospy.ServiceProxy(DRIVER + "/" + name, msg[srv_type])()

    # -- state --------------------------------------------------------------------
    def true_deg(self, fresh=False):
        """TRUE arm angles, deg: the latest, or (fresh) the first measured after this call."""
        m = self.truth.fresh(timeout=2.0) if fresh else self.truth.latest()
        return np.array(m.position[:6]) / DEG

    def true_samples(self, t0, t1=None):
        """[(stamp_s, angles_deg(6), velocities_deg_s(6))] of the TRUE joints received in [t0, t1]."""
        out = []
        for ts, m in self.truth.since(t0):
            if t1 is None or ts <= t1:
                out.append((m.header.stamp.to_sec(), np.array(m.position[:6]) / DEG,
                            np.array(m.velocity[:6]) / DEG))
        return out

    def wait_still(self, timeout=3.0, samples=5):
        """True once `samples` consecutive TRUE states, stamped after this call, show
        the arm standing still."""
        since = rospy.Time.now()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            fresh = [m for _, m in self.truth.since(time.monotonic() - 1.0) if m.header.stamp > since]
            tail = fresh[-samples:]
            if len(tail) == samples and all(np.all(np.abs(m.velocity[:6]) < 1e-9) for m in tail) \
                    and np.ptp([m.position[:6] for m in tail], axis=0).max() < 1e-12:
                return True
            time.sleep(0.02)
        return False

    def wait_true(self, predicate, timeout=3.0):
        """The first TRUE angles (deg) stamped after this call for which predicate holds, or None."""
        since = rospy.Time.now()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for _, m in self.truth.since(time.monotonic() - 0.5):
                q = np.array(m.position[:6]) / DEG
                if m.header.stamp > since and predicate(q):
                    return q
            time.sleep(0.02)
        return None

    def wait_moved(self, joint, by_deg, start_deg, timeout=3.0):
        """The first TRUE angles with joint `joint` (0-based) at least `by_deg` from start_deg;
        fails the test when it does not move so far."""
        q = self.wait_true(lambda q: abs(q[joint] - start_deg[joint]) >= by_deg, timeout=timeout)
        assert q is not None, "joint %d did not move %.1f deg within %.1f s" % (joint + 1, by_deg, timeout)
        return q

    def true_over(self, n, after=None, timeout=5.0):
        """The TRUE angles (deg) of the next `n` true states received after monotonic time
        `after` (default: now): at 100 Hz, n/100 s of the arm."""
        return [np.array(m.position[:6]) / DEG for m in self.truth.next_n(n, timeout, after)]

    def reset(self):
        """A known state: no goal, arm started, nothing locked or silenced, at home."""
        for client in (self.trajectory, self.trajectory_b):
            client.cancel_all_goals()
        for client in (self.trajectory, self.trajectory_b):   # the cancelled replays have stopped
            if client.gh is not None and client.get_state() in (self.S.PENDING, self.S.ACTIVE,
                                                                 self.S.PREEMPTING, self.S.RECALLING):
                client.wait_for_result(rospy.Duration(3.0))
        self.control_ok(unlock=True)
        self.control_ok(silence=False)
        self.control_ok(reject_next_goal=None)
        self.call("in/start", "Start")
        self.control_ok(set_joints_deg=[float(v) for v in HOME])
        assert self.wait_still(), "arm not still after reset"

    # -- goals ----------------------------------------------------------------------
    @staticmethod
    def goal(start_deg, waypoints_deg, times_s, names=None, hold_s=0.3, velocities="segment"):
        """A FollowJointTrajectory goal through waypoints (deg) at times (s) from start_deg.

        velocities="segment": each point carries the average velocity of the segment that
        ENDS at it, and a last point repeats the end with zero velocity `hold_s` later.
        kinova-ros's controller holds point i's velocity from t(i-1) to t(i), so this is
        the recipe that makes it land on the waypoints and stop before the time is up.
        velocities="derivative": the usual convention (velocity at the point, zero at the
        ends), which the kinova controller replays one segment late."""
        M = msg
        goal = M["FollowJointTrajectoryGoal"]()
        goal.trajectory.joint_names = list(ARM_JOINTS if names is None else names)
        positions = [np.asarray(start_deg, float)] + [np.asarray(w, float) for w in waypoints_deg]
        times = [0.0] + list(times_s)
        n = len(positions)
        for i in range(n):
            if velocities == "segment":
                v = np.zeros(6) if i == 0 else (positions[i] - positions[i - 1]) / (times[i] - times[i - 1])
            else:
                if i in (0, n - 1):
                    v = np.zeros(6)
                else:
                    v = (positions[i + 1] - positions[i - 1]) / (times[i + 1] - times[i - 1])
            goal.trajectory.points.append(M["JointTrajectoryPoint"](
                positions=list(positions[i] * DEG), velocities=list(v * DEG),
                time_from_start=rospy.Duration.from_sec(times[i])))
        if velocities == "segment" and hold_s:
            goal.trajectory.points.append(M["JointTrajectoryPoint"](
                positions=list(positions[-1] * DEG), velocities=[0.0] * 6,
                time_from_start=rospy.Duration.from_sec(times[-1] + hold_s)))
        return goal


def status_name(code):
    from actionlib_msgs.msg import GoalStatus as S
    return {getattr(S, n): n for n in dir(S) if n.isupper() and isinstance(getattr(S, n), int)}.get(code, code)


def polyline_distance_deg(point, vertices):
    """Largest-joint distance from a point to a joint-space polyline."""
    best = math.inf
    for a, b in zip(vertices[:-1], vertices[1:]):
        d = b - a
        denom = float(d @ d)
        s = 0.0 if denom == 0 else min(1.0, max(0.0, float((point - a) @ d) / denom))
        best = min(best, float(np.abs(point - (a + s * d)).max()))
    return best


class FakeJaco2Test(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.c = Client.instance
        from actionlib_msgs.msg import GoalStatus
        cls.S = GoalStatus

    def setUp(self):
        self.c.reset()

    def assertStatus(self, client, expected):
        self.assertEqual(status_name(client.get_state()), status_name(expected))

    # ------------------------------------------------------------ joint states
    def test_joint_state_rate_names_units(self):
        c = self.c
        t0 = time.monotonic()
        states = c.joint_state.next_n(21, timeout=5.0, after=t0)   # 2 s at 10 Hz
        angles = c.joint_angles.next_n(21, timeout=5.0, after=t0)
        rate = rate_hz(states)
        self.assertAlmostEqual(rate, 10.0, delta=0.5, msg="joint_state rate %.2f Hz" % rate)
        # noetic-devel: 6 arm joints, 3 fingers, 3 finger tips (joint_total_number_ = 6 + 2*3)
        expected_names = (ARM_JOINTS + ["%s_joint_finger_%d" % (ROBOT, i) for i in (1, 2, 3)]
                          + ["%s_joint_finger_tip_%d" % (ROBOT, i) for i in (1, 2, 3)])
        for m in states:
            self.assertEqual(list(m.name), expected_names)
            self.assertEqual(len(m.position), 12)
        readings_deg = np.array([m.position[:6] for m in states]) / DEG   # radians on the wire
        truth = c.true_deg()
        np.testing.assert_allclose(readings_deg.mean(axis=0), truth, atol=0.02)
        self.assertLess(np.abs(readings_deg - truth).max(), 0.06)
        noise = readings_deg.std(axis=0)
        self.assertTrue(np.all((noise > 0.003) & (noise < 0.03)), "encoder noise %s deg" % noise)
        # out/joint_angles: the same readings in degrees
        angles_deg = np.array([[a.joint1, a.joint2, a.joint3, a.joint4, a.joint5, a.joint6] for a in angles])
        np.testing.assert_allclose(angles_deg.mean(axis=0), truth, atol=0.02)
        # header stamps are ROS time (wall clock here)
        self.assertLess(abs(states[-1].header.stamp.to_sec() - rospy.Time.now().to_sec()), 0.5)

    def test_multi_turn_angles_are_not_wrapped(self):
        c = self.c
        target = HOME.copy()
        target[0] = 400.0     # joint 1 is continuous
        target[3] = -200.0
        c.control_ok(set_joints_deg=list(target))
        m = c.joint_state.fresh()
        self.assertAlmostEqual(m.position[0], 400.0 * DEG, delta=0.001)
        self.assertAlmostEqual(m.position[3], -200.0 * DEG, delta=0.001)
        refused = c.control(set_joints_deg=[275.0, 20.0, 57.0, 240.0, 82.0, 75.0])   # joint 2 below 47
        self.assertFalse(refused["ok"])
        self.assertIn("joint 2", refused["error"])

    # ------------------------------------------------------------ trajectories
    def run_goal(self, goal, client=None, timeout=10.0):
        client = client or self.c.trajectory
        client.send_goal(goal)
        self.assertTrue(client.wait_for_result(rospy.Duration(timeout)), "no result")
        return client.get_state(), client.get_result()

    def test_trajectory_tracked_within_limits(self):
        c = self.c
        start = c.true_deg()
        w1 = start + [15.0, -10.0, 12.0, 20.0, -15.0, 25.0]
        w2 = start + [25.0, -5.0, 20.0, 35.0, -5.0, 10.0]
        times = [1.0, 1.8]
        t0 = time.monotonic()
        self.run_goal(Client.goal(start, [w1, w2], times))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        samples = c.true_samples(t0)
        final = c.true_deg()
        np.testing.assert_allclose(final, w2, atol=0.5, err_msg="final position")
        vertices = [start, w1, w2]
        worst = max(polyline_distance_deg(q, vertices) for _, q, _ in samples)
        self.assertLess(worst, 0.3, "path deviation %.3f deg" % worst)
        # speeds from the TRUE positions over 50 ms windows
        stamps = np.array([s for s, _, _ in samples])
        positions = np.array([q for _, q, _ in samples])
        k = 5
        speeds = np.abs(positions[k:] - positions[:-k]) / (stamps[k:] - stamps[:-k])[:, None]
        limits = np.array(model.VELOCITY_LIMITS_DEG_S)
        self.assertTrue(np.all(speeds.max(axis=0) <= limits * 1.05), "speeds %s" % speeds.max(axis=0))
        # it moved for the trajectory's time (1.8 s), not faster
        moving = stamps[np.abs(np.array([v for _, _, v in samples])).max(axis=1) > 0]
        self.assertAlmostEqual(moving[-1] - moving[0], 1.8, delta=0.1)
        # trajectory_controller/state: actual = the encoders, in radians, 6 arm joints
        s = c.controller_state.fresh()
        self.assertEqual(list(s.joint_names), ARM_JOINTS)
        np.testing.assert_allclose(np.array(s.actual.positions) / DEG, final, atol=0.06)

    def test_velocity_above_limit_is_clamped(self):
        c = self.c
        start = c.true_deg()
        asked = start + [60.0, 0, 0, 0, 0, 0]   # 60 deg/s on joint 1, whose limit is 36
        self.run_goal(Client.goal(start, [asked], [1.0]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)   # kinova-ros only asks: time up, arm still
        moved = c.true_deg() - start
        self.assertAlmostEqual(moved[0], 36.0, delta=1.0, msg="joint 1 moved %.2f deg in 1 s" % moved[0])
        np.testing.assert_allclose(moved[1:], 0.0, atol=1e-6)

    def test_zero_end_velocity_lands_one_segment_short(self):
        """The usual velocity convention (zero at the last point): kinova's controller holds
        each point's velocity over the segment before it, so the last segment is driven at 0."""
        c = self.c
        start = c.true_deg()
        w = [start + [5.0 * i, 0, 0, -4.0 * i, 0, 0] for i in range(1, 5)]
        self.run_goal(Client.goal(start, w, [0.25, 0.5, 0.75, 1.0], velocities="derivative"))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        moved = c.true_deg() - start
        # derivative velocities: 0, 20, 20, 20, 0 deg/s over 4 x 0.25 s -> 3 x 5 deg, not 20 deg
        self.assertAlmostEqual(moved[0], 15.0, delta=0.5)
        self.assertAlmostEqual(moved[3], -12.0, delta=0.5)

    def test_goal_with_wrong_joint_names_is_rejected(self):
        c = self.c
        start = c.true_deg()
        bad_sets = [ARM_JOINTS[:5] + ["%s_joint_7" % ROBOT],       # a stranger
                    ARM_JOINTS[:5],                                  # one missing
                    ARM_JOINTS[:5] + [ARM_JOINTS[0]],                # a duplicate
                    ["joint_%d" % i for i in range(1, 7)]]           # no robot prefix
        for names in bad_sets:
            goal = Client.goal(start, [start + 5.0], [0.5], names=names)
            self.run_goal(goal, timeout=3.0)
            self.assertStatus(c.trajectory, self.S.REJECTED)
            # kinova-ros rejects with neither a result nor a text
            self.assertEqual(c.trajectory.get_goal_status_text(), "")
        for q in c.true_over(30):   # 0.3 s of the arm after the last rejection: it never moved
            np.testing.assert_allclose(q, start, atol=1e-9)

    def test_permuted_names_are_accepted_but_velocities_go_by_index(self):
        """setsEqual accepts any order; the controller then applies velocities[k] to
        actuator k+1 whatever the names say (kinova_joint_trajectory_controller.cpp)."""
        c = self.c
        start = c.true_deg()
        names = [ARM_JOINTS[1], ARM_JOINTS[0]] + ARM_JOINTS[2:]   # joint_2 listed first
        end_by_message = start + [10.0, 0, 0, 0, 0, 0]           # first column: +10 deg in 1 s
        self.run_goal(Client.goal(start, [end_by_message], [1.0], names=names))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        moved = c.true_deg() - start
        self.assertAlmostEqual(moved[0], 10.0, delta=0.5, msg="joint_1 moved, although named joint_2")
        self.assertAlmostEqual(moved[1], 0.0, delta=1e-6)

    def test_goal_without_velocities_aborts_loudly(self):
        c = self.c
        start = c.true_deg()
        goal = Client.goal(start, [start + 5.0], [0.5])
        for p in goal.trajectory.points:
            p.velocities = []
        _, result = self.run_goal(goal, timeout=3.0)
        self.assertStatus(c.trajectory, self.S.ABORTED)
        self.assertIn("velocities", result.error_string)

    def test_new_goal_preempts_the_active_one(self):
        c = self.c
        start = c.true_deg()
        first = Client.goal(start, [start + [30.0, 0, 0, 0, 0, 0]], [3.0])
        c.trajectory.send_goal(first)
        c.wait_moved(0, 5.0, start)   # under way (10 deg/s)
        at_preemption = c.true_deg()
        # second goal: joint 4 at a constant 10 deg/s for 1 s (its result does not depend on
        # which of its points kinova's controller starts from: see docs/ROS_RIG.md)
        second = Client.goal(at_preemption, [at_preemption + [0, 0, 0, 5.0, 0, 0],
                                             at_preemption + [0, 0, 0, 10.0, 0, 0]], [0.5, 1.0])
        sent = time.monotonic()
        c.trajectory_b.send_goal(second)
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(2.0)))
        self.assertStatus(c.trajectory, self.S.PREEMPTED)
        self.assertTrue(c.trajectory_b.wait_for_result(rospy.Duration(5.0)))
        self.assertStatus(c.trajectory_b, self.S.SUCCEEDED)
        # From the first state the second goal drives (joint 4 moving) on, joint 1 stands: the
        # first goal's replay is over (how long the switch took is not judged here), far short
        # of its +30 deg.
        samples = c.true_samples(sent)
        driven = next(i for i, (_, _, v) in enumerate(samples) if abs(v[3]) > 1e-9)
        joint_1 = np.array([q[0] for _, q, _ in samples[driven:]])
        self.assertLess(np.ptp(joint_1), 1e-9, "joint 1 kept going under the second goal")
        self.assertLess(joint_1[0] - start[0], 10.0)
        self.assertAlmostEqual(c.true_deg()[3] - at_preemption[3], 10.0, delta=0.5)

    def test_cancel_stops_the_arm(self):
        c = self.c
        start = c.true_deg()
        c.trajectory.send_goal(Client.goal(start, [start + [0, 0, 0, 40.0, 0, 0]], [2.0]))   # 20 deg/s
        c.wait_moved(3, 10.0, start)
        t_cancel = time.monotonic()
        c.trajectory.cancel_goal()
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(2.0)))
        self.assertStatus(c.trajectory, self.S.PREEMPTED)
        after = c.true_over(20, after=t_cancel + 0.15)
        self.assertLess(np.abs(np.array(after) - after[0]).max(), 1e-9, "arm moving after cancel")
        moved = after[0][3] - start[3]
        # 10 deg when cancelled, and not much farther (3 s of the 2 s goal's 40 deg would be all)
        self.assertTrue(10.0 <= moved < 20.0, "joint 4 moved %.2f deg before the cancel took" % moved)

    def test_stop_halts_within_100ms_and_refuses_motion_until_start(self):
        c = self.c
        start = c.true_deg()
        c.trajectory.send_goal(Client.goal(start, [start + [30.0, 0, 0, 0, 0, 0]], [2.0]))   # 15 deg/s
        c.wait_moved(0, 5.0, start)
        t_stop = time.monotonic()
        self.assertEqual(c.call("in/stop", "Stop").stop_result, "Arm stopped")
        held = c.true_over(30, after=t_stop + 0.1)
        self.assertLess(np.abs(np.array(held) - held[0]).max(), 1e-9, "moving 100 ms after stop")
        stopped_at = held[0]
        # the replay goes on (its velocities are dropped), and kinova-ros's server, which knows
        # nothing of in/stop, SUCCEEDS the goal once its time is up and the arm is still
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(4.0)))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        np.testing.assert_allclose(c.true_deg(), stopped_at, atol=1e-9)
        # while stopped: new goals and velocity commands do not move the arm
        self.run_goal(Client.goal(stopped_at, [stopped_at + [0, 5.0, 0, 0, 0, 0]], [0.5]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)   # as kinova-ros: time up, arm still
        for _ in range(30):   # 0.3 s of velocity commands at the driver's 100 Hz
            c.velocity_pub.publish(msg["JointVelocity"](joint1=20.0))
            time.sleep(0.01)
        for q in c.true_over(10):   # and 0.1 s after them
            np.testing.assert_allclose(q, stopped_at, atol=1e-9)
        # fingers refuse too
        c.fingers.send_goal(msg["SetFingersPositionGoal"](msg["FingerPosition"](3000.0, 3000.0, 3000.0)))
        self.assertTrue(c.fingers.wait_for_result(rospy.Duration(3.0)))
        self.assertStatus(c.fingers, self.S.ABORTED)
        self.assertTrue(c.control_ok(status=True)["stopped"])
        # after start, motion works again
        self.assertEqual(c.call("in/start", "Start").start_result, "Arm started")
        self.assertFalse(c.control_ok(status=True)["stopped"])
        self.run_goal(Client.goal(stopped_at, [stopped_at + [0, 5.0, 0, 0, 0, 0]], [0.5]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        self.assertAlmostEqual(c.true_deg()[1] - stopped_at[1], 5.0, delta=0.5)

    def test_start_during_a_goal_resumes_its_replay(self):
        """kinova-ros's in/stop drops velocity commands but keeps the controller replaying:
        in/start before the goal's end lets the rest of the trajectory drive the arm."""
        c = self.c
        start = c.true_deg()
        c.trajectory.send_goal(Client.goal(start, [start + [0, 0, 0, 0, 0, 40.0]], [2.0]))   # 20 deg/s
        c.wait_moved(5, 5.0, start)
        t_stop = time.monotonic()
        c.call("in/stop", "Stop")
        # stopped for 0.5 s of the replay (the stimulus, not a wait), counted from 0.1 s after
        # the call, the stop's contract: a state the fake published just before the stop can
        # reach this subscriber after the service's reply (seen twice in a loaded full run)
        held = c.true_over(50, after=t_stop + 0.1)
        self.assertLess(np.ptp(np.array(held)[:, 5]), 1e-9)
        t_start = time.monotonic()
        c.call("in/start", "Start")
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(4.0)))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        moved = c.true_deg()[5] - start[5]
        # 2 s of replay at 20 deg/s minus the time the arm stood stopped (the TRUE states'
        # stamps: from the first still one after the stop to the first moving one after the start)
        samples = [(ts, m.header.stamp.to_sec(), abs(m.velocity[5]) > 1e-9) for ts, m in c.truth.since(t_stop)]
        halted = next(stamp for ts, stamp, moving in samples if not moving)
        resumed = next(stamp for ts, stamp, moving in samples if ts >= t_start and moving)
        stopped_s = resumed - halted
        self.assertAlmostEqual(moved, 20.0 * (2.0 - stopped_s), delta=1.0,
                               msg="stopped %.2f s" % stopped_s)

    # ------------------------------------------------------------ locked joint
    def test_locked_joint_does_not_move_and_its_encoder_freezes(self):
        c = self.c
        ack = c.control_ok(lock={"joint": 3, "at_deg": 50.0, "reading_deg": 123.0})
        self.assertEqual(ack["reading_deg"], 123.0)
        start_truth = c.true_deg(fresh=True)
        self.assertAlmostEqual(start_truth[2], 50.0, places=9)
        encoder_start = start_truth.copy()
        encoder_start[2] = 123.0
        target = encoder_start + [0, 8.0, 10.0, 0, 0, 0]
        t0 = time.monotonic()
        self.run_goal(Client.goal(encoder_start, [target], [1.0]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        truth = c.true_deg()
        self.assertAlmostEqual(truth[2], 50.0, places=9)          # seized
        self.assertAlmostEqual(truth[1] - start_truth[1], 8.0, delta=0.5)   # the others follow
        readings = np.array([m.position[2] for _, m in c.joint_state.since(t0)]) / DEG
        self.assertGreater(len(readings), 8)
        np.testing.assert_allclose(readings, 123.0, atol=1e-9)    # dead encoder: constant, no noise
        s = c.controller_state.fresh()
        self.assertAlmostEqual(s.actual.positions[2] / DEG, 123.0, places=6)
        # the dead reading is random when not given, and never the true angle
        ack = c.control_ok(lock={"joint": 3, "at_deg": 50.0})
        self.assertGreaterEqual(abs(ack["reading_deg"] - 50.0), 5.0)
        self.assertTrue(19.0 <= ack["reading_deg"] <= 341.0)
        m = c.joint_state.fresh()
        self.assertAlmostEqual(m.position[2] / DEG, ack["reading_deg"], places=6)
        c.control_ok(unlock=True)
        m = c.joint_state.fresh()
        self.assertAlmostEqual(m.position[2] / DEG, 50.0, delta=0.06)

    # ---------------------------------------------------------------- silence
    def test_silence_stops_the_joint_states_and_the_goal_aborts_after_5s(self):
        c = self.c
        start = c.true_deg()
        c.trajectory.send_goal(Client.goal(start, [start + [0, 0, 0, 20.0, 0, 0]], [10.0]))
        c.wait_moved(3, 0.5, start)
        c.control_ok(silence=True)
        t_silent = time.monotonic()
        c.truth.next_n(100, timeout=5.0, after=t_silent + 0.2)   # 1 s of the node, which is up
        self.assertEqual(c.joint_state.since(t_silent + 0.2), [], "joint_state published while silenced")
        self.assertEqual(c.controller_state.since(t_silent + 0.2), [])
        self.assertEqual(c.call("in/start", "Start").start_result, "Arm started")   # and answers
        # kinova's watchdog (1 Hz) aborts once the controller state is 5 s old
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(8.0)))
        waited = time.monotonic() - t_silent
        self.assertStatus(c.trajectory, self.S.ABORTED)
        self.assertTrue(4.8 < waited < 7.2, "aborted %.2f s after the state fell silent" % waited)
        c.control_ok(silence=False)
        self.assertIsNotNone(c.joint_state.fresh(timeout=1.0))

    # ---------------------------------------------------------- trainer goals
    def test_reject_next_goal_and_abort_active(self):
        c = self.c
        start = c.true_deg()
        c.control_ok(reject_next_goal="planner says no")
        _, result = self.run_goal(Client.goal(start, [start + 5.0], [0.5]), timeout=3.0)
        self.assertStatus(c.trajectory, self.S.REJECTED)
        self.assertEqual(result.error_string, "planner says no")
        self.assertEqual(c.trajectory.get_goal_status_text(), "planner says no")
        # only the next one
        self.run_goal(Client.goal(start, [start + 2.0], [0.5]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        # and null takes a rejection back
        c.control_ok(reject_next_goal="not this one")
        c.control_ok(reject_next_goal=None)
        here = c.true_deg()
        self.run_goal(Client.goal(here, [here - 2.0], [0.5]))
        self.assertStatus(c.trajectory, self.S.SUCCEEDED)
        here = c.true_deg()
        c.trajectory.send_goal(Client.goal(here, [here + [20.0, 0, 0, 0, 0, 0]], [2.0]))
        c.wait_moved(0, 2.0, here)
        self.assertTrue(c.control_ok(abort_active="joint 3 overheated")["aborted"])
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(2.0)))
        self.assertStatus(c.trajectory, self.S.ABORTED)
        self.assertEqual(c.trajectory.get_result().error_string, "joint 3 overheated")
        self.assertTrue(c.wait_still(samples=20), "the arm moves after the abort")
        self.assertFalse(c.control_ok(abort_active="nothing to abort")["aborted"])

    def test_bad_control_messages_are_refused_with_a_reason(self):
        c = self.c
        for command in ({"lock": {"joint": 9, "at_deg": 10}}, {"silence": "yes"}, {"teleport": 1},
                        {"set_joints_deg": [1, 2, 3]}):
            ack = c.control(**command)
            self.assertFalse(ack["ok"], command)
            self.assertTrue(ack["error"])
        sent = time.monotonic()
        c.fake.pub.publish(msg["String"]("not json"))
        self.assertIsNotNone(c.fake.wait_ack(lambda text: "JSONDecodeError" in text, timeout=3.0, after=sent))

    # ----------------------------------------------------------------- fingers
    def test_fingers_move_at_a_finite_speed(self):
        c = self.c
        t0 = time.monotonic()
        c.fingers.send_goal(msg["SetFingersPositionGoal"](msg["FingerPosition"](6000.0, 6000.0, 5000.0)))
        self.assertTrue(c.fingers.wait_for_result(rospy.Duration(5.0)))
        took = time.monotonic() - t0
        self.assertStatus(c.fingers, self.S.SUCCEEDED)
        self.assertGreater(took, 1.2, "fingers closed in %.2f s" % took)
        r = c.fingers.get_result().fingers
        np.testing.assert_allclose([r.finger1, r.finger2, r.finger3], [6000, 6000, 5000], atol=64)
        m = c.joint_state.fresh()
        fingers_rad = np.array(m.position[6:9])
        np.testing.assert_allclose(fingers_rad, np.array([6000, 6000, 5000]) * 80.0 / 6800.0 * DEG, atol=0.02)
        np.testing.assert_allclose(m.position[9:12], 0.0)   # finger tips: always 0

    # -------------------------------------------------------------------- home
    def test_home_arm_drives_home_at_a_finite_speed(self):
        c = self.c
        away = HOME + [10.0, -10.0, 10.0, 20.0, -20.0, 20.0]
        c.control_ok(set_joints_deg=list(away))
        t0 = time.monotonic()
        answer = c.call("in/home_arm", "HomeArm")
        self.assertEqual(answer.homearm_result, "KINOVA ARM HAS BEEN RETURNED HOME")
        self.assertGreaterEqual(time.monotonic() - t0, 1.0)   # homeArm sleeps 1 s before moveHome
        self.assertIsNotNone(c.wait_true(lambda q: np.abs(q - HOME).max() < 1e-6, timeout=4.0), "not home")
        self.assertTrue(c.wait_still())
        samples = c.true_samples(t0)
        speeds = np.abs(np.array([v for _, _, v in samples])).max(axis=0)
        self.assertTrue(np.all(speeds <= np.array(model.VELOCITY_LIMITS_DEG_S)), speeds)
        # when stopped, home_arm answers the same and nothing moves
        c.control_ok(set_joints_deg=list(away))
        c.call("in/stop", "Stop")
        c.call("in/home_arm", "HomeArm")
        for q in c.true_over(50):   # 0.5 s after its answer: nothing moved
            np.testing.assert_allclose(q, away, atol=1e-9)

    # ------------------------------------------------------------------ camera
    def fresh_frame(self):
        """A frame rendered from joints read after this call."""
        m = self.c.images.fresh(timeout=3.0)
        self.assertIsNotNone(m, "no camera frame")
        return np.frombuffer(m.data, np.uint8).reshape(m.height, m.width)

    @staticmethod
    def detect(image):
        import cv2
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        corners, ids, _ = cv2.aruco.detectMarkers(image, dictionary, parameters=cv2.aruco.DetectorParameters_create())
        if ids is None:
            return {}
        return {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}

    def assertTagAt(self, image, expected_corners_px, tolerance_px=2.0):
        found = self.detect(image)
        self.assertIn(model.TAG_ID, found, "tag not detected")
        error = np.abs(found[model.TAG_ID] - expected_corners_px).max()
        self.assertLess(error, tolerance_px, "tag corners %.2f px from the projection" % error)
        return found[model.TAG_ID]

    def test_camera_streams_at_rate_with_nominal_intrinsics(self):
        c = self.c
        t0 = time.monotonic()
        frames = c.images.next_n(31, timeout=5.0, after=t0)   # 1 s at the nominal 30 Hz
        infos = c.camera_info.since(t0)
        infos = [m for _, m in infos]
        rate = rate_hz(frames)
        self.assertGreaterEqual(rate, 20.0, "camera at %.1f Hz" % rate)
        m = frames[-1]
        self.assertEqual((m.width, m.height, m.encoding, m.step), (640, 480, "mono8", 640))
        self.assertEqual(len(m.data), 640 * 480)
        info = infos[-1]
        self.assertEqual((info.width, info.height), (640, 480))
        k = np.array(info.K).reshape(3, 3)
        self.assertAlmostEqual(k[0, 0], 600.0)
        self.assertAlmostEqual(k[1, 1], 600.0)
        self.assertEqual((k[0, 2], k[1, 2]), (320.0, 240.0))
        frame_stamps = {(f.header.stamp.secs, f.header.stamp.nsecs) for f in frames}
        for i in infos[-5:]:   # each camera_info goes with a frame of the same stamp
            self.assertIn((i.header.stamp.secs, i.header.stamp.nsecs), frame_stamps)
        image = np.frombuffer(m.data, np.uint8).reshape(480, 640).astype(float)
        self.assertGreater(image.std(), 5.0)     # a scene, not a blank

    def test_tag_visible_at_home_and_along_the_pick_and_place(self):
        c = self.c
        scene = model.Scene()
        above_a, at_a, above_b, at_b = pick_and_place_poses()
        for name, q in (("home", HOME), ("above A", above_a), ("A", at_a), ("above B", above_b), ("B", at_b)):
            with self.subTest(pose=name):
                c.control_ok(set_joints_deg=[float(v) for v in q])
                truth = c.true_deg(fresh=True)
                view = scene.tag_view(truth)
                self.assertTrue(view["visible"], "%s: the model says the tag is not in view" % name)
                self.assertTagAt(self.fresh_frame(), view["corners_px"])

    def test_camera_renders_the_true_joints_not_the_encoders(self):
        c = self.c
        scene = model.Scene()
        # joint 3 seized at 50 deg while its encoder still says home's 57.41
        c.control_ok(lock={"joint": 3, "at_deg": 50.0, "reading_deg": float(HOME[2])})
        truth = c.true_deg(fresh=True)
        encoders = np.array(c.joint_state.fresh().position[:6]) / DEG
        self.assertAlmostEqual(encoders[2], HOME[2], places=6)
        true_view, encoder_view = scene.tag_view(truth), scene.tag_view(encoders)
        self.assertGreater(np.abs(true_view["corners_px"] - encoder_view["corners_px"]).max(), 10.0)
        self.assertTagAt(self.fresh_frame(), true_view["corners_px"])

    def test_no_tag_when_it_faces_away(self):
        c = self.c
        scene = model.Scene()
        away = HOME.copy()
        away[5] += 180.0   # turn the hand: the plate now faces away from the camera
        self.assertFalse(scene.tag_view(away)["facing"])
        c.control_ok(set_joints_deg=list(away))
        self.assertEqual(self.detect(self.fresh_frame()), {})


class ModelTest(unittest.TestCase):
    """The fake's kinematics and camera world (no ROS)."""

    def test_forward_kinematics_matches_kinovas_home(self):
        tool = model.base_from_tool(model.HOME_DEG)
        # jaco2.md's check values for Kinova's home (tool frame in the base frame)
        np.testing.assert_allclose(tool[:3, 3], [0.2128, -0.2567, 0.5069], atol=0.001)
        np.testing.assert_allclose(tool[:3, :3], [[0.4357, -0.0529, 0.8985],
                                                  [0.8792, -0.1889, -0.4375],
                                                  [0.1928, 0.9806, -0.0358]], atol=0.001)

    def test_tool_down_poses_reach_a_and_b(self):
        above_a = model.solve_tool_down((0.16, -0.25, 0.12), model.HOME_DEG)
        for target in ((0.16, -0.25, 0.02), (-0.16, -0.25, 0.02)):
            q = model.solve_tool_down(target, above_a)
            tool = model.base_from_tool(q)
            np.testing.assert_allclose(tool[:3, 3], target, atol=1e-6)
            np.testing.assert_allclose(tool[:3, 2], [0, 0, -1], atol=1e-6)

    def test_tag_in_view_along_the_task_path(self):
        """Home -> above A -> A -> above A -> above B -> B, straight in joint space."""
        scene = model.Scene()
        above_a, at_a, above_b, at_b = pick_and_place_poses()
        legs = [HOME, above_a, at_a, above_a, above_b, at_b]
        for q0, q1 in zip(legs[:-1], legs[1:]):
            for s in np.linspace(0.0, 1.0, 21):
                view = scene.tag_view(q0 + s * (q1 - q0))
                self.assertTrue(view["visible"])
                self.assertLess(view["view_angle_deg"], 60.0)
                self.assertTrue(0.45 < view["distance_m"] < 0.75, view["distance_m"])


class ZRestartTest(unittest.TestCase):
    """Runs last: kills the fake (SIGKILL) and starts it again with the idealised
    --stop-aborts-goals, then checks the client reconnects."""

    def test_killed_fake_restarts_and_stop_aborts_goals_when_asked(self):
        c = Client.instance
        from actionlib_msgs.msg import GoalStatus as S
        t0 = time.monotonic()
        self.assertEqual(RIG.stop_fake(signal.SIGTERM), 0)
        self.assertLess(time.monotonic() - t0, 3.0, "SIGTERM took %.1f s" % (time.monotonic() - t0))
        RIG.start_fake(["--camera"])
        c.connect()
        before = c.action_connections()
        RIG.restart_fake(signal.SIGKILL, extra_args=["--stop-aborts-goals", "--seed", "8"])
        t_restart = rospy.Time.now()
        c.connect(stale=before)
        for client in (c.trajectory, c.trajectory_b):   # wait for the NEW server's status
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                status = client.action_client.last_status_msg
                if status is not None and status.header.stamp > t_restart:
                    break
                time.sleep(0.05)
        self.assertIsNotNone(c.joint_state.fresh(timeout=5.0), "no joint state after restart")
        c.reset()
        start = c.true_deg()
        c.trajectory.send_goal(Client.goal(start, [start + [20.0, 0, 0, 0, 0, 0]], [2.0]))
        c.wait_moved(0, 2.0, start)
        c.call("in/stop", "Stop")
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(2.0)))
        self.assertEqual(c.trajectory.get_state(), S.ABORTED)
        self.assertIn("in/stop", c.trajectory.get_result().error_string)
        here = c.true_deg()
        c.trajectory.send_goal(Client.goal(here, [here + 2.0], [0.5]))
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(2.0)))
        self.assertEqual(c.trajectory.get_state(), S.REJECTED)
        c.call("in/start", "Start")
        c.trajectory.send_goal(Client.goal(here, [here + 2.0], [0.5]))
        self.assertTrue(c.trajectory.wait_for_result(rospy.Duration(3.0)))
        self.assertEqual(c.trajectory.get_state(), S.SUCCEEDED)


if __name__ == "__main__":
    import warnings
    # rospy leaves sockets to the garbage collector and uses deprecated threading names
    warnings.filterwarnings("ignore", category=ResourceWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="rospy")
    unittest.main(testRunner=unittest.TextTestRunner(verbosity=2, warnings=None))
