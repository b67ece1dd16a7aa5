#!/usr/bin/env bash
# Runs the ROS 1 suites: setup (packages, generated messages, md5 checks), then the fake Jaco2's
# own tests (test_fake_jaco2.py) and vlink against it (test_vlink_cell.py: the real binary,
# VLINK_BIN or target/release/vlink), each in a process of its own (rospy has one node a process)
# on a private roscore. Exits non-zero when any failed.
# Arguments: the modules or tests to run (e.g. test_vlink_cell.VlinkOnARosCell.test_01_...).
set -uo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
"$HERE/setup.sh" || exit 1
cd "$HERE"
if [ "$#" -eq 0 ]; then set -- test_fake_jaco2 test_vlink_cell; fi
status=0
for suite in "$@"; do
  /usr/bin/python3 -W ignore::ResourceWarning -m unittest -v "$suite" || status=1
done
exit "$status"
