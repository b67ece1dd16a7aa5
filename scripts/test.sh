#!/usr/bin/env bash
# Runs every test. Installs what it needs first (see scripts/lib.sh). Formatting and lints are
# part of the suite: a change that is not rustfmt-clean or that clippy warns about fails it.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
setup
ensure_rust_components
say "cargo fmt --check"
cargo fmt --all -- --check
say "cargo clippy (warnings are errors)"
cargo clippy --release --locked --workspace --all-targets -- -D warnings
ensure_chromium
say "cargo test"
log="$(mktemp)"
weblog="$(mktemp)"
rosl="$(mktemp)"
mcapl="$(mktemp)"
trap 'rm -f "$log" "$weblog" "$rosl" "$mcapl"' EXIT
set +e
cargo test --release --locked --workspace --no-fail-fast 2>&1 | tee "$log"
status="${PIPESTATUS[0]}"
# The browser tests drive the binary cargo test just built; screenshots go to test-artifacts/web/.
say "browser tests (node --test tests/web, Chromium headless)"
node --test --test-reporter=spec --test-concurrency=1 tests/web/*.test.mjs 2>&1 | tee "$weblog"
webstatus="${PIPESTATUS[0]}"
# The ROS 1 cell: run_tests.sh sets ROS 1 up (tests/ros/setup.sh installs Debian's ROS when it
# is missing: a failure there is a failed test, not the end of the run), then runs the result
# counter's tests, the fake Jaco2 driver's own tests and vlink against it (real roscore).
say "ROS 1 tests (tests/ros: setup, a real roscore, the fake Jaco2 driver, the real binary)"
VLINK_BIN="$PWD/target/release/vlink" bash tests/ros/run_tests.sh 2>&1 | tee "$rosl"
rosstatus="${PIPESTATUS[0]}"
# A recovery's MCAP recording from the same binary, read by Python's own MCAP reader.
say "MCAP recordings (tests/recordings: Python's MCAP reader on the real server's recording)"
ensure_mcap_python
VLINK_BIN="$PWD/target/release/vlink" "$MCAP_PYTHON" -m unittest -v tests/recordings/test_mcap_recording.py 2>&1 | tee "$mcapl"
mcapstatus="${PIPESTATUS[0]}"
read -r mcap_p mcap_f < <(awk -v status="$mcapstatus" '/ \.\.\. ok$/ { p++ } / \.\.\. (FAIL|ERROR)$/ { f++ }
  END { if (status != 0 && f == 0) f = 1; print p + 0, f + 0 }' "$mcapl")
# The API fuzzer against the same binary: one test, passed or failed.
say "API fuzzing (scripts/api-fuzz.sh: schemathesis against the real binary)"
bash scripts/api-fuzz.sh target/release/vlink
fuzzstatus=$?
fuzz_p=$(( fuzzstatus == 0 ? 1 : 0 ))
fuzz_f=$(( fuzzstatus == 0 ? 0 : 1 ))
set -e
# What failed, and why, just above the closing lines: CI shows the end of the output, and the
# suites print their failures far above it (each failure's first 40 lines, at most 200 in all).
# Only the suites that failed (a ROS suite that passed on its retry printed its first failures).
{
  [ "$status" -eq 0 ] || awk '/^---- .* stdout ----$/ { n = 40 } n > 0 { print; n-- }' "$log"
  [ "$webstatus" -eq 0 ] || awk '/failing tests:/ { on = 1 } on' "$weblog"
  [ "$rosstatus" -eq 0 ] || awk '/^(FAIL|ERROR): / { n = 40 } n > 0 { print; n-- }' "$rosl"
  [ "$mcapstatus" -eq 0 ] || awk '/^(FAIL|ERROR): / { n = 40 } n > 0 { print; n-- }' "$mcapl"
} | grep -v -E '^ +at ' | head -n 200 | sed 's/^/[failed] /' >&2 || true
# One closing line over every suite, in the plain form CI reads.
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "cargo: %d passed, %d failed\n", p, f }' "$log" >&2
awk 'NF == 3 && $2 == "pass" { p += $3 } NF == 3 && $2 == "fail" { f += $3 }
     END { printf "browser: %d passed, %d failed\n", p, f }' "$weblog" >&2
# unittest's verbose lines of each suite's last attempt (a retried suite counts once), and at
# least one failure when the runner failed (see tests/ros/count_results.awk).
read -r ros_p ros_f < <(awk -v status="$rosstatus" -f tests/ros/count_results.awk "$rosl" || echo 0 1)
printf 'ros: %d passed, %d failed\n' "$ros_p" "$ros_f" >&2
printf 'mcap recordings: %d passed, %d failed\n' "$mcap_p" "$mcap_f" >&2
printf 'api fuzzing: %d passed, %d failed\n' "$fuzz_p" "$fuzz_f" >&2
awk -v out="$weblog" -v fp="$(( fuzz_p + mcap_p ))" -v ff="$(( fuzz_f + mcap_f ))" -v rp="$ros_p" -v rf="$ros_f" '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { while ((getline line < out) > 0) { n = split(line, w, " "); if (n == 3 && w[2] == "pass") p += w[3]; if (n == 3 && w[2] == "fail") f += w[3] }
           printf "tests: %d passed, %d failed\n", p + fp + rp, f + ff + rf }' "$log"
if [ "$status" -ne 0 ]; then exit "$status"; fi
if [ "$webstatus" -ne 0 ]; then exit "$webstatus"; fi
if [ "$rosstatus" -ne 0 ]; then exit "$rosstatus"; fi
if [ "$mcapstatus" -ne 0 ]; then exit "$mcapstatus"; fi
exit "$fuzzstatus"
