#!/usr/bin/env bash
# Checks that api/openapi.yaml is what the server does: Schemathesis (every check, bounded in
# examples and time) against a real `kerb serve` on a loopback port, once with a bearer token
# and once without (there the same description without its security requirement, which a
# token-less server does not have). Any failure of any check fails the script.
#
#   scripts/schemathesis.sh [KERB_BINARY]      (default target/release/kerb)
#
# Schemathesis comes from PyPI into target/schemathesis-venv, pinned, on first use.
set -euo pipefail
cd "$(dirname "$0")/.."
kerb=${1:-target/release/kerb}
venv=target/schemathesis-venv
version=4.32.5
examples=${SCHEMATHESIS_EXAMPLES:-30}

if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "schemathesis==$version"
fi

work=$(mktemp -d)
pids=()
# Stops the servers and waits for them to exit before removing their data: a server still
# draining a job writes checkpoints into the directory that `rm` is emptying (CI once failed
# on "Directory not empty" that way). SIGTERM first (it drains), SIGKILL after 30 s.
cleanup() {
  local status=$?
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do
    for _ in $(seq 300); do
      kill -0 "$pid" 2>/dev/null || break
      sleep 0.1
    done
    kill -9 "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
  done
  rm -rf "$work"
  exit "$status"
}
trap cleanup EXIT

# Starts a server on a free port with the given extra environment and sets `address` to its
# URL (not in a subshell, so that `pids` keeps its pid for the cleanup).
start_server() {
  local name=$1
  shift
  mkdir -p "$work/$name"
  env "$@" KERB_DATA_DIR="$work/$name" KERB_BIND=127.0.0.1:0 RAYON_NUM_THREADS=1 \
    "$kerb" serve > "$work/$name/stdout" 2> "$work/$name/stderr" &
  pids+=($!)
  for _ in $(seq 100); do
    if address=$(grep -o 'http://[0-9.:]*' "$work/$name/stdout" 2>/dev/null); then
      return
    fi
    sleep 0.1
  done
  echo "the $name server did not start" >&2
  cat "$work/$name/stderr" >&2
  exit 1
}

run() {
  local spec=$1 url=$2
  shift 2
  timeout 600 "$venv/bin/schemathesis" --config-file api/schemathesis.toml run "$spec" \
    --url "$url" --checks all --max-examples "$examples" --seed 20261216 --no-color "$@"
}

failed=0
token=schemathesis-token
start_server with-token KERB_TOKEN="$token"
run api/openapi.yaml "$address" -H "Authorization: Bearer $token" || failed=1

"$venv/bin/python" - api/openapi.yaml "$work/openapi-open.yaml" <<'PY'
import sys, yaml
spec = yaml.safe_load(open(sys.argv[1]))
spec.pop("security", None)
for path in spec["paths"].values():
    for operation in path.values():
        if isinstance(operation, dict):
            operation.pop("security", None)
            operation.get("responses", {}).pop("401", None)
yaml.safe_dump(spec, open(sys.argv[2], "w"), sort_keys=False)
PY
start_server without-token
run "$work/openapi-open.yaml" "$address" || failed=1
if [ "$failed" = 0 ]; then
  echo "schemathesis: no failures, with and without a token"
fi
exit "$failed"
