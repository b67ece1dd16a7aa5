#!/usr/bin/env bash
# Starts vlink. Installs what it needs first (see scripts/lib.sh), builds the release binary,
# then runs the paper's scenario (`vlink demo`), or `vlink ARGS...` when given arguments.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
setup
say "building (release)"
cargo build --release --locked --bin vlink
if [ "$#" -eq 0 ]; then set -- demo; fi
exec "$ROOT/target/release/vlink" "$@"
