#!/usr/bin/env bash
# Starts vlink. Installs what it needs first (see scripts/lib.sh), builds the release binary,
# then serves the operator console on http://127.0.0.1:8080 with a simulated Jaco2 cell and its
# data in ./data (`vlink serve`), or runs `vlink ARGS...` when given arguments.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
setup
say "building (release)"
cargo build --release --locked --bin vlink
if [ "$#" -eq 0 ]; then set -- serve; fi
exec "$ROOT/target/release/vlink" "$@"
