#!/usr/bin/env bash
# Fuzz the running server against its own OpenAPI document with Schemathesis (PyPI):
# no 5xx, every status code documented, every JSON response valid against the schema.
#
#   bench/schemathesis.sh [SECONDS]      (default 120; starts a release server on 127.0.0.1:18080)
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SECONDS_BUDGET="${1:-120}"
VENV="${GPCR_ST_VENV:-/tmp/st}"
[ -x "$VENV/bin/st" ] || { python3 -m venv "$VENV" && "$VENV/bin/pip" install -q schemathesis; }
cargo build --release --manifest-path "$REPO/Cargo.toml"
"$REPO/target/release/gpcr" serve --bind 127.0.0.1:18080 > /tmp/gpcr-schemathesis-server.log 2>&1 &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 50); do curl -sf http://127.0.0.1:18080/healthz >/dev/null && break; sleep 0.2; done
"$VENV/bin/st" run http://127.0.0.1:18080/openapi.json \
  --checks not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance \
  --max-time "$SECONDS_BUDGET" -w 2
