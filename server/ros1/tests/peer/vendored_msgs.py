"""Python classes for the ROS 1 definitions vendored in assets/ros, for the test peer.

Debian packages neither control_msgs nor kinova_msgs, so their classes are generated here at run
time: each .action file is expanded into its seven messages exactly as catkin's genaction does,
genmsg parses and resolves them against the vendored std/actionlib/trajectory definitions, and
genpy builds the classes from the resolved text (genpy.dynamic, the path rosbag uses). The md5
sums therefore come from ROS 1's own tools, independently of roslibrust's code generator.

Run directly, it prints `type md5` for the types the Rust crate checks.
"""

import os
import sys
import tempfile

import genmsg
import genmsg.msg_loader
import genpy.dynamic
from genmsg.gentools import compute_full_text, compute_md5

ASSETS = os.path.abspath(
    os.path.join(os.path.dirname(__file__), "..", "..", "..", "..", "assets", "ros")
)

_CTX = None
_SEARCH = None
_CACHE = {}


def _expand_action(package, name, text, out_dir):
    """Writes the seven messages of NAME.action as genaction.py does."""
    parts = [[]]
    for line in text.split("\n"):
        if line.strip().startswith("---"):
            parts.append([])
        else:
            parts[-1].append(line)
    if len(parts) != 3:
        raise ValueError("%s/%s.action: expected two '---' separators" % (package, name))
    goal, result, feedback = ("\n".join(p) for p in parts)
    files = {
        name + "Goal": goal,
        name + "Result": result,
        name + "Feedback": feedback,
        name + "ActionGoal": "Header header\nactionlib_msgs/GoalID goal_id\n%sGoal goal\n" % name,
        name + "ActionResult": "Header header\nactionlib_msgs/GoalStatus status\n%sResult result\n" % name,
        name + "ActionFeedback": "Header header\nactionlib_msgs/GoalStatus status\n%sFeedback feedback\n" % name,
        name + "Action": "%sActionGoal action_goal\n%sActionResult action_result\n%sActionFeedback action_feedback\n"
        % (name, name, name),
    }
    for msg, body in files.items():
        with open(os.path.join(out_dir, msg + ".msg"), "w") as f:
            f.write(body)


def _context():
    global _CTX, _SEARCH
    if _CTX is None:
        expanded = tempfile.mkdtemp(prefix="vlink_ros1_actions_")
        search = {}
        for package in sorted(os.listdir(ASSETS)):
            root = os.path.join(ASSETS, package)
            if not os.path.isdir(root):
                continue
            dirs = []
            if os.path.isdir(os.path.join(root, "msg")):
                dirs.append(os.path.join(root, "msg"))
            action_dir = os.path.join(root, "action")
            if os.path.isdir(action_dir):
                out = os.path.join(expanded, package)
                os.makedirs(out)
                for fname in sorted(os.listdir(action_dir)):
                    if fname.endswith(".action"):
                        with open(os.path.join(action_dir, fname)) as f:
                            _expand_action(package, fname[: -len(".action")], f.read(), out)
                dirs.append(out)
            search[package] = dirs
        _CTX = genmsg.MsgContext.create_default()
        _SEARCH = search
    return _CTX, _SEARCH


def msg_class(full_type):
    """The genpy class of message type 'pkg/Name' (from assets/ros)."""
    if full_type not in _CACHE:
        ctx, search = _context()
        spec = genmsg.msg_loader.load_msg_by_type(ctx, full_type, search)
        genmsg.msg_loader.load_depends(ctx, spec, search)
        classes = genpy.dynamic.generate_dynamic(full_type, compute_full_text(ctx, spec))
        _CACHE[full_type] = classes[full_type]
    return _CACHE[full_type]


def srv_class(full_type):
    """A rospy service class for service type 'pkg/Name' (from assets/ros/pkg/srv/Name.srv)."""
    if full_type not in _CACHE:
        package, name = full_type.split("/")
        path = os.path.join(ASSETS, package, "srv", name + ".srv")
        with open(path) as f:
            request_text, response_text = f.read().split("---", 1)
        ctx, search = _context()
        spec = genmsg.msg_loader.load_srv_from_string(ctx, request_text + "---" + response_text, full_type)
        genmsg.msg_loader.load_depends(ctx, spec, search)
        md5 = compute_md5(ctx, spec)
        request = genpy.dynamic.generate_dynamic(full_type + "Request", request_text)[full_type + "Request"]
        response = genpy.dynamic.generate_dynamic(full_type + "Response", response_text)[full_type + "Response"]
        # rospy reads these four attributes of a service class (the shape gensrv_py generates).
        service = type(name, (object,), {
            "_type": full_type,
            "_md5sum": md5,
            "_request_class": request,
            "_response_class": response,
        })
        request._service_class = service
        response._service_class = service
        _CACHE[full_type] = service
    return _CACHE[full_type]


if __name__ == "__main__":
    for t in sys.argv[1:]:
        if t.endswith("/Stop") or t.endswith("/Start") or t.endswith("/HomeArm"):
            print(t, srv_class(t)._md5sum)
        else:
            print(t, msg_class(t)._md5sum)
