#!/usr/bin/python3
"""fake_jaco2: a ROS 1 node that behaves as Kinova's kinova-ros driver for a
Jaco2 j2n6s300 (kinova_arm_driver) together with its
joint_trajectory_action_server, on a real ROS master, without hardware.

It follows kinova-ros branch noetic-devel as read in its sources (see
docs/ROS_RIG.md for each interface and the file:line that confirms it),
including the behaviours a client must cope with:
  * trajectories are replayed open loop as joint VELOCITIES (each point's
    `velocities`, held from the previous point's time to its own), positions
    are never servoed, joint names are checked as a set but velocities are
    applied in message order;
  * success means "the time is up and the arm is still" (goal tolerances off);
  * in/stop halts the arm but does not touch the action server: the goal
    later SUCCEEDS with the arm standing where it stopped;
  * the action server publishes no action feedback (only the controller's
    trajectory_controller/state topic); rejections and aborts carry no text.
Optional idealisations are flags (--stop-aborts-goals, --action-feedback).

Trainer/test channel (vlink never uses it): /fake_jaco2/control
(std_msgs/String, JSON), acknowledged on /fake_jaco2/control_ack, and the TRUE
joints on /fake_jaco2/true_joint_state.

Run with Debian's python: /usr/bin/python3 tests/ros/fake_jaco2.py --help
"""
import argparse
import collections
import faulthandler
import json
import math
import os
import signal
import sys
import threading
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
GENERATED_MSGS = os.environ.get("VLINK_ROS_PY",
                                os.path.join(HERE, "..", "..", "target", "ros-py"))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.abspath(GENERATED_MSGS))

import numpy as np  # noqa: E402

import jaco2_model as model  # noqa: E402

faulthandler.register(signal.SIGUSR1)   # `kill -USR1 <pid>` prints every thread's stack

DEG = math.pi / 180.0

# ---------------------------------------------------------------------------
# The simulated arm (Kinova's firmware + API as the driver sees it). No ROS here.
# ---------------------------------------------------------------------------


