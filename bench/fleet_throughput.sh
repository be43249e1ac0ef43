#!/usr/bin/env bash
# Fleet throughput (not run by CI): jobs per minute for 200 short training jobs drained by
# an API-only `kerb serve` and N `kerb worker` processes (each with a data directory of its
# own) on one PostgreSQL database and one artifact directory, for N = 1, 2, 4.
#
# Usage: cargo build --release && POSTGRES=postgres://postgres@127.0.0.1:5432 bench/fleet_throughput.sh
# Settings (environment): KERB (binary), JOBS (default 200), WORKERS (default "1 2 4").
# Needs curl, python3 and psql.
set -euo pipefail

KERB=${KERB:-target/release/kerb}
POSTGRES=${POSTGRES:?a PostgreSQL server URL without database}
JOBS=${JOBS:-200}
WORK=$(mktemp -d)
PIDS=()

cleanup() {
    for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    rm -rf "$WORK"
}
trap cleanup EXIT

# start ROLE DIR ARGS…: starts a kerb process and waits for its address, in ADDRESS. Not
# called in a subshell, so that PIDS keeps every process to stop.
start() {
    local role=$1 dir=$2; shift 2
    mkdir -p "$dir"
    RAYON_NUM_THREADS=1 "$KERB" "$role" --bind 127.0.0.1:0 --data-dir "$dir" \
        --database-url "$URL" --artifacts "$WORK/artifacts" --tick-ms 100 "$@" \
        >"$dir/out" 2>"$dir/err" &
    PIDS+=($!)
    for _ in $(seq 100); do grep -q "listening on" "$dir/out" 2>/dev/null && break; sleep 0.1; done
    ADDRESS=$(grep -o 'http://[0-9.:]*' "$dir/out" | head -1)
}

JOB='{"kind":"train","preset":"seed","episodes":2,
      "hyperparameters":{"max_episode_steps":30,"batch_size":4,"buffer_size":512,"learning_starts":8}}'

echo "# machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); $JOBS jobs of 2 episodes (30 frames)"
for workers in ${WORKERS:-1 2 4}; do
    name="kerb_fleet_$(date +%s%N)"
    psql "$POSTGRES/postgres" -qc "CREATE DATABASE $name"
    URL="$POSTGRES/$name"
    start serve "$WORK/api-$workers" --workers 0
    api=$ADDRESS
    for _ in $(seq "$JOBS"); do
        curl -sf -X POST "$api/v1/jobs" -H 'content-type: application/json' -d "$JOB" >/dev/null
    done
    t0=$(date +%s.%N)
    for w in $(seq "$workers"); do start worker "$WORK/worker-$workers-$w"; done
    while true; do
        done_count=$(psql "$URL" -Atc "SELECT COUNT(*) FROM jobs WHERE status = 'succeeded'")
        failed=$(psql "$URL" -Atc "SELECT COUNT(*) FROM jobs WHERE status = 'failed'")
        [[ "$failed" == 0 ]] || { echo "$failed jobs failed" >&2; exit 1; }
        [[ "$done_count" == "$JOBS" ]] && break
        sleep 0.2
    done
    t1=$(date +%s.%N)
    python3 -c "print(f'{$workers} workers: {$JOBS} jobs in {$t1 - $t0:.1f} s, {$JOBS * 60 / ($t1 - $t0):.0f} jobs/min')"
    for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    PIDS=()
    psql "$POSTGRES/postgres" -qc "DROP DATABASE $name WITH (FORCE)"
done
