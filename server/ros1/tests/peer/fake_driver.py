#!/usr/bin/python3
"""A minimal stand-in for kinova-ros, for vlink-ros1's integration tests (rospy).

It offers what vlink-ros1 uses of kinova-ros, under kinova-ros's names:
  /<robot>_driver/out/joint_state   sensor_msgs/JointState every --period s: kinova-ros's 12 names
                                    (arm, fingers, finger tips), but in a SHUFFLED order, so a
                                    client that reads by position gets wrong values
  /<robot>/follow_joint_trajectory  FollowJointTrajectory (actionlib.ActionServer, as kinova-ros):
                                    rejects goals whose joints are not the six arm joints, whose
                                    points lack velocities or that last over 30 s (with a text);
                                    aborts, with error_code
                                    -4 and an error_string, a trajectory taking joint 2 out of
                                    47..313 deg; cancels the active goal on a new one or a cancel;
                                    moves the joints along the trajectory and succeeds at its end;
                                    feedback at 20 Hz
  /<robot>_driver/fingers_action/finger_positions  SetFingersPosition (SimpleActionServer)
  /<robot>_driver/in/stop, in/start kinova_msgs/Stop, Start ("Arm stopped", "Arm started")
With --camera: /camera/image_raw (rgb8), /camera/image_bgr (bgr8), /camera/image_mono (mono8),
/camera/image_raw/compressed, /camera/camera_info, at 10 Hz.

Every event (goal received, cancel received, service called, ...) is a JSON line in --events,
with `t` = time.time() when it happened. "READY" on stdout once everything is up.

This is not the full fake Jaco2 driver (tests/ros/fake_jaco2.py); it is the smallest peer that
exercises the client's protocol paths.
"""

import argparse
import json
import math
import os
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import actionlib  # noqa: E402
import rospy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, JointState  # noqa: E402
from actionlib_msgs.msg import GoalID  # noqa: E402

from vendored_msgs import msg_class, srv_class  # noqa: E402