class SimulatedArm:
    """Six actuators and three fingers integrated in continuous time.

    Velocity commands (deg/s, as KinovaComm::setJointVelocities sends them) go to
    a FIFO and each moves the arm for one 10 ms cycle of the arm's DSP, clamped to
    the Jaco2's maximum speeds (kinova-ros README.md:217: the DSP loops every 10 ms,
    faster publishing fills a buffer of 2000, slower publishing cannot reach the
    requested speed). `stopped` is KinovaComm's software stop (in/stop): the FIFO
    is erased and every motion command is ignored until start. Thread-safe."""

    VELOCITY_CYCLE_S = 0.01               # README.md:217
    VELOCITY_FIFO_SIZE = 2000             # README.md:217
    FINGER_SPEED_UNITS_S = 3400.0         # assumption: 0 -> 6800 (closed) in 2 s
    HOME_SPEED_DEG_S = (20.0, 20.0, 20.0, 30.0, 30.0, 30.0)   # assumption: moveHome's speed
    HOMED_TOLERANCE_DEG = 1.0
    DEAD_READING_MIN_OFFSET_DEG = 5.0

    def __init__(self, start_deg, noise_deg, rng, clock=time.monotonic):
        self._mutex = threading.Lock()
        self._clock = clock
        self._t = clock()
        self._true_deg = np.array(start_deg, float)
        self._setpoint_deg = self._true_deg.copy()   # what getAngularCommand would give
        self._fifo = collections.deque()   # queued velocity commands, deg/s
        self._cycle_deg_s = None           # the command being executed
        self._cycle_end = 0.0
        self._homing = False
        self._fingers_units = np.zeros(model.FINGERS)
        self._finger_target_units = np.zeros(model.FINGERS)
        self._stopped = False
        self._locked = None       # {"index", "at_deg", "reading_deg"}
        self._noise_deg = float(noise_deg)
        self._rng = rng
        self._limits = [(-math.inf, math.inf) if lim is None else lim
                        for lim in model.POSITION_LIMITS_DEG]
        self._max_speed = np.array(model.VELOCITY_LIMITS_DEG_S)

    # -- integration (mutex held) -------------------------------------------
    def _home_targets_deg(self):
        targets = np.array(model.HOME_DEG, float)
        for j, lim in enumerate(model.POSITION_LIMITS_DEG):
            if lim is None:   # continuous joint: the nearest turn of its home angle
                targets[j] += 360.0 * round((self._true_deg[j] - targets[j]) / 360.0)
        return targets

    def _velocity_now_deg_s(self, now):
        """Velocity the actuators actually move with at `now`."""
        if self._stopped:
            return np.zeros(model.ARM_JOINTS)
        if self._homing:
            gap = self._home_targets_deg() - self._true_deg
            v = np.sign(gap) * np.array(self.HOME_SPEED_DEG_S)
            v[np.abs(gap) < 1e-9] = 0.0
        elif self._cycle_deg_s is not None and now < self._cycle_end:
            v = self._cycle_deg_s.copy()
        else:
            v = np.zeros(model.ARM_JOINTS)
        for j, (low, high) in enumerate(self._limits):
            if (self._true_deg[j] >= high and v[j] > 0) or (self._true_deg[j] <= low and v[j] < 0):
                v[j] = 0.0
        if self._locked is not None:
            v[self._locked["index"]] = 0.0
        return v

    def _advance(self, now):
        t = self._t
        if now <= t:
            return
        if self._homing and not self._stopped:
            targets = self._home_targets_deg()
            step = np.array(self.HOME_SPEED_DEG_S) * (now - t)
            moved = self._true_deg + np.clip(targets - self._true_deg, -step, step)
            if self._locked is not None:
                moved[self._locked["index"]] = self._true_deg[self._locked["index"]]
            self._true_deg = moved
            self._setpoint_deg = self._true_deg.copy()
            if np.allclose(self._true_deg, targets, atol=1e-9):
                self._homing = False
        elif not self._stopped:
            cursor = t
            while cursor < now:
                if self._cycle_deg_s is None:
                    if not self._fifo:
                        break
                    self._cycle_deg_s = self._fifo.popleft()
                    self._cycle_end = cursor + self.VELOCITY_CYCLE_S
                until = min(now, self._cycle_end)
                dt = until - cursor
                self._setpoint_deg += self._cycle_deg_s * dt
                self._true_deg += self._velocity_now_deg_s(cursor) * dt
                for j, (low, high) in enumerate(self._limits):
                    self._true_deg[j] = min(max(self._true_deg[j], low), high)
                cursor = until
                if cursor >= self._cycle_end:
                    self._cycle_deg_s = None
        if not self._stopped:
            step = self.FINGER_SPEED_UNITS_S * (now - t)
            self._fingers_units += np.clip(self._finger_target_units - self._fingers_units, -step, step)
        self._t = now

    # -- commands -------------------------------------------------------------
    def command_velocity(self, velocity_deg_s):
        """KinovaComm::setJointVelocities. False (ignored) when stopped."""
        with self._mutex:
            now = self._clock()
            self._advance(now)
            if self._stopped:
                return False
            if len(self._fifo) >= self.VELOCITY_FIFO_SIZE:
                return False
            self._homing = False
            self._fifo.append(np.clip(np.asarray(velocity_deg_s, float)[:model.ARM_JOINTS],
                                      -self._max_speed, self._max_speed))
            return True

    def _erase_velocity_commands(self):
        self._fifo.clear()
        self._cycle_deg_s = None

    def stop(self):
        """KinovaComm::stopAPI: halts at once, erases what was queued."""
        with self._mutex:
            self._advance(self._clock())
            self._stopped = True
            self._erase_velocity_commands()
            self._homing = False
            self._finger_target_units = self._fingers_units.copy()
            self._setpoint_deg = self._true_deg.copy()

    def start(self):
        """KinovaComm::startAPI."""
        with self._mutex:
            self._advance(self._clock())
            self._stopped = False

    @property
    def stopped(self):
        with self._mutex:
            return self._stopped

    def is_homed(self):
        with self._mutex:
            self._advance(self._clock())
            return bool(np.all(np.abs(self._home_targets_deg() - self._true_deg) < self.HOMED_TOLERANCE_DEG))

    def begin_homing(self):
        """kinova_api moveHome: returns at once, the arm drives itself home."""
        with self._mutex:
            self._advance(self._clock())
            if self._stopped:
                return False
            self._homing = True
            return True

    def command_fingers(self, target_units):
        """KinovaComm::setFingerPositions. False (ignored) when stopped."""
        with self._mutex:
            self._advance(self._clock())
            if self._stopped:
                return False
            self._finger_target_units = np.clip(np.asarray(target_units, float), 0.0, model.FINGER_MAX_UNITS)
            return True

    # -- trainer/test controls --------------------------------------------------
    def teleport(self, angles_deg):
        angles = np.asarray(angles_deg, float)
        if angles.shape != (model.ARM_JOINTS,) or not np.all(np.isfinite(angles)):
            raise ValueError("set_joints_deg needs 6 finite numbers")
        for j, lim in enumerate(model.POSITION_LIMITS_DEG):
            if lim is not None and not lim[0] <= angles[j] <= lim[1]:
                raise ValueError("joint %d: %.2f deg is outside its limits %s" % (j + 1, angles[j], lim))
        with self._mutex:
            self._advance(self._clock())
            if self._locked is not None:
                angles[self._locked["index"]] = self._locked["at_deg"]
            self._true_deg = angles
            self._setpoint_deg = angles.copy()
            self._erase_velocity_commands()
            self._homing = False

    def lock_joint(self, joint_number, at_deg, reading_deg=None):
        """Joint `joint_number` (1-based) seized at `at_deg`; its encoder freezes at
        `reading_deg`, or at a random dead reading."""
        index = int(joint_number) - 1
        if not 0 <= index < model.ARM_JOINTS:
            raise ValueError("lock.joint must be 1..6")
        at_deg = float(at_deg)
        lim = model.POSITION_LIMITS_DEG[index]
        if lim is not None and not lim[0] <= at_deg <= lim[1]:
            raise ValueError("joint %d: %.2f deg is outside its limits %s" % (index + 1, at_deg, lim))
        with self._mutex:
            self._advance(self._clock())
            if reading_deg is None:
                low, high = lim if lim is not None else (0.0, 360.0)
                while True:
                    reading_deg = float(self._rng.uniform(low, high))
                    if abs(reading_deg - at_deg) >= self.DEAD_READING_MIN_OFFSET_DEG:
                        break
            self._true_deg[index] = at_deg
            self._locked = {"index": index, "at_deg": at_deg, "reading_deg": float(reading_deg)}
            return dict(self._locked)

    def unlock(self):
        with self._mutex:
            self._advance(self._clock())
            if self._locked is not None:
                self._setpoint_deg[self._locked["index"]] = self._true_deg[self._locked["index"]]
            self._locked = None

    # -- readings -----------------------------------------------------------------
    def read(self):
        """What the API reports: encoder angles (noisy; a locked joint's frozen),
        velocities, the angular set point, finger positions."""
        with self._mutex:
            now = self._clock()
            self._advance(now)
            angles = self._true_deg + self._rng.normal(0.0, self._noise_deg, model.ARM_JOINTS)
            velocities = self._velocity_now_deg_s(now) + self._rng.normal(0.0, self._noise_deg, model.ARM_JOINTS)
            if self._locked is not None:
                angles[self._locked["index"]] = self._locked["reading_deg"]
                velocities[self._locked["index"]] = 0.0
            return {"angles_deg": angles, "velocities_deg_s": velocities,
                    "setpoint_deg": self._setpoint_deg.copy(),
                    "fingers_units": self._fingers_units.copy()}

    def truth(self):
        with self._mutex:
            now = self._clock()
            self._advance(now)
            return {"angles_deg": self._true_deg.copy(),
                    "velocities_deg_s": self._velocity_now_deg_s(now),
                    "fingers_units": self._fingers_units.copy(),
                    "stopped": self._stopped, "homing": self._homing,
                    "locked": dict(self._locked) if self._locked else None}


