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
say "cargo test"
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
set +e
cargo test --release --locked --workspace --no-fail-fast 2>&1 | tee "$log"
status="${PIPESTATUS[0]}"
set -e
# One closing line over every suite, in the plain form CI reads.
awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
     END { printf "tests: %d passed, %d failed\n", p, f }' "$log"
exit "$status"
