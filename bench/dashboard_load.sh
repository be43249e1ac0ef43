#!/usr/bin/env bash
# Dashboard benchmark (not run by CI), against a local server only: the API's latency
# (p50/p99 of GET /v1/jobs/{id}, measured with wrk) while one training job runs, with and
# without a headless Chromium showing that job's dashboard page (its event stream and its
# reads of the job), REPS alternating pairs, medians and their ratio.
#
# Usage: cargo build --release && bench/dashboard_load.sh
# Settings (environment): KERB (binary), DURATION (wrk seconds per run, default 15),
# REPS (default 5), CONNECTIONS (default 16), CHROMIUM (default chromium).
# Needs wrk (apt-get install -y wrk), chromium, curl and python3.
set -euo pipefail

KERB=${KERB:-target/release/kerb}
DURATION=${DURATION:-15}
REPS=${REPS:-5}
CONNECTIONS=${CONNECTIONS:-16}
CHROMIUM=${CHROMIUM:-chromium}
WORK=$(mktemp -d)
SERVER_PID=""
BROWSER_PID=""

cleanup() {
    [[ -n "$BROWSER_PID" ]] && kill "$BROWSER_PID" 2>/dev/null
    [[ -n "$SERVER_PID" ]] && kill "$SERVER_PID" 2>/dev/null
    wait 2>/dev/null || true
    rm -rf "$WORK"
}
trap cleanup EXIT

"$KERB" serve --bind 127.0.0.1:0 --data-dir "$WORK/data" --workers 1 >"$WORK/server.out" 2>"$WORK/server.err" &
SERVER_PID=$!
for _ in $(seq 100); do grep -q "listening on" "$WORK/server.out" 2>/dev/null && break; sleep 0.1; done
ADDR=$(grep -o 'http://[0-9.:]*' "$WORK/server.out" | head -1)
[[ -n "$ADDR" ]] || { echo "the server did not start" >&2; exit 1; }

# A seed-preset job that runs through the whole benchmark.
ID=$(curl -sf -X POST "$ADDR/v1/jobs" -H 'content-type: application/json' \
    -d '{"kind":"train","preset":"seed","seed":0,"episodes":100000}' |
    python3 -c 'import json,sys; print(json.load(sys.stdin)["id"])')
until curl -sf "$ADDR/v1/jobs/$ID" | grep -q '"status":"running"'; do sleep 0.2; done

# p50 and p99 in ms from wrk --latency.
latency() {
    wrk -t2 -c"$CONNECTIONS" -d"${DURATION}s" --latency "$ADDR/v1/jobs/$ID" | python3 -c '
import re, sys
unit = {"us": 0.001, "ms": 1.0, "s": 1000.0}
got = dict(re.findall(r"^\s+(50|99)%\s+([\d.]+\w+)", sys.stdin.read(), re.M))
ms = lambda v: float(re.match(r"[\d.]+", v).group()) * unit[re.search(r"[a-z]+", v).group()]
p50, p99 = ms(got["50"]), ms(got["99"])
print(f"{p50:.3f} {p99:.3f}")'
}

open_page() {
    "$CHROMIUM" --headless=new --no-sandbox --disable-gpu --user-data-dir="$WORK/profile" \
        "$ADDR/#/job/$ID" >/dev/null 2>&1 &
    BROWSER_PID=$!
    sleep 3 # the page loaded and its stream open
}

close_page() {
    kill "$BROWSER_PID" 2>/dev/null || true
    wait "$BROWSER_PID" 2>/dev/null || true
    BROWSER_PID=""
}

echo "rep without_p50_ms without_p99_ms with_p50_ms with_p99_ms"
for rep in $(seq "$REPS"); do
    without=$(latency)
    open_page
    with=$(latency)
    close_page
    echo "$rep $without $with" | tee -a "$WORK/results"
done

python3 - "$WORK/results" <<'PY'
import statistics, sys
rows = [list(map(float, line.split()[1:])) for line in open(sys.argv[1])]
med = [statistics.median(r[i] for r in rows) for i in range(4)]
print(f"median p50 without {med[0]:.3f} ms, with {med[2]:.3f} ms (x{med[2] / med[0]:.3f})")
print(f"median p99 without {med[1]:.3f} ms, with {med[3]:.3f} ms (x{med[3] / med[1]:.3f})")
PY
