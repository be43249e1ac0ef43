#!/usr/bin/env bash
# Experiment orchestration cost (not run by CI): an experiment of 2 arms x 3 seeds run by an
# API-only `kerb serve` and WORKERS `kerb worker` processes on one PostgreSQL database, its
# wall time (submission to the last job's end) against the sum of its jobs' times. Prints the
# wall, the jobs' sum divided by the workers (the wall of a fleet that never waits), and the
# wall of the same jobs replayed with no latency at all by a greedy schedule that respects the
# experiment's order (an evaluation starts only after its training), so that what the
# experiment's shape costs (a worker idle while the last training runs) is told apart from
# what kerb's orchestration costs (creating jobs, claiming them, polling).
#
# Usage: cargo build --release && POSTGRES=postgres://postgres@127.0.0.1:5432 bench/experiment_overhead.sh
# Settings (environment): KERB (binary), WORKERS (default 2), EPISODES (default 30).
# Needs curl, python3 and psql.
set -euo pipefail

KERB=${KERB:-target/release/kerb}
POSTGRES=${POSTGRES:?a PostgreSQL server URL without database}
WORKERS=${WORKERS:-2}
EPISODES=${EPISODES:-30}
WORK=$(mktemp -d)
PIDS=()
NAME="kerb_overhead_$(date +%s%N)"

cleanup() {
    for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
    psql "$POSTGRES/postgres" -qc "DROP DATABASE IF EXISTS $NAME WITH (FORCE)" || true
    rm -rf "$WORK"
}
trap cleanup EXIT

# start ROLE DIR ARGS…: starts a kerb process and waits for its address, in ADDRESS. Not
# called in a subshell, so that PIDS keeps every process to stop.
start() {
    local role=$1 dir=$2; shift 2
    mkdir -p "$dir"
    RAYON_NUM_THREADS=1 "$KERB" "$role" --bind 127.0.0.1:0 --data-dir "$dir" \
        --database-url "$URL" --artifacts "$WORK/artifacts" "$@" \
        >"$dir/out" 2>"$dir/err" &
    PIDS+=($!)
    for _ in $(seq 100); do grep -q "listening on" "$dir/out" 2>/dev/null && break; sleep 0.1; done
    ADDRESS=$(grep -o 'http://[0-9.:]*' "$dir/out" | head -1)
}

# Two arms of short kerb-preset runs (validations every 10 episodes), each run's policy played
# on 20 held-out and 20 test tracks: 6 trainings and 12 evaluations.
SET='"eval_interval": 10, "checkpoint_interval": 10, "eval_episodes": 5, "learning_starts": 200, "policy": "top-2"'
SPEC="{\"name\": \"overhead\", \"seeds\": [0, 1, 2], \"episodes\": $EPISODES,
  \"arms\": [{\"name\": \"kerb\", \"preset\": \"kerb\", \"set\": {$SET}},
             {\"name\": \"gamma\", \"preset\": \"kerb\", \"set\": {$SET, \"gamma\": 0.99}}],
  \"evaluation\": {\"tracks\": [{\"set\": \"heldout\", \"episodes\": 20}, {\"set\": \"test\", \"episodes\": 20}]}}"

psql "$POSTGRES/postgres" -qc "CREATE DATABASE $NAME"
URL="$POSTGRES/$NAME"
echo "# machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); $WORKERS workers, runs of $EPISODES episodes"
start serve "$WORK/api" --workers 0
api=$ADDRESS
for w in $(seq "$WORKERS"); do start worker "$WORK/worker-$w" --job-threads 1; done
id=$(curl -sf -X POST "$api/v1/experiments" -H 'content-type: application/json' -d "$SPEC" |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
while true; do
    status=$(curl -sf "$api/v1/experiments/$id" | python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')
    [[ "$status" == running ]] || break
    sleep 1
done
[[ "$status" == succeeded ]] || { echo "the experiment ended $status" >&2; exit 1; }
curl -sf "$api/v1/experiments/$id" >"$WORK/experiment.json"
curl -sf "$api/v1/jobs?limit=100" >"$WORK/jobs.json"
python3 - "$WORK/experiment.json" "$WORK/jobs.json" "$WORKERS" <<'PY'
import heapq, json, sys
from datetime import datetime

experiment = json.load(open(sys.argv[1]))
jobs = {j["id"]: j for j in json.load(open(sys.argv[2]))["jobs"]}
workers = int(sys.argv[3])
t = lambda s: datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()
start = t(experiment["created_at"])
mine = [j for j in jobs.values() if (j.get("submission_id") or "").startswith(f"experiment/{experiment['id']}/")]
duration = {j["id"]: t(j["finished_at"]) - t(j["started_at"]) for j in mine}
wall = max(t(j["finished_at"]) for j in mine) - start
total = sum(duration.values())
# The same jobs with no latency: trainings first (in the order the experiment makes them),
# each evaluation once its training has ended, a free worker taking the first ready job.
after = {}
for run in experiment["runs"]:
    for job in run["evaluations"].values():
        after[job["id"]] = run["training"]["id"]
order = sorted(mine, key=lambda j: t(j["created_at"]))
free = [0.0] * workers
ended = {}
pending = [j["id"] for j in order]
while pending:
    now = heapq.heappop(free)
    ready = [i for i in pending if i not in after or ended.get(after[i], float("inf")) <= now]
    if not ready:
        # Wait for the next training to end.
        now = min(e for i, e in ended.items() if e > now) if any(e > now for e in ended.values()) else now
        heapq.heappush(free, now)
        continue
    job = ready[0]
    pending.remove(job)
    ended[job] = now + duration[job]
    heapq.heappush(free, ended[job])
ideal = max(ended.values())
print(f"jobs: {len(mine)} ({sum(1 for j in mine if j['kind'] == 'train')} trainings), sum of their times {total:.1f} s")
print(f"experiment wall {wall:.1f} s; jobs' sum / {workers} workers {total / workers:.1f} s: {100 * (wall / (total / workers) - 1):+.2f} %")
print(f"the same jobs with no latency {ideal:.1f} s: orchestration {wall - ideal:.1f} s, {100 * (wall / ideal - 1):+.2f} %")
PY