# ---------------------------------------------------------------------------
# ROS side
# ---------------------------------------------------------------------------

def run_periodic(name, rate_hz, step, is_shutdown, catch_up_s=0.0):
    """Calls step(tick_time) at rate_hz on a daemon thread, on a drift-free grid of
    time.monotonic() tick times. A thread delayed by the machine (Python, a loaded
    CPU) runs the missed ticks at once when catch_up_s > 0 (up to that much), as a
    healthy real-time loop would have run them; otherwise it skips them."""
    period = 1.0 / rate_hz

    def loop():
        tick = time.monotonic()
        while not is_shutdown():
            try:
                step(tick)
            except Exception:  # keep the node alive; say what broke
                if not is_shutdown():
                    sys.stderr.write("fake_jaco2: %s failed:\n%s" % (name, traceback.format_exc()))
            tick += period
            delay = tick - time.monotonic()
            if delay < -max(period, catch_up_s):
                tick = time.monotonic()
            elif delay > 0:
                time.sleep(delay)

    thread = threading.Thread(target=loop, name=name, daemon=True)
    thread.start()
    return thread


READY_PARAM = "/fake_jaco2/ready_pid"
EXIT_GRACE_S = 3.0


def install_signal_handlers(rospy):
    """SIGTERM/SIGINT end the node. rospy's own handler shuts down from inside the
    signal, which deadlocks when the main thread is in the middle of a call to the
    master; here the shutdown runs on its own thread, and the process exits
    EXIT_GRACE_S later whatever happens."""
    def on_signal(signum, _frame):
        threading.Thread(target=rospy.signal_shutdown, args=("signal %d" % signum,), daemon=True).start()
        threading.Timer(EXIT_GRACE_S, os._exit, args=(128 + signum,)).start()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)


def sets_equal(a, b):
    """joint_trajectory_action_server.cpp's setsEqual: same size, each name exactly once in the other."""
    return len(a) == len(b) and all(b.count(x) == 1 for x in a) and all(a.count(x) == 1 for x in b)


