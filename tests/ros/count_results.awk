# Counts the ROS suites' results in tests/ros/run_tests.sh's log (what scripts/test.sh reads).
#
#   awk -v status=RUNNER_EXIT_STATUS -f tests/ros/count_results.awk LOG   ->   "PASSED FAILED"
#
# run_tests.sh starts every attempt of a suite with a marker line:
#   ==> run_tests.sh: SUITE <module> (attempt 1)
#   ==> run_tests.sh: RETRY <module> (attempt 2: only this attempt counts)
# Only each suite's last attempt counts. Within an attempt, unittest's verbose status lines:
#   "<test> ... ok" (or "... expected failure")                 one passed
#   "<test> ... FAIL", "... ERROR", "... unexpected success"    one failed (a failed subtest has
#                                                               a line of its own)
# A status also counts alone on a line after a test's line that was left open (" ... " and
# no status at its end: the test, or a library's logger, printed something in between). An attempt's failures are at least its
# summary's `FAILED (failures=F, errors=E)`; an attempt without unittest's `Ran N tests` line
# crashed and counts one failure when nothing else failed. Finally: a runner that exited
# non-zero, or a log with no result at all, counts at least one failure.

function begin_attempt(name) {
    if (!(name in seen)) { seen[name] = 1; order[++n_suites] = name }
    current = name
    pass[name] = 0; fail[name] = 0; summary[name] = 0; ran[name] = 0
    open_line = 0
}

function passed() { if (current == "") begin_attempt("(no marker)"); pass[current]++; open_line = 0 }
function failed() { if (current == "") begin_attempt("(no marker)"); fail[current]++; open_line = 0 }

BEGIN { current = ""; n_suites = 0; open_line = 0 }

# Anywhere in a line: a suite that died mid-line leaves the next marker on its open line.
match($0, /==> run_tests\.sh: (SUITE|RETRY) [^ ]+/) {
    split(substr($0, RSTART, RLENGTH), w, " ")
    begin_attempt(w[4])
    next
}

/ \.\.\. (ok|expected failure)$/ { passed(); next }
/ \.\.\. (FAIL|ERROR|unexpected success)$/ { failed(); next }
open_line && /^(ok|expected failure)$/ { passed(); next }
open_line && /^(FAIL|ERROR|unexpected success)$/ { failed(); next }
/ \.\.\. / { open_line = 1; next }   # a test line left open, or something printed into it

/^Ran [0-9]+ tests? in / { if (current == "") begin_attempt("(no marker)"); ran[current] = 1; next }

/^FAILED \(/ {
    if (current == "") begin_attempt("(no marker)")
    s = 0
    if (match($0, /\(failures=[0-9]+/)) s += substr($0, RSTART + 10, RLENGTH - 10)
    if (match($0, /errors=[0-9]+/)) s += substr($0, RSTART + 7, RLENGTH - 7)
    if (match($0, /unexpected successes=[0-9]+/)) s += substr($0, RSTART + 21, RLENGTH - 21)
    summary[current] = s
    next
}

END {
    p = 0; f = 0
    for (i = 1; i <= n_suites; i++) {
        name = order[i]
        sf = fail[name] > summary[name] ? fail[name] : summary[name]
        if (!ran[name] && sf == 0) sf = 1   # crashed before unittest's summary
        p += pass[name]; f += sf
    }
    if (status != "" && status != 0 && f == 0) f = 1
    if (p + f == 0) f = 1   # nothing ran at all
    printf "%d %d\n", p, f
}
