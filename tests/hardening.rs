//! Black-box hardening tests of `vlink serve` (issue 9): the real binary, real clients.