HOME_DEG = [275.29, 167.58, 57.41, 240.82, 82.84, 75.82]
FINGER_RAD_PER_UNIT = 80.0 / 6800.0 * math.pi / 180.0  # kinova_arm.cpp:148, :620


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--robot", default="j2n6s300")
    p.add_argument("--period", type=float, default=0.1)
    p.add_argument("--events", required=True)
    p.add_argument("--camera", action="store_true")
    p.add_argument("--drop-first-goal", action="store_true")
    args = p.parse_args()

    robot = args.robot
    arm = ["%s_joint_%d" % (robot, i) for i in range(1, 7)]
    fingers = ["%s_joint_finger_%d" % (robot, i) for i in range(1, 4)]
    tips = ["%s_joint_finger_tip_%d" % (robot, i) for i in range(1, 4)]
    # kinova-ros's order is arm, fingers, tips; this one is deliberately mixed up.
    order = [tips[1], arm[3], fingers[0], arm[0], arm[5], tips[0],
             arm[1], fingers[2], arm[4], tips[2], arm[2], fingers[1]]

    events = open(args.events, "a", buffering=1)
    lock = threading.RLock()

    def log(event, **kw):
        kw["event"] = event
        kw["t"] = time.time()
        with lock:
            events.write(json.dumps(kw) + "\n")

    FJT = msg_class("control_msgs/FollowJointTrajectoryAction")
    FJTResult = type(FJT().action_result.result)
    FJTFeedback = type(FJT().action_feedback.feedback)
    Fingers = msg_class("kinova_msgs/SetFingersPositionAction")
    FingersResult = type(Fingers().action_result.result)
    FingersFeedback = type(Fingers().action_feedback.feedback)
    Stop = srv_class("kinova_msgs/Stop")
    Start = srv_class("kinova_msgs/Start")

    rospy.init_node("%s_driver" % robot)

    state = {
        "q": [math.radians(d) for d in HOME_DEG],
        "v": [0.0] * 6,
        "fingers_units": [0.0, 0.0, 0.0],
        "stopped": False,
        "active": None,  # dict(gh, points, names, t0, q0, abort_at, abort_text)
    }

    # --- joint state ---------------------------------------------------------------------
    js_pub = rospy.Publisher("~out/joint_state", JointState, queue_size=2)
    seq = [0]

    def publish_joint_state(_event):
        with lock:
            value = {}
            for i, n in enumerate(arm):
                value[n] = (state["q"][i], state["v"][i], 0.1 * (i + 1))
            for i, n in enumerate(fingers):
                value[n] = (state["fingers_units"][i] * FINGER_RAD_PER_UNIT, 0.0, 0.0)
            for n in tips:
                value[n] = (0.0, 0.0, 0.0)
        m = JointState()
        m.header.stamp = rospy.Time.from_sec(time.time())
        m.name = order
        m.position = [value[n][0] for n in order]
        m.velocity = [value[n][1] for n in order]
        m.effort = [value[n][2] for n in order]
        js_pub.publish(m)
        seq[0] += 1

    # --- trajectory action ---------------------------------------------------------------
    class Server(actionlib.ActionServer):
        dropped = False

        def internal_goal_callback(self, goal):
            if args.drop_first_goal and not Server.dropped:
                Server.dropped = True
                log("goal_dropped", id=goal.goal_id.id)
                return
            actionlib.ActionServer.internal_goal_callback(self, goal)

    def goal_cb(gh):
        goal = gh.get_goal()
        gid = gh.get_goal_id().id
        names = list(goal.trajectory.joint_names)
        points = goal.trajectory.points
        log("goal_received", id=gid, names=names,
            times=[p.time_from_start.to_sec() for p in points],
            positions=[list(p.positions) for p in points],
            velocities=[list(p.velocities) for p in points])
        if sorted(names) != sorted(arm):
            gh.set_rejected(text="Joints on incoming goal don't match our joints: got %s" % names)
            log("goal_rejected", id=gid)
            return
        for k, pt in enumerate(points):
            if len(pt.velocities) != len(names) or len(pt.positions) != len(names):
                gh.set_rejected(text="point %d lacks positions or velocities" % k)
                log("goal_rejected", id=gid)
                return
        if points and points[-1].time_from_start.to_sec() > 30.0:
            gh.set_rejected(text="trajectory lasts %.1f s, more than this driver's 30 s"
                            % points[-1].time_from_start.to_sec())
            log("goal_rejected", id=gid)
            return
        j2 = names.index(arm[1])
        abort_text = None
        for k, pt in enumerate(points):
            deg = math.degrees(pt.positions[j2])
            if not 47.0 <= deg <= 313.0:
                abort_text = "joint 2 would leave its 47..313 deg range at point %d (%.1f deg)" % (k, deg)
                break
        with lock:
            old = state["active"]
            if old is not None:
                old["gh"].set_canceled(text="preempted by a new goal")
                log("goal_preempted", id=old["gh"].get_goal_id().id)
            gh.set_accepted(text="accepted")
            state["active"] = dict(gh=gh, points=points, names=names, t0=time.time(),
                                   q0=list(state["q"]), abort_text=abort_text)
        log("goal_accepted", id=gid)

    def cancel_cb(gh):
        with lock:
            a = state["active"]
            if a is not None and a["gh"] == gh:
                state["active"] = None
                state["v"] = [0.0] * 6
                gh.set_canceled(text="canceled by a client")
                log("goal_canceled", id=gh.get_goal_id().id)

    server = Server("/%s/follow_joint_trajectory" % robot, FJT, goal_cb, cancel_cb, auto_start=False)
    rospy.Subscriber("/%s/follow_joint_trajectory/cancel" % robot, GoalID,
                     lambda m: log("cancel_received", id=m.id))

    def step(_event):
        # actionlib calls goal_cb and cancel_cb holding its server lock, and they take `lock`:
        # so actionlib is never called here while `lock` is held (lock-order inversion).
        act = None
        with lock:
            a = state["active"]
            if a is None or state["stopped"]:
                state["v"] = [0.0] * 6
                return
            t = time.time() - a["t0"]
            if a["abort_text"] is not None and t >= 0.2:
                r = FJTResult()
                r.error_code = -4  # PATH_TOLERANCE_VIOLATED
                r.error_string = a["abort_text"]
                act = ("abort", a["gh"], r)
                state["active"] = None
            else:
                idx = [a["names"].index(n) for n in arm]
                times = [pt.time_from_start.to_sec() for pt in a["points"]]
                targets = [[pt.positions[i] for i in idx] for pt in a["points"]]
                if t >= times[-1]:
                    state["q"] = list(targets[-1])
                    state["v"] = [0.0] * 6
                    r = FJTResult()
                    r.error_code = 0
                    act = ("succeed", a["gh"], r)
                    state["active"] = None
                else:
                    prev_t, prev_q = 0.0, a["q0"]
                    for k in range(len(times)):
                        if t < times[k]:
                            dt = times[k] - prev_t
                            s = (t - prev_t) / dt if dt > 0 else 1.0
                            state["q"] = [pq + s * (tq - pq) for pq, tq in zip(prev_q, targets[k])]
                            state["v"] = [(tq - pq) / dt if dt > 0 else 0.0
                                          for pq, tq in zip(prev_q, targets[k])]
                            break
                        prev_t, prev_q = times[k], targets[k]
                    fb = FJTFeedback()
                    fb.header.stamp = rospy.Time.from_sec(time.time())
                    fb.joint_names = list(arm)
                    fb.actual.positions = list(state["q"])
                    fb.desired.positions = list(state["q"])
                    fb.error.positions = [0.0] * 6
                    act = ("feedback", a["gh"], fb)
        kind, gh, m = act
        if kind == "abort":
            gh.set_aborted(result=m, text="path tolerance violated")
            log("goal_aborted", id=gh.get_goal_id().id)
        elif kind == "succeed":
            gh.set_succeeded(result=m, text="trajectory done")
            log("goal_succeeded", id=gh.get_goal_id().id)
        else:
            gh.publish_feedback(m)

    # --- fingers -------------------------------------------------------------------------
    def fingers_cb(goal):
        target = [goal.fingers.finger1, goal.fingers.finger2, goal.fingers.finger3]
        log("fingers_goal", target=target)
        with lock:
            start = list(state["fingers_units"])
        for k in range(1, 11):
            if fingers_server.is_preempt_requested():
                r = FingersResult()
                r.fingers.finger1, r.fingers.finger2, r.fingers.finger3 = state["fingers_units"]
                fingers_server.set_preempted(r)
                return
            with lock:
                state["fingers_units"] = [s + (g - s) * k / 10.0 for s, g in zip(start, target)]
            fb = FingersFeedback()
            fb.fingers.finger1, fb.fingers.finger2, fb.fingers.finger3 = state["fingers_units"]
            fingers_server.publish_feedback(fb)
            time.sleep(0.03)
        r = FingersResult()
        r.fingers.finger1, r.fingers.finger2, r.fingers.finger3 = state["fingers_units"]
        fingers_server.set_succeeded(r, text="fingers there")

    fingers_server = actionlib.SimpleActionServer(
        "/%s_driver/fingers_action/finger_positions" % robot, Fingers, execute_cb=fingers_cb,
        auto_start=False)

    # --- services ------------------------------------------------------------------------
    def on_stop(_req):
        with lock:
            state["stopped"] = True
            state["v"] = [0.0] * 6
        log("stop_service")
        return Stop._response_class(stop_result="Arm stopped")

    def on_start(_req):
        with lock:
            state["stopped"] = False
        log("start_service")
        return Start._response_class(start_result="Arm started")

    rospy.Service("~in/stop", Stop, on_stop)
    rospy.Service("~in/start", Start, on_start)

    # --- camera --------------------------------------------------------------------------
    if args.camera:
        W, H = 64, 48
        rgb = bytearray()
        for y in range(H):
            for x in range(W):
                rgb += bytes(((x * 4) % 256, (y * 5) % 256, (x + y) % 256))
        bgr = bytearray()
        for i in range(0, len(rgb), 3):
            bgr += bytes((rgb[i + 2], rgb[i + 1], rgb[i]))
        mono = bytes((x + 2 * y) % 256 for y in range(H) for x in range(W))
        pubs = {
            "rgb8": (rospy.Publisher("/camera/image_raw", Image, queue_size=2), bytes(rgb), 3),
            "bgr8": (rospy.Publisher("/camera/image_bgr", Image, queue_size=2), bytes(bgr), 3),
            "mono8": (rospy.Publisher("/camera/image_mono", Image, queue_size=2), mono, 1),
        }
        cpub = rospy.Publisher("/camera/image_raw/compressed", CompressedImage, queue_size=2)
        ipub = rospy.Publisher("/camera/camera_info", CameraInfo, queue_size=2)

        def publish_camera(_event):
            stamp = rospy.Time.from_sec(time.time())
            for enc, (pub, data, bpp) in pubs.items():
                m = Image()
                m.header.stamp = stamp
                m.header.frame_id = "camera_optical"
                m.width, m.height, m.encoding, m.step, m.data = W, H, enc, W * bpp, data
                pub.publish(m)
            c = CompressedImage()
            c.header.stamp = stamp
            c.header.frame_id = "camera_optical"
            c.format = "jpeg"
            c.data = b"\xff\xd8\xff\xe0fake-jpeg-body\xff\xd9"
            cpub.publish(c)
            i = CameraInfo()
            i.header.stamp = stamp
            i.header.frame_id = "camera_optical"
            i.width, i.height = 640, 480
            i.distortion_model = "plumb_bob"
            i.D = [0.1, -0.2, 0.001, 0.002, 0.0]
            i.K = [500.0, 0.0, 320.0, 0.0, 501.0, 240.0, 0.0, 0.0, 1.0]
            ipub.publish(i)

        rospy.Timer(rospy.Duration(0.1), publish_camera)

    server.start()
    fingers_server.start()
    rospy.Timer(rospy.Duration(args.period), publish_joint_state)
    rospy.Timer(rospy.Duration(0.02), step)
    log("ready", pid=os.getpid())
    print("READY", flush=True)
    rospy.spin()


if __name__ == "__main__":
    main()
