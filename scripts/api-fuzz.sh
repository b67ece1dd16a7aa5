#!/usr/bin/env bash
# A bounded schemathesis run against the real binary: every operation of /api/openapi.json with
# generated inputs (valid and not), as a logged-in technician, failing on any 5xx, any answer
# its schema does not allow (status code, content type, body) and any malformed error.
# Called by scripts/test.sh after the cargo tests (which build target/release/vlink).
# Usage: scripts/api-fuzz.sh [BINARY]
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
ensure_schemathesis

bin="${1:-$ROOT/target/release/vlink}"
[ -x "$bin" ] || { say "api-fuzz: no binary at $bin (build it first)"; exit 2; }
data="$(mktemp -d)"
out="$(mktemp)"
pid=""
cleanup() {
  if [ -n "$pid" ]; then kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; fi
  rm -rf "$data" "$out"
}
trap cleanup EXIT

for u in tech:technician train:trainer; do
  printf 'schemathesis password\n' | "$bin" user add "${u%%:*}" --role "${u##*:}" --data-dir "$data" >/dev/null
done
# The throttle is part of what is tested: a burst of bad logins from one address must get 429s,
# which the schema allows; the technician's session is made before the run.
"$bin" serve --addr 127.0.0.1:0 --data-dir "$data" --time-scale 5 >"$out" 2>"$data/server.log" &
pid=$!
for _ in $(seq 1 100); do
  grep -q 'vlink serving on' "$out" 2>/dev/null && break
  sleep 0.1
done
base="$(sed -n 's/^vlink serving on //p' "$out" | head -n1)"
[ -n "$base" ] || { say "api-fuzz: the server did not start"; cat "$data/server.log" >&2; exit 1; }
login() {
  curl -fsS -X POST "$base/api/session" -H 'content-type: application/json' \
    -d "{\"user\": \"$1\", \"password\": \"schemathesis password\"}" | sed -n 's/.*"token":"\([0-9a-f]*\)".*/\1/p'
}
tech="$(login tech)"
train="$(login train)"
[ -n "$tech" ] && [ -n "$train" ] || { say "api-fuzz: could not log in"; exit 1; }

# Logging out would end the run's own session, and a WebSocket is not an HTTP operation a
# fuzzer can drive: those two are tested in tests/hardening.rs instead.
fuzz() {
  timeout 600 "$SCHEMATHESIS" run "$base/api/openapi.json" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,response_headers_conformance,negative_data_rejection,ignored_auth \
    --exclude-operation-id logout --exclude-path-regex '^/ws/' \
    --max-examples "${VLINK_FUZZ_EXAMPLES:-25}" --generation-deterministic \
    --request-timeout 30 --workers 1 --no-color "$@"
}
set +e
say "schemathesis against $base as the technician (${VLINK_FUZZ_EXAMPLES:-25} examples an operation)"
fuzz --header "Authorization: Bearer $tech"
status=$?
say "schemathesis as the trainer, on the trainer's operations"
fuzz --header "Authorization: Bearer $train" --include-tag faults
trainer=$?
set -e
[ "$status" -ne 0 ] || status=$trainer
# The server must still be alive and answering after it.
if ! curl -fsS "$base/api/health" >/dev/null; then
  say "api-fuzz: the server did not survive the run"
  tail -n 30 "$data/server.log" >&2
  exit 1
fi
if grep -q 'panicked' "$data/server.log"; then
  say "api-fuzz: a handler panicked"
  grep -B2 -A5 'panicked' "$data/server.log" >&2
  exit 1
fi
if [ "$status" -ne 0 ]; then
  say "api-fuzz: schemathesis found failures (exit $status)"
  exit "$status"
fi
say "api-fuzz: schemathesis passed"
