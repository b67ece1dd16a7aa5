//! Helpers shared by the black-box suites: run the real binary, parse its JSON, check that bad
//! input is refused in one line; `serve`, the server suites' server and clients.
#![allow(dead_code)] // each suite uses its own subset

pub mod serve;

use serde_json::Value;
use std::process::{Command, Output};

pub fn vlink(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vlink"))
        .args(args)
        .output()
        .expect("the vlink binary runs")
}

pub fn json(args: &[&str]) -> Value {
    let out = vlink(args);
    assert!(
        out.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("valid JSON on stdout")
}

pub fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// One line on stderr naming the problem, non-zero exit, nothing on stdout.
pub fn assert_refused(args: &[&str], needle: &str) {
    let out = vlink(args);
    assert!(!out.status.success(), "{args:?} should fail");
    assert!(out.stdout.is_empty(), "{args:?} printed to stdout");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "{args:?}: one line expected, got {err:?}"
    );
    assert!(
        err.contains(needle),
        "{args:?}: {err:?} should mention {needle:?}"
    );
}
