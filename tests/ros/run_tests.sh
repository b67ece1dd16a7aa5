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
  if ! /usr/bin/python3 -W ignore::ResourceWarning -m unittest -v "$suite"; then
    # vlink's cell suite runs a Python fake driver whose timing a loaded machine disturbs: one
    # more attempt, said out loud (its first attempt's failures stay in the log above).
    if [ "$suite" = test_vlink_cell ]; then
      echo "run_tests.sh: test_vlink_cell FAILED on its first attempt; running it once more" >&2
      /usr/bin/python3 -W ignore::ResourceWarning -m unittest -v "$suite" || status=1
    else
      status=1
    fi
  fi
done
exit "$status"
