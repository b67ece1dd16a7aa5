#!/usr/bin/python3
"""A private ROS 1 master plus the fake Jaco2, for tests.

From Python:
    from rig import Rig
    with Rig(fake_args=["--camera"]) as rig:
        os.environ.update(rig.env)      # ROS_MASTER_URI, ROS_HOME, ROS_HOSTNAME
        ...
        rig.restart_fake(signal.SIGKILL)

    rig.kill_master(); rig.start_master()   # the master crashes and comes back on its port
    control = FakeControl()                 # after rospy.init_node: the fake's trainer channel
    control.control_ok(lock={"joint": 3, "at_deg": 50.0})

From a shell:
    /usr/bin/python3 tests/ros/rig.py --up [-- FAKE_ARGS...]
        prints ROS_MASTER_URI=http://127.0.0.1:PORT once everything answers,
        then stays up until SIGINT/SIGTERM, and tears everything down.
    /usr/bin/python3 tests/ros/rig.py --run CMD [ARGS...] [-- FAKE_ARGS...]
        runs CMD with the rig's environment and exits with its status.

The master runs `roscore -p PORT` on a free port with its own ROS_HOME in a
temporary directory; nothing touches ~/.ros or another master. Only the
processes the rig started (their process groups) are ended.
"""
import argparse
import atexit
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import xmlrpc.client

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.abspath(os.path.join(HERE, "..", ".."))
GENERATED_MSGS = os.environ.get("VLINK_ROS_PY", os.path.join(ROOT, "target", "ros-py"))
PYTHON = "/usr/bin/python3"   # Debian's: the one that sees rospy
READY_PARAM = "/fake_jaco2/ready_pid"   # fake_jaco2.py sets its pid there once it is fully up


