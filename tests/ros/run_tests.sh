#!/usr/bin/env bash
# Runs the ROS 1 rig's own tests: setup (packages, generated messages, md5 checks),
# then test_fake_jaco2.py against a private roscore. Exits non-zero on any failure.
# Extra arguments go to unittest (e.g. FakeJaco2Test.test_cancel_stops_the_arm).
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
"$HERE/setup.sh"
exec /usr/bin/python3 "$HERE/test_fake_jaco2.py" "$@"
