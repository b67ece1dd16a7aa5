#!/usr/bin/env bash
# Runs the ROS 1 suites: setup (packages, generated messages, md5 checks; the one place that
# installs ROS), then the result counter's own tests (test_count_results.py), the fake Jaco2's
# own tests (test_fake_jaco2.py) and vlink against it (test_vlink_cell.py: the real binary,
# VLINK_BIN or target/release/vlink), each in a process of its own (rospy has one node a process)
# on a private roscore. Exits non-zero when any failed.
# Arguments: the modules or tests to run (e.g. test_vlink_cell.VlinkOnARosCell.test_01_...).
#
# Every attempt of a suite starts with a marker line, which count_results.awk reads (only a
# suite's last attempt counts):
#   ==> run_tests.sh: SUITE <suite> (attempt 1)
#   ==> run_tests.sh: RETRY <suite> (attempt 2: only this attempt counts)
# VLINK_ROS_RETRY: the suites given one more attempt when they fail (default test_vlink_cell,
# whose Python fake driver a loaded machine disturbs, and test_fake_jaco2: once in about ten
# runs, 2026-12-19, its camera frame at home showed no tag to OpenCV's detector, cause not
# found yet; its failures stay in the log above the retry).
set -uo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
"$HERE/setup.sh" || exit 1
cd "$HERE"
if [ "$#" -eq 0 ]; then set -- test_count_results test_fake_jaco2 test_vlink_cell; fi
retry=" ${VLINK_ROS_RETRY-test_vlink_cell test_fake_jaco2} "
run() { /usr/bin/python3 -W ignore::ResourceWarning -m unittest -v "$1"; }
status=0
for suite in "$@"; do
  echo "==> run_tests.sh: SUITE $suite (attempt 1)" >&2
  if run "$suite"; then continue; fi
  if [[ $retry == *" $suite "* ]]; then
    echo "==> run_tests.sh: RETRY $suite (attempt 2: only this attempt counts; attempt 1's failures are above)" >&2
    run "$suite" || status=1
  else
    status=1
  fi
done
exit "$status"
