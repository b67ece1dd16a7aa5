#!/usr/bin/python3
"""Tests of count_results.awk, the counter scripts/test.sh reads the ROS suites' log with.

Two kinds: the counter on fixed logs (tests/ros/fixtures/*.log, in unittest's and run_tests.sh's
formats), and run_tests.sh itself on small made-up suites (a retried flaky one, subtests, an
error, a crash, a failing setUpModule), whose log the counter then reads: so a change to
run_tests.sh's marker lines or to unittest's verbose output that the counter no longer follows
fails here. No ROS is needed (run_tests.sh's setup.sh runs, as it always does).

Run: tests/ros/run_tests.sh test_count_results (or /usr/bin/python3 -m unittest -v
test_count_results from tests/ros).
"""
import os
import subprocess
import tempfile
import textwrap
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
COUNTER = os.path.join(HERE, "count_results.awk")
FIXTURES = os.path.join(HERE, "fixtures")


def count(log_path, status):
    """(passed, failed) as test.sh gets them from the counter."""
    out = subprocess.run(["awk", "-v", "status=%d" % status, "-f", COUNTER, log_path],
                         check=True, capture_output=True, text=True).stdout
    passed, failed = out.split()
    return int(passed), int(failed)


class CounterOnFixedLogs(unittest.TestCase):
    # fixture: (passed, failed) with the runner's exit status 0, then 1
    EXPECTED = {
        # every test passed
        "all_passed.log": ((2, 0), (2, 1)),
        # test_vlink_cell failed (1 ok, 2 FAIL), then passed on its retry: only the retry counts
        # (the old counter said 7 passed, 2 failed)
        "retried.log": ((6, 0), (6, 1)),
        # 3 failed subtests in one test, an error, a skip, an expected failure: 2 passed and 4
        # failed (the old counter's "Ran 5" minus failures 3 + errors 1 gave 1 passed)
        "subtests.log": ((2, 4), (2, 4)),
        # the retry died in its second test: no summary, one failure for the crash
        "crashed.log": ((3, 1), (3, 1)),
        # setup.sh failed: no suite ran at all
        "setup_failed.log": ((0, 1), (0, 1)),
        # setUpModule failed: "Ran 0 tests", one error
        "module_setup_error.log": ((0, 1), (0, 1)),
        # a logger's line written into the verbose lines: the status on the next line counts
        "garbled.log": ((2, 1), (2, 1)),
    }

    def test_every_fixture_is_expected(self):
        logs = sorted(f for f in os.listdir(FIXTURES) if f.endswith(".log"))
        self.assertEqual(logs, sorted(self.EXPECTED))

    def test_counts(self):
        for name, by_status in sorted(self.EXPECTED.items()):
            for status, expected in enumerate(by_status):
                with self.subTest(log=name, status=status):
                    self.assertEqual(count(os.path.join(FIXTURES, name), status), expected)

    def test_an_empty_log_counts_one_failure(self):
        with tempfile.NamedTemporaryFile("w", suffix=".log") as f:
            self.assertEqual(count(f.name, 0), (0, 1))


# Made-up suites for run_tests.sh. FLAKY fails on its first run (a file in VLINK_TEST_STATE
# remembers it) and passes on the next.
SUITES = {
    "synth_mixed": '''
        import sys, unittest

        class Mixed(unittest.TestCase):
            def test_a_passes(self):
                pass

            def test_b_has_a_docstring(self):
                """Its first line goes on a line of its own."""

            def test_c_prints_into_its_line(self):
                print("\\n  a note the test prints", file=sys.stderr)

            def test_d_subtests(self):
                for i in range(4):
                    with self.subTest(i=i):
                        self.assertLess(i, 2)

            def test_e_errors(self):
                raise RuntimeError("boom")

            def test_f_fails(self):
                self.fail("no")

            @unittest.skip("not here")
            def test_g_is_skipped(self):
                pass

            @unittest.expectedFailure
            def test_h_fails_as_expected(self):
                self.fail("known")
        ''',
    "synth_flaky": '''
        import os, unittest

        class Flaky(unittest.TestCase):
            def test_a_passes(self):
                pass

            def test_b_fails_the_first_time(self):
                seen = os.path.join(os.environ["VLINK_TEST_STATE"], "flaky-ran")
                first = not os.path.exists(seen)
                open(seen, "w").close()
                self.assertFalse(first, "the first attempt")
        ''',
    "synth_crash": '''
        import os, sys, unittest

        class Crash(unittest.TestCase):
            def test_a_passes(self):
                pass

            def test_b_dies(self):
                sys.stderr.flush()
                os._exit(3)
        ''',
    "synth_setup_error": '''
        import unittest

        def setUpModule():
            raise RuntimeError("no rig")

        class T(unittest.TestCase):
            def test_x(self):
                pass
        ''',
}


class RunTestsAndCounter(unittest.TestCase):
    def run_suites(self, suites, retry):
        with tempfile.TemporaryDirectory(prefix="vlink-count-") as tmp:
            for name, source in SUITES.items():
                with open(os.path.join(tmp, name + ".py"), "w") as f:
                    f.write(textwrap.dedent(source))
            env = dict(os.environ, PYTHONPATH=tmp, VLINK_TEST_STATE=tmp, VLINK_ROS_RETRY=retry)
            log = os.path.join(tmp, "run.log")
            with open(log, "w") as f:
                status = subprocess.run(["bash", os.path.join(HERE, "run_tests.sh")] + suites, env=env,
                                        stdout=f, stderr=subprocess.STDOUT, timeout=300).returncode
            with open(log) as f:
                text = f.read()
            return status, count(log, status), text

    def test_a_retried_suite_that_passes_counts_once(self):
        status, counts, log = self.run_suites(["synth_flaky"], retry="synth_flaky")
        self.assertEqual(status, 0, log)
        self.assertIn("==> run_tests.sh: RETRY synth_flaky (attempt 2", log)
        self.assertEqual(counts, (2, 0), log)

    def test_a_suite_not_retried_fails(self):
        status, counts, log = self.run_suites(["synth_flaky"], retry="")
        self.assertEqual(status, 1, log)
        self.assertNotIn("RETRY", log)
        self.assertEqual(counts, (1, 1), log)

    def test_mixed_results_a_crash_and_a_failed_module_setup(self):
        status, counts, log = self.run_suites(
            ["synth_mixed", "synth_flaky", "synth_crash", "synth_setup_error"], retry="synth_flaky")
        self.assertEqual(status, 1, log)
        # mixed: a, b, c and h passed; two subtests of d, e and f failed. flaky: its retry's
        # two. crash: a, then one failure for the crash. setup error: one.
        self.assertEqual(counts, (4 + 2 + 1 + 0, 4 + 0 + 1 + 1), log)


if __name__ == "__main__":
    unittest.main(verbosity=2)
