//! A reader that closes `vlink`'s standard output early (`vlink plan ... --json | head -1`): the
//! command stops quietly with exit code 0 and nothing on standard error, where it used to panic
//! ("failed printing to stdout: Broken pipe") and exit 101. Real processes, real pipes.

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, ExitStatus, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_vlink");

/// Linux's default pipe holds 64 KiB: more output than that cannot all be written before the
/// reader goes away, so the writer is certain to meet the closed pipe.
const PIPE_BYTES: usize = 64 * 1024;

const HOME: &str = "275.29,167.58,57.41,240.82,82.84,75.82";

/// Three plans with their waypoints as JSON: several hundred KiB.
const PLAN_JSON: &[&str] = &[
    "plan",
    "--pick",
    "0.2,-0.3,0.1",
    "--place",
    "0.3,0.2,0.1",
    "--lock",
    "3=50",
    "--json",
];

fn spawn(args: &[&str]) -> Child {
    Command::new(BIN)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the vlink binary runs")
}

/// Standard error to its end, then the exit status.
fn finish(mut child: Child) -> (ExitStatus, String) {
    let mut err = String::new();
    child
        .stderr
        .take()
        .expect("stderr is piped")
        .read_to_string(&mut err)
        .expect("stderr reads");
    (child.wait().expect("vlink ends"), err)
}

/// Runs vlink, reads the first line of its standard output, closes the pipe and waits.
fn first_line_then_close(args: &[&str]) -> (String, ExitStatus, String) {
    let mut child = spawn(args);
    let mut out = BufReader::new(child.stdout.take().expect("stdout is piped"));
    let mut line = String::new();
    out.read_line(&mut line).expect("stdout reads");
    drop(out);
    let (status, err) = finish(child);
    (line, status, err)
}

fn assert_quiet(args: &[&str], status: ExitStatus, err: &str) {
    assert!(
        !err.contains("panicked") && !err.contains("Broken pipe"),
        "{args:?} panicked on the closed pipe: {err}"
    );
    assert!(err.is_empty(), "{args:?} wrote to stderr: {err:?}");
    assert_eq!(status.code(), Some(0), "{args:?}: {status}, stderr {err:?}");
}

#[test]
fn a_reader_that_stops_after_one_line_ends_the_command_quietly() {
    // The premise: the whole output does not fit in the pipe.
    let full = Command::new(BIN)
        .args(PLAN_JSON)
        .output()
        .expect("the vlink binary runs");
    assert!(full.status.success());
    assert!(
        full.stdout.len() > 4 * PIPE_BYTES,
        "{} bytes no longer overflow the pipe: choose a longer output",
        full.stdout.len()
    );

    let (line, status, err) = first_line_then_close(PLAN_JSON);
    assert_eq!(line, "{\n");
    assert_quiet(PLAN_JSON, status, &err);
}

#[test]
fn fk_piped_into_head_ends_quietly() {
    // `vlink fk ... | head -1`: five short lines, so whether the reader is gone before the
    // second one depends on timing; either way, no panic and exit 0.
    let args = ["fk", "--joints", HOME];
    let (line, status, err) = first_line_then_close(&args);
    assert!(line.starts_with("position_m: "), "{line:?}");
    assert_quiet(&args, status, &err);
}

#[test]
fn a_pipe_closed_before_the_first_line_ends_the_command_quietly() {
    for args in [
        &["fk", "--joints", HOME][..],
        &["fk", "--joints", HOME, "--json"],
        &["sweep", "--joints", "3", "--angles", "50"],
        &["urdf"],
        PLAN_JSON,
    ] {
        let mut child = spawn(args);
        drop(child.stdout.take());
        let (status, err) = finish(child);
        assert_quiet(args, status, &err);
    }
}

#[test]
fn a_failure_is_still_reported_with_standard_output_closed() {
    let args = ["fk", "--joints", "1,2"];
    let mut child = spawn(&args);
    drop(child.stdout.take());
    let (status, err) = finish(child);
    assert_eq!(status.code(), Some(2), "{err:?}");
    assert_eq!(
        err,
        "vlink: --joints: expected 6 comma-separated numbers, got 2\n"
    );
}
