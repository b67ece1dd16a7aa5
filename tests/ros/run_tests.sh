#!/usr/bin/env bash
# Runs the ROS 1 suites: setup (packages, generated messages, md5 checks), then the fake Jaco2's
# own tests (test_fake_jaco2.py) and vlink against it (test_vlink_cell.py: the real binary,
# VLINK_BIN or target/release/vlink), each on a private roscore. Exits non-zero on any failure.
# Extra arguments go to unittest (e.g. test_vlink_cell.VlinkOnARosCell.test_01_...).
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
"$HERE/setup.sh"
cd "$HERE"
if [ "$#" -eq 0 ]; then set -- test_fake_jaco2 test_vlink_cell; fi
exec /usr/bin/python3 -W ignore::ResourceWarning -m unittest -v "$@"