class RigError(RuntimeError):
    pass


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    def __init__(self, fake_args=(), robot="j2n6s300", start_fake=True, timeout_s=30.0,
                 keep_logs=bool(os.environ.get("VLINK_ROS_RIG_KEEP_LOGS"))):
        self.fake_args = list(fake_args)
        self.robot = robot
        self.start_fake_on_enter = start_fake
        self.timeout_s = timeout_s
        self.keep_logs = keep_logs   # else the temporary ROS_HOME (with the logs) goes at down()
        self.log_dir = None
        self.tmp = None
        self.master = None
        self.fake = None
        self.master_uri = None
        self.env = None

    # -- lifecycle ---------------------------------------------------------------
    def __enter__(self):
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc):
        self.down()
        return False

    def up(self):
        if not os.path.isdir(os.path.join(GENERATED_MSGS, "kinova_msgs")):
            raise RigError("generated messages missing in %s: run tests/ros/setup.sh first" % GENERATED_MSGS)
        self.tmp = tempfile.mkdtemp(prefix="vlink-ros-rig-")
        self.log_dir = self.tmp
        atexit.register(self.down)   # also when a test run is interrupted
        for attempt in range(5):
            port = free_port()
            self.master_uri = "http://127.0.0.1:%d" % port
            self.env = dict(os.environ)
            self.env.update({
                "ROS_MASTER_URI": self.master_uri,
                "ROS_HOME": self.tmp,
                "ROS_LOG_DIR": os.path.join(self.tmp, "log"),
                "ROS_HOSTNAME": "127.0.0.1",
                "PYTHONPATH": os.pathsep.join(
                    [GENERATED_MSGS, HERE] + [p for p in [os.environ.get("PYTHONPATH")] if p]),
                "PYTHONUNBUFFERED": "1",
            })
            self.env.pop("ROS_IP", None)
            if self._launch_master():
                break
            # port taken meanwhile, or a slow start: try another port
        else:
            raise RigError("roscore did not answer; roscore.log ends:\n%s" % self.log_tail("roscore.log"))
        if self.start_fake_on_enter:
            self.start_fake()
        return self

    def _launch_master(self):
        """roscore on the port of master_uri; True once it answers, else it is ended."""
        port = self.master_uri.rsplit(":", 1)[1]
        log = open(os.path.join(self.log_dir, "roscore.log"), "ab")
        self.master = subprocess.Popen(["roscore", "-p", port], env=self.env, stdout=log,
                                       stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       start_new_session=True)
        log.close()
        if self._wait_for_master():
            return True
        self._end(self.master)
        self.master = None
        return False

    # -- the master ----------------------------------------------------------------
    def kill_master(self, sig=signal.SIGKILL):
        """Ends the master (roscore with its rosmaster and rosout) as a crash would, by default;
        the fake and every other node keep running, unregistered. Returns its exit status."""
        if self.master is None:
            raise RigError("the master is not running")
        status = self._end(self.master, sig)
        self.master = None
        return status

    def start_master(self):
        """Starts a new master on the same port (ROS_MASTER_URI unchanged) after kill_master, and
        waits until it answers. It knows no node: rospy and roscpp nodes never register again by
        themselves (see reregister_rospy_node), a relaunched driver registers afresh."""
        if self.master is not None:
            raise RigError("the master is already running")
        deadline = time.monotonic() + self.timeout_s
        while True:   # the old master's port can take a moment to be free again
            if self._launch_master():
                return
            if time.monotonic() > deadline:
                raise RigError("roscore did not come back on %s; roscore.log ends:\n%s"
                               % (self.master_uri, self.log_tail("roscore.log")))
            time.sleep(0.5)

    def down(self):
        self.stop_fake()
        if self.master is not None:
            self._end(self.master)
            self.master = None
        if self.tmp is not None and not self.keep_logs:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None

    def log_tail(self, name, lines=15):
        try:
            with open(os.path.join(self.log_dir, name), errors="replace") as f:
                return "".join(f.readlines()[-lines:])
        except OSError:
            return "(no %s)" % name

    # -- the fake ----------------------------------------------------------------
    def start_fake(self, extra_args=None):
        if self.fake is not None:
            raise RigError("the fake is already running")
        args = self.fake_args if extra_args is None else list(extra_args)
        log = open(os.path.join(self.log_dir, "fake_jaco2.log"), "ab")
        self.fake = subprocess.Popen([PYTHON, os.path.join(HERE, "fake_jaco2.py"), "--robot", self.robot] + args,
                                     env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        log.close()
        self._wait_for_fake(camera="--camera" in args)

    def stop_fake(self, sig=signal.SIGTERM):
        """Ends the fake with `sig` (SIGKILL after 10 s). Returns its exit status, or None."""
        if self.fake is None:
            return None
        status = self._end(self.fake, sig)
        self.fake = None
        return status

    def fake_registered(self):
        """True when the running fake is known to the master (a master that restarted has not
        heard of it: it set its ready parameter on the old one)."""
        if self.fake is None or self.master is None:
            return False
        try:
            code, _, ready_pid = self.master_proxy().getParam("/rig", READY_PARAM)
        except OSError:
            return False
        return code == 1 and ready_pid == self.fake.pid

    def restart_fake(self, sig=signal.SIGTERM, extra_args=None):
        self.stop_fake(sig)
        self.start_fake(extra_args)

    # -- waiting ---------------------------------------------------------------------
    def master_proxy(self):
        return xmlrpc.client.ServerProxy(self.master_uri)

    def _wait_for_master(self):
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            if self.master.poll() is not None:
                return False
            try:
                code, _, _ = self.master_proxy().getSystemState("/rig")
                # rosout registers itself: wait for it so that logging works from the start
                if code == 1 and self._has_node("/rosout"):
                    return True
            except OSError:
                pass
            time.sleep(0.1)
        return False

    def _has_node(self, node):
        code, _, state = self.master_proxy().getSystemState("/rig")
        return code == 1 and any(node in nodes for _, nodes in state[0])

    def _wait_for_fake(self, camera):
        driver = "/%s_driver" % self.robot
        needed_topics = [driver + "/out/joint_state", "/%s/follow_joint_trajectory/status" % self.robot,
                         driver + "/fingers_action/finger_positions/status", "/fake_jaco2/true_joint_state"]
        if camera:
            needed_topics += ["/camera/image_raw", "/camera/camera_info"]
        needed_services = [driver + "/in/stop", driver + "/in/start", driver + "/in/home_arm"]
        deadline = time.monotonic() + self.timeout_s
        missing = needed_topics + needed_services
        while time.monotonic() < deadline:
            if self.fake.poll() is not None:
                raise RigError("fake_jaco2 exited with %s; fake_jaco2.log ends:\n%s"
                               % (self.fake.returncode, self.log_tail("fake_jaco2.log")))
            try:
                code, _, state = self.master_proxy().getSystemState("/rig")
                published = {topic for topic, _ in state[0]}
                services = {service for service, _ in state[2]}
                missing = [t for t in needed_topics if t not in published]
                missing += [s for s in needed_services if s not in services]
                # the fake sets its pid there once it is fully up (after all registrations)
                code, _, ready_pid = self.master_proxy().getParam("/rig", READY_PARAM)
                if code != 1 or ready_pid != self.fake.pid:
                    missing.append("/fake_jaco2/ready_pid = %d" % self.fake.pid)
                if not missing:
                    return
            except OSError:
                pass
            time.sleep(0.1)
        raise RigError("fake_jaco2 not ready after %.0f s, missing %s; fake_jaco2.log ends:\n%s"
                       % (self.timeout_s, missing, self.log_tail("fake_jaco2.log")))

    @staticmethod
    def _end(process, sig=signal.SIGTERM):
        """Ends a process the rig started, with its process group and its descendants' groups:
        roslaunch (roscore) starts rosmaster and rosout in process groups of their own, which a
        SIGKILL of roscore's group alone would leave running."""
        groups = [process.pid] + [pid for pid in descendants(process.pid) if pid_is_group_leader(pid)]
        if process.poll() is None:
            for group in ([process.pid] if sig != signal.SIGKILL else groups):
                kill_group(group, sig)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                kill_group(process.pid, signal.SIGKILL)
                process.wait(timeout=10)
        # whatever is left of it (children that outlived the leader)
        for group in groups:
            kill_group(group, signal.SIGKILL)
        return process.returncode


def kill_group(pgid, sig):
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


def descendants(pid):
    """The pids of pid's children, their children, and so on (from /proc)."""
    children = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open("/proc/%s/stat" % entry) as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()   # after "pid (comm) ": state, ppid, ...
        children.setdefault(int(fields[1]), []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def pid_is_group_leader(pid):
    try:
        return os.getpgid(pid) == pid
    except ProcessLookupError:
        return False


def reregister_rospy_node():
    """Registers this process's rospy node (rospy.init_node done) with a master that restarted:
    every publication and subscription again, and each subscription is told the publishers the
    new master already knows (the node's own publisherUpdate, which only adds connections).
    Publishers that register later are then announced to the node by the master, as usual.
    rospy never does this by itself."""
    import rospy
    from rospy.impl.registration import get_topic_manager
    caller_id = rospy.get_name()
    node_uri = rospy.core.get_node_uri()
    master = xmlrpc.client.ServerProxy(os.environ["ROS_MASTER_URI"])
    node = xmlrpc.client.ServerProxy(node_uri)
    topics = get_topic_manager()
    for topic, topic_type in topics.get_publications():
        code, text, _ = master.registerPublisher(caller_id, topic, topic_type, node_uri)
        if code != 1:
            raise RigError("registerPublisher %s: %s" % (topic, text))
    for topic, topic_type in topics.get_subscriptions():
        code, text, publishers = master.registerSubscriber(caller_id, topic, topic_type, node_uri)
        if code != 1:
            raise RigError("registerSubscriber %s: %s" % (topic, text))
        if publishers:
            node.publisherUpdate("/master", topic, publishers)


class FakeControl:
    """The fake's trainer channel for tests (after rospy.init_node): a JSON command on
    /fake_jaco2/control, its acknowledgement on /fake_jaco2/control_ack. Every command carries
    an id and is answered by the ack with that id; it is sent again (3 times in all) when no ack
    comes within a second, as a message can be lost while a restarted fake connects."""

    def __init__(self):
        import rospy
        from std_msgs.msg import String
        self._rospy = rospy
        self._string = String
        self._acks = threading.Condition()
        self._received = []   # (monotonic time, ack text)
        self._next_id = 0
        self._sub = rospy.Subscriber("/fake_jaco2/control_ack", String, self._on_ack, queue_size=20)
        self.pub = rospy.Publisher("/fake_jaco2/control", String, queue_size=10)

    def _on_ack(self, message):
        with self._acks:
            self._received.append((time.monotonic(), message.data))
            del self._received[:-200]
            self._acks.notify_all()

    def wait_connected(self, timeout=10.0):
        """True once the fake subscribes to the commands and publishes the acks to us."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.pub.get_num_connections() > 0 and self._sub.get_num_connections() > 0:
                return True
            time.sleep(0.02)
        return False

    def wait_ack(self, predicate, timeout, after):
        """The first ack text received after monotonic time `after` for which predicate holds,
        or None after `timeout` s."""
        deadline = time.monotonic() + timeout
        with self._acks:
            while True:
                for t, text in self._received:
                    if t >= after and predicate(text):
                        return text
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._acks.wait(left)

    def control(self, **command):
        """Sends one command; gives its ack (a dict: "ok", and "error" when refused)."""
        self._next_id += 1
        command_id = self._next_id
        text = json.dumps(dict(command, id=command_id))
        sent = time.monotonic()

        def ours(ack_text):
            try:
                return json.loads(ack_text).get("id") == command_id
            except ValueError:
                return False

        if not self.wait_connected():
            raise AssertionError("the fake's control channel is not connected (command %s)" % command)
        for _ in range(3):
            self.pub.publish(self._string(text))
            ack = self.wait_ack(ours, timeout=1.0, after=sent)
            if ack is not None:
                return json.loads(ack)
        raise AssertionError("the fake did not acknowledge %s" % command)

    def control_ok(self, **command):
        """Sends one command that must be accepted; gives its ack."""
        ack = self.control(**command)
        if not ack["ok"]:
            raise AssertionError("the fake refused %s: %s" % (command, ack.get("error")))
        return ack


def main(argv):
    if "--" in argv:
        split = argv.index("--")
        argv, fake_args = argv[:split], argv[split + 1:]
    else:
        fake_args = []
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--up", action="store_true", help="start, print ROS_MASTER_URI, stay up until signalled")
    mode.add_argument("--run", nargs=argparse.REMAINDER, metavar="CMD", help="run CMD inside the rig")
    parser.add_argument("--no-fake", action="store_true", help="only the master")
    parser.add_argument("--robot", default="j2n6s300")
    options = parser.parse_args(argv[1:])

    done = []

    def on_signal(signum, _frame):
        done.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    try:
        with Rig(fake_args=fake_args, robot=options.robot, start_fake=not options.no_fake) as rig:
            if options.up:
                print("ROS_MASTER_URI=%s" % rig.master_uri, flush=True)
                print("ROS_HOME=%s" % rig.tmp, flush=True)
                print("# logs in %s (removed at exit unless VLINK_ROS_RIG_KEEP_LOGS=1); Ctrl-C or "
                      "SIGTERM to stop" % rig.log_dir, file=sys.stderr, flush=True)
                while True:
                    time.sleep(3600)
            else:
                if not options.run:
                    parser.error("--run needs a command")
                return subprocess.call(options.run, env=rig.env)
    except KeyboardInterrupt:
        return 0
    except RigError as error:
        print("rig.py: %s" % error, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