class FakeJaco2:
    CONTROLLER_RATE_HZ = 100.0     # timer_pub_joint_vel_ (kinova_joint_trajectory_controller.cpp)
    CONTROLLER_STATE_RATE_HZ = 10.0  # update_state()'s ros::Rate(10)
    WATCHDOG_PERIOD_S = 1.0
    WATCHDOG_SILENCE_S = 5.0

    def __init__(self, args):
        import rospy
        import actionlib
        from std_msgs.msg import String
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory
        from control_msgs.msg import FollowJointTrajectoryAction, FollowJointTrajectoryFeedback
        from kinova_msgs.msg import (FingerPosition, JointAngles, JointVelocity,
                                     SetFingersPositionAction)
        from kinova_msgs.srv import HomeArm, Start, Stop
        self.rospy = rospy
        self.msgs = {"JointState": JointState, "JointTrajectory": JointTrajectory,
                     "Feedback": FollowJointTrajectoryFeedback, "JointAngles": JointAngles,
                     "JointVelocity": JointVelocity, "FingerPosition": FingerPosition,
                     "String": String}
        self.args = args
        robot = args.robot
        if len(robot) < 6 or robot[3] != "6" or robot[5] != "3":
            raise SystemExit("fake_jaco2: only 6-joint, 3-finger robots (like j2n6s300) are simulated, not %r" % robot)
        self.robot = robot
        driver = "/%s_driver" % robot
        seeds = np.random.SeedSequence(args.seed).spawn(2)   # arm, camera
        self.arm = SimulatedArm(args.start_deg, args.noise_deg, np.random.default_rng(seeds[0]))

        # Names as kinova_arm.cpp builds them: tf_prefix_ = robot name + "_".
        self.arm_joint_names = ["%s_joint_%d" % (robot, i + 1) for i in range(model.ARM_JOINTS)]
        self.finger_names = ["%s_joint_finger_%d" % (robot, i + 1) for i in range(model.FINGERS)]
        self.finger_tip_names = ([] if args.indigo_joint_state else
                                 ["%s_joint_finger_tip_%d" % (robot, i + 1) for i in range(model.FINGERS)])
        self.silenced = False
        self.camera_silenced = False   # the camera stops publishing (a cable out, a hung driver)
        self.reject_next_goal = None

        rospy.init_node("%s_driver" % robot, anonymous=False, disable_signals=True)
        install_signal_handlers(rospy)
        for name, value in (("robot_type", robot), ("robot_name", robot),
                            ("status_interval_seconds", 1.0 / args.rate_hz)):
            rospy.set_param(driver + "/" + name, value)

        # kinova_arm.cpp: publishers (queue 2), subscriber in/joint_velocity, services.
        self.pub_joint_state = rospy.Publisher(driver + "/out/joint_state", JointState, queue_size=2)
        self.pub_joint_angles = rospy.Publisher(driver + "/out/joint_angles", JointAngles, queue_size=2)
        self.pub_joint_command = rospy.Publisher(driver + "/out/joint_command", JointAngles, queue_size=2)
        self.pub_finger_position = rospy.Publisher(driver + "/out/finger_position", FingerPosition, queue_size=2)
        # kinova subscribes with a queue of 1; this Python node can stall for longer than its C++
        # spinner, so it keeps a few more rather than lose distance (each command is 10 ms of motion)
        rospy.Subscriber(driver + "/in/joint_velocity", JointVelocity, self.on_joint_velocity, queue_size=20)
        rospy.Service(driver + "/in/stop", Stop, self.on_stop)
        rospy.Service(driver + "/in/start", Start, self.on_start)
        rospy.Service(driver + "/in/home_arm", HomeArm, self.on_home_arm)

        # kinova_joint_trajectory_controller.cpp (inside the driver node).
        self.replay_mutex = threading.Lock()
        self.replay_points = []          # traj_command_points_
        self.replay_velocities_deg_s = []  # kinova_angle_command_
        self.replay_index = 0            # traj_command_points_index_ (NOT reset by a new command)
        self.replay_started = 0.0
        self.replay_running = False
        self.pub_velocity = rospy.Publisher(driver + "/in/joint_velocity", JointVelocity, queue_size=2)
        self.pub_controller_state = rospy.Publisher(driver + "/trajectory_controller/state",
                                                    FollowJointTrajectoryFeedback, queue_size=1)
        rospy.Subscriber(driver + "/trajectory_controller/command", JointTrajectory,
                         self.on_controller_command, queue_size=1)

        # kinova_fingers_action.cpp: SimpleActionServer <driver>/fingers_action/finger_positions.
        self.fingers_server = actionlib.SimpleActionServer(
            driver + "/fingers_action/finger_positions", SetFingersPositionAction,
            execute_cb=self.execute_fingers, auto_start=False)

        # joint_trajectory_action_server.cpp (its own node in kinova-ros; here in-process,
        # wired to the controller by the same topics).
        server_ns = "/%s_joint_trajectory_action_server" % robot   # its node name in kinova_moveit's launch
        self.goal_time_constraint = float(rospy.get_param(server_ns + "/constraints/goal_time", 0.0))
        self.stopped_velocity_tolerance = float(
            rospy.get_param(server_ns + "/constraints/stopped_velocity_tolerance", 0.01))
        self.goal_constraints = {n: float(rospy.get_param("%s/constraints/%s/goal" % (server_ns, n), -1.0))
                                 for n in self.arm_joint_names}
        self.active_goal = None
        self.first_feedback = True
        self.start_time = None
        self.current_trajectory = None
        self.last_controller_state = None
        self.pub_controller_command = rospy.Publisher(driver + "/trajectory_controller/command",
                                                      JointTrajectory, queue_size=1)
        rospy.Subscriber(driver + "/trajectory_controller/state", FollowJointTrajectoryFeedback,
                         self.on_controller_state, queue_size=1)
        self.trajectory_server = actionlib.ActionServer(
            "/%s/follow_joint_trajectory" % robot, FollowJointTrajectoryAction,
            self.on_trajectory_goal, self.on_trajectory_cancel, auto_start=False)
        self.server_lock = self.trajectory_server.lock

        # Trainer/test channel.
        self.pub_true_state = rospy.Publisher("/fake_jaco2/true_joint_state", JointState, queue_size=10)
        self.pub_control_ack = rospy.Publisher("/fake_jaco2/control_ack", String, queue_size=20)
        rospy.Subscriber("/fake_jaco2/control", String, self.on_control, queue_size=20)

        down = rospy.core.is_shutdown_requested
        run_periodic("status_timer", args.rate_hz, self.publish_status, down)
        run_periodic("trajectory_replay", self.CONTROLLER_RATE_HZ, self.replay_step, down, catch_up_s=1.0)
        run_periodic("controller_state", self.CONTROLLER_STATE_RATE_HZ, self.publish_controller_state, down)
        run_periodic("true_state", args.true_rate_hz, self.publish_true_state, down)
        run_periodic("action_watchdog", 1.0 / self.WATCHDOG_PERIOD_S, self.watchdog, down)
        if args.camera:
            self.start_camera(seeds[1])

        # As the real action server: start once the controller state has been heard.
        deadline = time.monotonic() + 10.0
        while self.last_controller_state is None and not rospy.is_shutdown() and time.monotonic() < deadline:
            time.sleep(0.02)
        self.fingers_server.start()
        self.trajectory_server.start()
        rospy.set_param(READY_PARAM, os.getpid())   # rig.py waits for this
        rospy.loginfo("fake_jaco2 ready: %s driver%s, joint states at %.1f Hz",
                      robot, " with camera" if args.camera else "", args.rate_hz)

    # ------------------------------------------------------------------ driver
    def publish_status(self, _tick=None):
        """KinovaArm::statusTimer -> publishJointAngles, publishFingerPosition."""
        if self.silenced:
            return
        stamp = self.rospy.Time.now()
        reading = self.arm.read()
        angles = reading["angles_deg"]
        fingers = reading["fingers_units"]
        msg = self.msgs["JointState"]()
        msg.header.stamp = stamp
        msg.name = self.arm_joint_names + self.finger_names + self.finger_tip_names
        finger_rad = [float(u) * model.FINGER_DEG_PER_UNIT * DEG for u in fingers]
        tips = [0.0] * len(self.finger_tip_names)
        msg.position = [float(a) * DEG for a in angles] + finger_rad + tips
        msg.velocity = [float(v) * DEG for v in reading["velocities_deg_s"]] + [0.0] * (len(msg.name) - 6)
        msg.effort = [0.0] * len(msg.name)
        self.pub_joint_angles.publish(self.joint_angles_msg(angles))
        self.pub_joint_command.publish(self.joint_angles_msg(reading["setpoint_deg"]))
        self.pub_joint_state.publish(msg)
        finger_msg = self.msgs["FingerPosition"](*[float(u) for u in fingers])
        self.pub_finger_position.publish(finger_msg)

    def joint_angles_msg(self, angles_deg):
        msg = self.msgs["JointAngles"]()
        (msg.joint1, msg.joint2, msg.joint3, msg.joint4, msg.joint5, msg.joint6) = [float(a) for a in angles_deg]
        msg.joint7 = 0.0
        return msg

    def on_joint_velocity(self, msg):
        """KinovaArm::jointVelocityCallback: deg/s, ignored while stopped. The replay's own
        commands (published for observers) were already handed to the arm in-process."""
        if msg._connection_header.get("callerid") == self.rospy.get_name():
            return
        self.arm.command_velocity([msg.joint1, msg.joint2, msg.joint3, msg.joint4, msg.joint5, msg.joint6])

    def on_stop(self, request):
        from kinova_msgs.srv import StopResponse
        self.rospy.loginfo("fake_jaco2: in/stop called by %s",
                           getattr(request, "_connection_header", {}).get("callerid", "?"))
        self.arm.stop()
        if self.args.stop_aborts_goals:
            with self.server_lock:
                self.abort_active_goal("arm stopped (in/stop)")
        return StopResponse("Arm stopped")

    def on_start(self, _request):
        from kinova_msgs.srv import StartResponse
        self.arm.start()
        return StartResponse("Arm started")

    def on_home_arm(self, _request):
        """KinovaArm::homeArmServiceCallback -> KinovaComm::homeArm, initFingers."""
        from kinova_msgs.srv import HomeArmResponse
        rospy = self.rospy
        if self.arm.stopped:
            rospy.loginfo("Arm is stopped, cannot home")
        elif self.arm.is_homed():
            rospy.loginfo('Arm is already in "home" position')
        else:
            self.arm.stop()
            time.sleep(1.0)          # homeArm: stopAPI, 1 s, startAPI, moveHome
            self.arm.start()
            rospy.loginfo("Homing the arm")
            self.arm.begin_homing()
        self.arm.command_fingers([0.0, 0.0, 0.0])   # initFingers: open fully
        return HomeArmResponse("KINOVA ARM HAS BEEN RETURNED HOME")

    def execute_fingers(self, goal):
        """KinovaFingersActionServer::actionCallback (10 Hz loop, tolerance 64 units,
        stall 1 unit in 0.5 s; no feedback is published, as in the source)."""
        from kinova_msgs.msg import FingerPosition, SetFingersPositionResult
        rospy = self.rospy
        tolerance_units, stall_units, stall_s, rate_hz = 6400.0 * 0.01, 1.0, 0.5, 10.0

        def result(units):
            return SetFingersPositionResult(FingerPosition(*[float(u) for u in units]))

        current = self.arm.read()["fingers_units"]
        if self.arm.stopped:
            rospy.loginfo("Could not complete finger action because the arm is stopped")
            self.fingers_server.set_aborted(result(current))
            return
        target = np.array([goal.fingers.finger1, goal.fingers.finger2, goal.fingers.finger3], float)
        last_moving_time, last_moving_units = time.monotonic(), current.copy()
        self.arm.command_fingers(target)
        while True:
            if self.arm.stopped:
                self.fingers_server.set_aborted(result(current))
                return
            if self.fingers_server.is_preempt_requested() or rospy.is_shutdown():
                self.arm.stop()
                self.arm.start()
                self.fingers_server.set_preempted(result(current))
                return
            current = self.arm.read()["fingers_units"]
            now = time.monotonic()
            if np.all(np.abs(target - current) <= tolerance_units):
                self.fingers_server.set_succeeded(result(current))
                return
            if not np.all(np.abs(last_moving_units - current) <= stall_units):
                last_moving_time, last_moving_units = now, current.copy()
            elif now - last_moving_time > stall_s:
                self.arm.stop()
                self.arm.start()
                self.fingers_server.set_aborted(result(current))
                return
            time.sleep(1.0 / rate_hz)

    # --------------------------------------------------- trajectory controller
    def on_controller_command(self, trajectory):
        """JointTrajectoryController::commandCB."""
        rospy = self.rospy
        for name in self.arm_joint_names:
            if name not in trajectory.joint_names:
                rospy.logerr("Joint name : %s not found in the msg.", name)
                return
        for j, point in enumerate(trajectory.points):
            if not point.positions:
                rospy.logerr("Positions in trajectory command cannot be empty at point: %d", j)
                return
            if len(point.positions) != model.ARM_JOINTS:
                rospy.logerr("Positions at point %d has size %d in trajectory command, which does not "
                             "match joint number! ", j, len(point.positions))
                return
            if point.velocities and len(point.velocities) != model.ARM_JOINTS:
                rospy.logerr("Velocities at point %d has size %d in trajectory command, which does not "
                             "match joint number! ", j, len(point.velocities))
                return
            if not point.velocities:
                # kinova-ros indexes velocities[0..5] anyway: undefined behaviour on the real driver.
                rospy.logerr("fake_jaco2: point %d has no velocities; kinova-ros's controller would read "
                             "them out of bounds (undefined behaviour). Command ignored.", j)
                return
        if not trajectory.points:
            rospy.logwarn("fake_jaco2: empty trajectory command: stops the replay here; on kinova-ros it "
                          "is undefined behaviour in commandCB (issue #191: the driver died)")
        with self.replay_mutex:
            self.replay_points = list(trajectory.points)
            # velocities by message index, whatever joint_names says (as kinova-ros does)
            self.replay_velocities_deg_s = [[v / DEG for v in p.velocities[:model.ARM_JOINTS]]
                                            for p in trajectory.points]
            self.replay_started = time.monotonic()
            self.replay_running = True
        rospy.loginfo("Trajectory controller Receive trajectory with points number: %d",
                      len(trajectory.points))

    def replay_step(self, tick):
        """JointTrajectoryController::pub_joint_vel at 100 Hz (times from the tick grid)."""
        with self.replay_mutex:
            if not self.replay_running:
                return
            if self.replay_index < len(self.replay_velocities_deg_s):
                velocity = self.replay_velocities_deg_s[self.replay_index]
                elapsed = tick - self.replay_started
                if elapsed >= self.replay_points[self.replay_index].time_from_start.to_sec():
                    self.replay_index += 1
            else:
                velocity = None
                self.replay_points = []
                self.replay_velocities_deg_s = []
                self.replay_index = 0
                self.replay_running = False
        if velocity is not None:
            # the controller publishes on <driver>/in/joint_velocity, which the driver's own
            # subscriber feeds to the arm: here handed over in-process, and published for observers
            self.arm.command_velocity(velocity)
            msg = self.msgs["JointVelocity"](*([float(v) for v in velocity] + [0.0]))
            self.pub_velocity.publish(msg)

    def publish_controller_state(self, _tick=None):
        """JointTrajectoryController::update_state at 10 Hz (desired = angular command,
        desired.velocities left at zero, as in the source)."""
        if self.silenced:
            return
        stamp = self.rospy.Time.now()
        reading = self.arm.read()
        msg = self.msgs["Feedback"]()
        msg.header.stamp = stamp
        msg.header.frame_id = "root"
        msg.joint_names = list(self.arm_joint_names)
        desired = [float(a) * DEG for a in reading["setpoint_deg"]]
        actual = [float(a) * DEG for a in reading["angles_deg"]]
        msg.desired.positions = desired
        msg.desired.velocities = [0.0] * model.ARM_JOINTS
        msg.actual.positions = actual
        msg.actual.velocities = [float(v) * DEG for v in reading["velocities_deg_s"]]
        msg.error.positions = [a - d for a, d in zip(actual, desired)]
        msg.error.velocities = [0.0] * model.ARM_JOINTS
        self.pub_controller_state.publish(msg)

    # ------------------------------------------------------------ action server
    def stop_controller(self):
        empty = self.msgs["JointTrajectory"]()
        empty.joint_names = list(self.arm_joint_names)
        self.pub_controller_command.publish(empty)

    def on_trajectory_goal(self, goal_handle):
        """JointTrajectoryActionController::goalCBFollow (called with the server lock held)."""
        from control_msgs.msg import FollowJointTrajectoryResult as Result
        rospy = self.rospy
        rospy.loginfo("Joint_trajectory_action_server received goal!")
        if self.reject_next_goal is not None:
            reason, self.reject_next_goal = self.reject_next_goal, None
            goal_handle.set_rejected(Result(Result.INVALID_GOAL, reason), reason)
            return
        trajectory = goal_handle.get_goal().trajectory
        if not sets_equal(self.arm_joint_names, list(trajectory.joint_names)):
            rospy.logerr("Joints on incoming goal don't match our joints")
            goal_handle.set_rejected()
            return
        if self.args.stop_aborts_goals and self.arm.stopped:
            text = "arm stopped (in/stop): call in/start first"
            goal_handle.set_rejected(Result(Result.INVALID_GOAL, text), text)
            return
        if self.active_goal is not None:
            self.stop_controller()
            self.active_goal.set_canceled()
            self.active_goal = None
        goal_handle.set_accepted()
        rospy.loginfo("Joint_trajectory_action_server accepted goal!")
        problem = self.unsimulable(trajectory)
        if problem:
            rospy.logerr("fake_jaco2: %s", problem)
            goal_handle.set_aborted(Result(Result.INVALID_GOAL, problem), problem)
            return
        self.active_goal = goal_handle
        self.first_feedback = True
        self.current_trajectory = trajectory
        self.pub_controller_command.publish(trajectory)

    @staticmethod
    def unsimulable(trajectory):
        """Goals on which kinova-ros has undefined behaviour: the fake aborts them loudly."""
        if not trajectory.points:
            return ("fake_jaco2: trajectory has no points (kinova-ros never ends such a goal, and its "
                    "controller reads point 0 regardless: undefined behaviour)")
        for j, point in enumerate(trajectory.points):
            if len(point.velocities) != model.ARM_JOINTS or len(point.positions) != model.ARM_JOINTS:
                return ("fake_jaco2: point %d needs 6 positions and 6 velocities (kinova-ros drives the "
                        "arm from the velocities only, and reads them even when absent)" % j)
        return None

    def on_trajectory_cancel(self, goal_handle):
        """JointTrajectoryActionController::cancelCBFollow (server lock held)."""
        if self.active_goal is not None and self.active_goal == goal_handle:
            self.stop_controller()
            goal_handle.set_canceled()
            self.active_goal = None

    def abort_active_goal(self, reason):
        """Server lock held."""
        from control_msgs.msg import FollowJointTrajectoryResult as Result
        if self.active_goal is None:
            return False
        self.stop_controller()
        self.active_goal.set_aborted(Result(0, reason), reason)
        self.active_goal = None
        return True

    def on_controller_state(self, msg):
        """JointTrajectoryActionController::controllerStateCB."""
        rospy = self.rospy
        with self.server_lock:
            self.last_controller_state = msg
            now = rospy.Time.now()
            if self.active_goal is None or not self.current_trajectory.points:
                return
            points = self.current_trajectory.points
            if self.args.action_feedback:
                self.active_goal.publish_feedback(msg)
            if self.first_feedback:
                self.start_time = msg.header.stamp
                self.first_feedback = False
            if now - self.start_time < points[0].time_from_start:
                return
            if not sets_equal(self.arm_joint_names, list(msg.joint_names)):
                rospy.logerr_once("Joint names from the controller don't match our joint names.")
                return
            end_time = self.start_time + points[-1].time_from_start
            goal_time = rospy.Duration.from_sec(self.goal_time_constraint)
            if end_time - now < goal_time:
                inside = True
                for i, name in enumerate(msg.joint_names):
                    # kinova-ros compares by index, not by name
                    abs_error = abs(msg.actual.positions[i] - points[-1].positions[i])
                    constraint = self.goal_constraints[name]
                    if constraint >= 0 and abs_error > constraint:
                        inside = False
                    if msg.desired.velocities and abs(msg.desired.velocities[i]) < 1e-6:
                        if abs(msg.actual.velocities[i]) > self.stopped_velocity_tolerance:
                            inside = False
                    if not inside:
                        break
                if inside:
                    self.active_goal.set_succeeded()
                    self.active_goal = None
                    self.first_feedback = True
                elif now - end_time < goal_time:
                    pass   # still some time left to make it
                else:
                    rospy.logwarn("Aborting because we wound up outside the goal constraints")
                    self.active_goal.set_aborted()
                    self.active_goal = None

    def watchdog(self, _tick=None):
        """JointTrajectoryActionController::watchdog (1 Hz)."""
        rospy = self.rospy
        with self.server_lock:
            if self.active_goal is None:
                return
            now = rospy.Time.now()
            if self.last_controller_state is None:
                rospy.logwarn("Aborting goal because we have never heard a controller state message.")
            elif (now - self.last_controller_state.header.stamp).to_sec() > self.WATCHDOG_SILENCE_S:
                rospy.logwarn("Aborting goal because we haven't heard from the controller in %.3f seconds",
                              (now - self.last_controller_state.header.stamp).to_sec())
            else:
                return
            self.stop_controller()
            self.active_goal.set_aborted()
            self.active_goal = None

    # ---------------------------------------------------------- trainer channel
    def publish_true_state(self, _tick=None):
        msg = self.msgs["JointState"]()
        msg.header.stamp = self.rospy.Time.now()
        truth = self.arm.truth()
        msg.name = self.arm_joint_names + self.finger_names
        msg.position = ([float(a) * DEG for a in truth["angles_deg"]]
                        + [float(u) * model.FINGER_DEG_PER_UNIT * DEG for u in truth["fingers_units"]])
        msg.velocity = [float(v) * DEG for v in truth["velocities_deg_s"]] + [0.0] * model.FINGERS
        self.pub_true_state.publish(msg)

    def on_control(self, msg):
        ack = {"ok": True}
        try:
            command = json.loads(msg.data)
            if not isinstance(command, dict):
                raise ValueError("a control message is a JSON object")
            if "id" in command:
                ack["id"] = command.pop("id")
            if len(command) != 1:
                raise ValueError("exactly one command per message, got %s" % sorted(command))
            (key, value), = command.items()
            ack["command"] = key
            ack.update(self.apply_control(key, value) or {})
        except Exception as error:  # bad JSON, unknown key, bad values: say so
            ack["ok"] = False
            ack["error"] = "%s: %s" % (type(error).__name__, error)
            self.rospy.logwarn("fake_jaco2 control %r refused: %s", msg.data, ack["error"])
        self.pub_control_ack.publish(self.msgs["String"](json.dumps(ack)))

    def apply_control(self, key, value):
        if key == "lock":
            if not isinstance(value, dict) or "joint" not in value or "at_deg" not in value:
                raise ValueError('lock needs {"joint": 1..6, "at_deg": angle[, "reading_deg": angle]}')
            locked = self.arm.lock_joint(value["joint"], value["at_deg"], value.get("reading_deg"))
            return {"joint": locked["index"] + 1, "at_deg": locked["at_deg"], "reading_deg": locked["reading_deg"]}
        if key == "unlock":
            self.arm.unlock()
            return None
        if key == "reject_next_goal":
            self.reject_next_goal = None if value is None else str(value)   # null: no longer
            return None
        if key == "abort_active":
            with self.server_lock:
                return {"aborted": self.abort_active_goal(str(value))}
        if key == "silence":
            if not isinstance(value, bool):
                raise ValueError("silence takes true or false")
            self.silenced = value
            return None
        if key == "camera_silence":
            if not isinstance(value, bool):
                raise ValueError("camera_silence takes true or false")
            self.camera_silenced = value
            return None
        if key == "set_joints_deg":
            self.arm.teleport(value)
            return None
        if key == "status":   # a question, not a change: what a test cannot see on the topics
            return {"stopped": self.arm.stopped, "silenced": self.silenced,
                    "camera_silenced": self.camera_silenced,
                    "goal_active": self.active_goal is not None}
        raise ValueError("unknown command %r (lock, unlock, reject_next_goal, abort_active, silence, "
                         "camera_silence, set_joints_deg, status)" % key)

    # -------------------------------------------------------------------- camera
    def start_camera(self, seed_sequence):
        from sensor_msgs.msg import CameraInfo, Image
        rospy = self.rospy
        scene = model.Scene(camera_position_m=self.args.camera_position,
                            camera_look_at_m=self.args.camera_look_at)
        renderer = model.Renderer(scene, seed=int(seed_sequence.generate_state(1)[0]))
        pub_image = rospy.Publisher("/camera/image_raw", Image, queue_size=2)
        pub_info = rospy.Publisher("/camera/camera_info", CameraInfo, queue_size=2)
        info = CameraInfo()
        info.header.frame_id = "camera_optical_frame"
        info.width, info.height = model.IMAGE_WIDTH_PX, model.IMAGE_HEIGHT_PX
        info.distortion_model = "plumb_bob"
        info.D = [0.0] * 5
        nominal_k = np.array(model.NOMINAL_K, float)
        info.K = [float(v) for v in nominal_k.ravel()]
        info.R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.P = [float(v) for v in np.hstack([nominal_k, np.zeros((3, 1))]).ravel()]

        def frame(_tick):
            if self.camera_silenced:
                return
            stamp = rospy.Time.now()   # before reading the joints: a frame shows joints at or after its stamp
            angles_deg = self.arm.truth()["angles_deg"]   # the TRUE joints, never the encoders
            pixels = renderer.render(angles_deg)
            image = Image()
            image.header.stamp = stamp
            image.header.frame_id = info.header.frame_id
            image.height, image.width = pixels.shape
            image.encoding = "mono8"
            image.is_bigendian = 0
            image.step = image.width
            image.data = pixels.tobytes()
            info.header.stamp = stamp
            pub_image.publish(image)
            pub_info.publish(info)

        run_periodic("camera", self.args.camera_rate_hz, frame, rospy.core.is_shutdown_requested)


