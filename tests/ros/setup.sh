#!/usr/bin/env bash
# Sets up the ROS 1 test rig (idempotent; safe to run again and again).
#  1. installs the Debian packages the rig needs when they are missing;
#  2. generates Python classes for control_msgs and kinova_msgs from assets/ros/
#     (Debian packages neither) into target/ros-py/ (outside git; override with
#     VLINK_ROS_PY), with genpy, actions first expanded by expand_actions.py;
#  3. checks md5 sums: ROS 1's FollowJointTrajectoryGoal/ActionGoal, and that the
#     vendored std/sensor/trajectory/actionlib definitions match Debian's classes.
# Fails loudly (non-zero, message on stderr) on any mismatch.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
ASSETS=$ROOT/assets/ros
OUT=${VLINK_ROS_PY:-$ROOT/target/ros-py}
PY=/usr/bin/python3          # Debian's python: the only one that sees rospy
GENPY=/usr/lib/genpy

die() { echo "setup.sh: ERROR: $*" >&2; exit 1; }

# ---- 1. Debian packages ---------------------------------------------------
APT_PACKAGES=(ros-core python3-rospy python3-actionlib python3-genpy python3-genmsg
              python3-opencv python3-numpy
              python3-std-msgs python3-geometry-msgs python3-sensor-msgs
              python3-actionlib-msgs python3-trajectory-msgs)
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing+=("$p")
done
if ((${#missing[@]})); then
    echo "setup.sh: installing ${missing[*]}"
    SUDO=""
    [[ $(id -u) -eq 0 ]] || SUDO=sudo
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get install -y --no-install-recommends "${missing[@]}" \
        || { $SUDO apt-get update && $SUDO apt-get install -y --no-install-recommends "${missing[@]}"; } \
        || die "could not install ${missing[*]}"
fi
[[ -x /usr/bin/roscore ]] || die "roscore missing after installing ros-core"
[[ -f $GENPY/genmsg_py.py && -f $GENPY/gensrv_py.py ]] || die "genpy scripts missing in $GENPY"

# ---- 2. message generation ------------------------------------------------
# Inputs: the vendored definitions and the scripts that turn them into code.
inputs_hash=$(cd "$ROOT" && find assets/ros -type f \( -name '*.msg' -o -name '*.srv' -o -name '*.action' \) -print0 \
    | sort -z | xargs -0 sha256sum | cat - "$HERE/setup.sh" "$HERE/expand_actions.py" | sha256sum | cut -d' ' -f1)
stamp=$OUT/.inputs-sha256
if [[ -f $stamp && $(cat "$stamp") == "$inputs_hash" ]]; then
    echo "setup.sh: $OUT is up to date"
else
    work=$(mktemp -d "${OUT%/*}/.ros-py.XXXXXX" 2>/dev/null || { mkdir -p "${OUT%/*}"; mktemp -d "${OUT%/*}/.ros-py.XXXXXX"; })
    trap 'rm -rf "$work"' EXIT
    expanded=$work/_expanded
    includes=()
    for pkg_dir in "$ASSETS"/*/; do
        pkg=$(basename "$pkg_dir")
        [[ -d $pkg_dir/msg ]] && includes+=("-I$pkg:$pkg_dir/msg")
        [[ -d $pkg_dir/action ]] && includes+=("-I$pkg:$expanded/$pkg/msg")
    done
    for pkg in control_msgs kinova_msgs; do
        src=$ASSETS/$pkg
        [[ -d $src ]] || die "$src missing"
        msgs=()
        if [[ -d $src/action ]]; then
            mapfile -t actions < <(ls "$src"/action/*.action)
            mapfile -t generated < <($PY "$HERE/expand_actions.py" "$expanded/$pkg/msg" "${actions[@]}")
            msgs+=("${generated[@]}")
        fi
        [[ -d $src/msg ]] && msgs+=("$src"/msg/*.msg)
        $PY $GENPY/genmsg_py.py -p "$pkg" -o "$work/$pkg/msg" "${includes[@]}" "${msgs[@]}" \
            || die "genmsg_py failed for $pkg"
        $PY $GENPY/genmsg_py.py --initpy -p "$pkg" -o "$work/$pkg/msg" || die "initpy failed for $pkg/msg"
        if [[ -d $src/srv ]]; then
            $PY $GENPY/gensrv_py.py -p "$pkg" -o "$work/$pkg/srv" "${includes[@]}" "$src"/srv/*.srv \
                || die "gensrv_py failed for $pkg"
            $PY $GENPY/gensrv_py.py --initpy -p "$pkg" -o "$work/$pkg/srv" || die "initpy failed for $pkg/srv"
        fi
        : > "$work/$pkg/__init__.py"
    done
    rm -rf "$expanded"
    echo "$inputs_hash" > "$work/.inputs-sha256"
    rm -rf "$OUT"
    mv "$work" "$OUT"
    trap - EXIT
    echo "setup.sh: generated control_msgs, kinova_msgs into $OUT"
fi

# ---- 3. md5 checks --------------------------------------------------------
PYTHONPATH="$OUT${PYTHONPATH:+:$PYTHONPATH}" $PY - "$ASSETS" <<'PYEOF' || die "md5 check failed (see above)"
import importlib, sys
import genmsg, genmsg.msg_loader

assets = sys.argv[1]
failures = []

# ROS 1's values (ROS 2's control_msgs differ): both ends of a ROS 1 link must agree.
expected = {
    "control_msgs/FollowJointTrajectoryGoal": "69636787b6ecbde4d61d711979bc7ecb",
    "control_msgs/FollowJointTrajectoryActionGoal": "cff5c1d533bf2f82dd0138d57f4304bb",
}
def load(type_name):
    pkg, name = type_name.split("/")
    return getattr(importlib.import_module(pkg + ".msg"), name)
for type_name, md5 in expected.items():
    got = load(type_name)._md5sum
    if got != md5:
        failures.append("%s: generated md5 %s, ROS 1's is %s" % (type_name, got, md5))

# The vendored copies of Debian's packages must give Debian's md5 sums, or the
# Rust side (generated from assets/ros) and rospy would not talk.
import os
search = {}
for pkg in os.listdir(assets):
    d = os.path.join(assets, pkg, "msg")
    if os.path.isdir(d):
        search[pkg] = [d]
ctx = genmsg.msg_loader.MsgContext.create_default()
for type_name in ["std_msgs/String", "std_msgs/Header", "sensor_msgs/JointState",
                  "sensor_msgs/Image", "sensor_msgs/CameraInfo",
                  "trajectory_msgs/JointTrajectory", "actionlib_msgs/GoalStatusArray",
                  "actionlib_msgs/GoalID"]:
    spec = genmsg.msg_loader.load_msg_by_type(ctx, type_name, search)
    genmsg.msg_loader.load_depends(ctx, spec, search)
    vendored = genmsg.compute_md5(ctx, spec)
    debian = load(type_name)._md5sum
    if vendored != debian:
        failures.append("%s: assets/ros gives %s, Debian's class %s" % (type_name, vendored, debian))

for f in failures:
    print("md5 MISMATCH: " + f, file=sys.stderr)
if failures:
    sys.exit(1)
print("setup.sh: md5 ok (FollowJointTrajectoryGoal %s, ActionGoal %s; vendored std/sensor/"
      "trajectory/actionlib definitions = Debian's)"
      % (expected["control_msgs/FollowJointTrajectoryGoal"],
         expected["control_msgs/FollowJointTrajectoryActionGoal"]))
PYEOF