def parse_vector(text, length):
    values = [float(v) for v in text.replace(",", " ").split()]
    if len(values) != length:
        raise argparse.ArgumentTypeError("expected %d numbers, got %r" % (length, text))
    return tuple(values)


def parse_args(argv):
    parser = argparse.ArgumentParser(
        description="Fake Kinova Jaco2 driver (kinova-ros noetic-devel interfaces) for tests. "
                    "Needs a ROS master (ROS_MASTER_URI) and the classes from tests/ros/setup.sh.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--robot", default="j2n6s300", help="kinova_robotType/robot name (6 joints, 3 fingers)")
    parser.add_argument("--rate-hz", type=float, default=10.0,
                        help="joint_state rate (kinova: 1/status_interval_seconds, 0.1 s by default)")
    parser.add_argument("--noise-deg", type=float, default=0.01, help="encoder noise, 1 sigma")
    parser.add_argument("--seed", type=int, default=0, help="random seed (noise, dead readings, camera)")
    parser.add_argument("--start-deg", type=lambda s: parse_vector(s, 6), default=model.HOME_DEG,
                        help="initial actuator angles, 6 comma-separated degrees")
    parser.add_argument("--true-rate-hz", type=float, default=100.0, help="/fake_jaco2/true_joint_state rate")
    parser.add_argument("--indigo-joint-state", action="store_true",
                        help="9 joint_state names as kinova-ros indigo-devel (no joint_finger_tip_*)")
    parser.add_argument("--stop-aborts-goals", action="store_true",
                        help="idealised driver: in/stop aborts the active goal and goals are rejected "
                             "until in/start (kinova-ros does neither)")
    parser.add_argument("--action-feedback", action="store_true",
                        help="also publish the controller state as action feedback (kinova-ros does not)")
    parser.add_argument("--camera", action="store_true", help="publish /camera/image_raw and /camera/camera_info")
    parser.add_argument("--camera-rate-hz", type=float, default=30.0)
    parser.add_argument("--camera-position", type=lambda s: parse_vector(s, 3), default=model.CAMERA_POSITION_M,
                        help="TRUE camera position in the arm's base frame, m")
    parser.add_argument("--camera-look-at", type=lambda s: parse_vector(s, 3), default=model.CAMERA_LOOK_AT_M,
                        help="TRUE point the camera looks at, base frame, m")
    import rospy
    return parser.parse_args(rospy.myargv(argv)[1:])


def main(argv):
    args = parse_args(argv)
    FakeJaco2(args)
    import rospy
    while not rospy.core.is_shutdown_requested():   # a signal, or the master replaced us
        time.sleep(0.1)
    deadline = time.monotonic() + EXIT_GRACE_S
    while not rospy.core.is_shutdown() and time.monotonic() < deadline:   # unregistering
        time.sleep(0.05)
    os._exit(0)   # do not wait for library threads


if __name__ == "__main__":
    main(sys.argv)
