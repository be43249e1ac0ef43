#!/usr/bin/env bash
# Service benchmarks (not run by CI), against a local server only:
#   1. training throughput of one job alone inside the service vs `kerb train` (same preset,
#      same seed), REPS alternating runs each, medians;
#   2. requests/s and latency (p50/p99) of GET /v1/jobs/{id} and of the CSV export of a
#      1,500-episode job, measured with wrk while two training jobs run (--workers 2).
#
# Usage: cargo build --release && bench/service_load.sh
# Settings (environment): KERB (binary), DURATION (wrk seconds per endpoint, default 10),
# TRAIN_EPISODES (per throughput run, default 60), PRESET (of the throughput runs, default
# seed), REPS (default 3), CONNECTIONS (default 16), SKIP_LOAD=1 (part 1 only), PAIRED=1
# (part 1 runs each CLI run and its service run at the same time, each pinned to a core of
# its own, the cores swapped every run: both then see the same host speed, which on this VM
# swings by tens of per cent within minutes; needs 2 cores and taskset),
# POSTGRES (a server URL without database, e.g. postgres://postgres@127.0.0.1:5432: each
# server then gets a fresh database there instead of SQLite).
# Needs wrk (apt-get install -y wrk), curl and python3 (and psql with POSTGRES).
set -euo pipefail

KERB=${KERB:-target/release/kerb}
DURATION=${DURATION:-10}
TRAIN_EPISODES=${TRAIN_EPISODES:-60}
PRESET=${PRESET:-seed}
REPS=${REPS:-3}
CONNECTIONS=${CONNECTIONS:-16}
WORK=$(mktemp -d)
SERVER_PID=""
CLI_PIN=()
SERVICE_PIN=()

DATABASE=""

cleanup() {
    stop_server
    rm -rf "$WORK"
}
trap cleanup EXIT

json() { python3 -c "import json,sys; d=json.load(sys.stdin); print($1)"; }

# database_args: sets DATABASE_ARGS to the --database-url of a fresh PostgreSQL database
# (DATABASE, dropped by stop_server) when POSTGRES is set, else to nothing.
database_args() {
    DATABASE_ARGS=()
    if [[ -n "${POSTGRES:-}" ]]; then
        DATABASE="kerb_bench_$(date +%s%N)"
        psql "$POSTGRES/postgres" -qc "CREATE DATABASE $DATABASE" >&2
        DATABASE_ARGS=(--database-url "$POSTGRES/$DATABASE")
    fi
}

# start_server DATA_DIR WORKERS: sets SERVER_PID and ADDR.
start_server() {
    local log="$1/server.out"
    mkdir -p "$1"
    database_args
    "${SERVICE_PIN[@]}" "$KERB" serve --bind 127.0.0.1:0 --data-dir "$1" --workers "$2" "${DATABASE_ARGS[@]}" \
        >"$log" 2>"$1/server.err" &
    SERVER_PID=$!
    for _ in $(seq 100); do
        if grep -q "listening on" "$log" 2>/dev/null; then break; fi
        sleep 0.1
    done
    ADDR=$(grep -o 'http://[0-9.:]*' "$log" | head -1)
    [[ -n "$ADDR" ]] || { echo "the server did not start" >&2; exit 1; }
}

stop_server() {
    if [[ -n "$SERVER_PID" ]]; then
        kill "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
    fi
    SERVER_PID=""
    if [[ -n "$DATABASE" ]]; then
        psql "$POSTGRES/postgres" -qc "DROP DATABASE IF EXISTS $DATABASE WITH (FORCE)" || true
    fi
    DATABASE=""
}

submit() {
    curl -sf -X POST "$ADDR/v1/jobs" -H 'content-type: application/json' -d "$1" | json 'd["id"]'
}

# wait_for ID STATUS...: polls until the job is in one of the states, every 0.5 s and without
# starting a Python per poll (the timings come from the job's own timestamps, not from here).
wait_for() {
    local id=$1; shift
    while true; do
        local status
        status=$(curl -sf "$ADDR/v1/jobs/$id" | grep -o '"status":"[a-z]*"' | head -1 | cut -d'"' -f4)
        for s in "$@"; do [[ "$status" == "$s" ]] && return 0; done
        [[ "$status" == "failed" ]] && { echo "job $id failed" >&2; exit 1; }
        sleep 0.5
    done
}

# Steps/s over a set of episodes: sum(steps) / sum(wall_time_s), all and last 10.
PACE='
import csv, json, sys
rows = json.load(sys.stdin)
def pace(rs): return sum(r["steps"] for r in rs) / sum(r["wall_time_s"] for r in rs)
steps = sum(r["steps"] for r in rows)
print(f"{pace(rows):.1f} {pace(rows[-10:]):.1f} {steps}")
'

cli_run() {
    local out="$WORK/cli_$1"
    local t0 t1
    local cpu
    t0=$(date +%s.%N)
    # The run's CPU time from its rusage once it has exited (polling /proc would cost the
    # machine a process start every few milliseconds, on the cores being measured).
    cpu=$(python3 -c "
import resource, subprocess, sys
subprocess.run(sys.argv[1:], stderr=subprocess.DEVNULL, check=True)
r = resource.getrusage(resource.RUSAGE_CHILDREN)
print(r.ru_utime + r.ru_stime)" "${CLI_PIN[@]}" "$KERB" train --preset "$PRESET" --seed 0 \
        --episodes "$TRAIN_EPISODES" --out "$out" --quiet)
    t1=$(date +%s.%N)
    python3 -c "
import csv, json
rows = [{'steps': int(r['steps']), 'wall_time_s': float(r['wall_time_s'])}
        for r in csv.DictReader(open('$out/episodes.csv'))]
print(json.dumps(rows))" | python3 -c "$PACE" | {
        read -r all last steps
        echo "$all $last $steps $(python3 -c "print(f'{$steps / ($t1 - $t0):.1f} {$steps / $cpu:.1f}')")"
    }
}

service_run() {
    local dir="$WORK/svc_$1"
    start_server "$dir" 1
    local id cpu0 cpu
    cpu0=$(cpu_seconds "$SERVER_PID")
    id=$(submit "{\"kind\":\"train\",\"preset\":\"$PRESET\",\"seed\":0,\"episodes\":$TRAIN_EPISODES}")
    wait_for "$id" succeeded
    cpu=$(python3 -c "print($(cpu_seconds "$SERVER_PID") - $cpu0)")
    local progress_sps
    progress_sps=$(curl -sf "$ADDR/v1/jobs/$id" | json 'd["progress"]["steps_per_second"]')
    local wall
    wall=$(curl -sf "$ADDR/v1/jobs/$id" | python3 -c "
import json, sys
from datetime import datetime
d = json.load(sys.stdin)
t = lambda s: datetime.fromisoformat(s.replace('Z', '+00:00')).timestamp()
print(d['progress']['steps'] / (t(d['finished_at']) - t(d['started_at'])))")
    curl -sf "$ADDR/v1/jobs/$id/episodes" | json 'json.dumps(d["episodes"])' |
        python3 -c "$PACE" | {
            read -r all last steps
            printf '%s %s %s %.1f %.1f %.1f\n' "$all" "$last" "$steps" "$wall" "$progress_sps" \
                "$(python3 -c "print($steps / $cpu)")"
        }
    stop_server
}

# cpu_seconds PID: user + system CPU time of a live process.
cpu_seconds() {
    python3 -c "import os; f=open('/proc/$1/stat').read().rsplit(')',1)[1].split(); print((int(f[11])+int(f[12]))/os.sysconf('SC_CLK_TCK'))"
}

median() { python3 -c "import statistics,sys; print(f'{statistics.median(float(x) for x in sys.argv[1:]):.1f}')" "$@"; }

echo "# machine: $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg); store: ${POSTGRES:-SQLite}"
echo "# 1. training throughput: $PRESET preset, seed 0, $TRAIN_EPISODES episodes, $REPS runs each"
declare -a CLI_ALL CLI_LAST CLI_WALL CLI_CPU SVC_ALL SVC_LAST SVC_WALL SVC_PROGRESS SVC_CPU
for rep in $(seq "$REPS"); do
    if [[ "${PAIRED:-0}" == 1 ]]; then
        CLI_PIN=(taskset -c $((rep % 2))); SERVICE_PIN=(taskset -c $(((rep + 1) % 2)))
        cli_run "$rep" >"$WORK/cli_result_$rep" &
        cli_pid=$!
        service_run "$rep" >"$WORK/service_result_$rep"
        wait "$cli_pid"
        echo "run $rep: cli on core ${CLI_PIN[2]}, service on core ${SERVICE_PIN[2]}"
    else
        cli_run "$rep" >"$WORK/cli_result_$rep"
        service_run "$rep" >"$WORK/service_result_$rep"
    fi
    read -r a l s w c <"$WORK/cli_result_$rep"
    echo "cli     run $rep: steps/s in episodes $a (last 10: $l), end to end $w, per CPU second $c, $s steps"
    CLI_ALL+=("$a"); CLI_LAST+=("$l"); CLI_WALL+=("$w"); CLI_CPU+=("$c")
    read -r a l s w p c <"$WORK/service_result_$rep"
    echo "service run $rep: steps/s in episodes $a (last 10: $l), end to end $w, progress $p, per CPU second $c, $s steps"
    SVC_ALL+=("$a"); SVC_LAST+=("$l"); SVC_WALL+=("$w"); SVC_PROGRESS+=("$p"); SVC_CPU+=("$c")
done
echo "median cli:     episodes $(median "${CLI_ALL[@]}"), last 10 $(median "${CLI_LAST[@]}"), end to end $(median "${CLI_WALL[@]}"), per CPU second $(median "${CLI_CPU[@]}")"
echo "median service: episodes $(median "${SVC_ALL[@]}"), last 10 (progress) $(median "${SVC_PROGRESS[@]}"), end to end $(median "${SVC_WALL[@]}"), per CPU second $(median "${SVC_CPU[@]}")"
ratio() { python3 -c "print(f'{$(median "${@:2}") / $1:.3f}')"; }
echo "ratio service/cli: episodes $(ratio "$(median "${CLI_ALL[@]}")" "${SVC_ALL[@]}"), progress vs cli last 10 $(ratio "$(median "${CLI_LAST[@]}")" "${SVC_PROGRESS[@]}"), end to end $(ratio "$(median "${CLI_WALL[@]}")" "${SVC_WALL[@]}"), per CPU second $(ratio "$(median "${CLI_CPU[@]}")" "${SVC_CPU[@]}")"

if [[ "${PAIRED:-0}" == 1 ]]; then
    # Each pair ran at once on the two cores, which can differ in speed by tens of per cent
    # (a neighbour on one vCPU's host core); the cores swap every run, so the geometric mean
    # of the per-pair ratios cancels that, where a ratio of medians would not.
    pairs() { python3 -c "
import math, sys
n = len(sys.argv) // 2
r = [float(s) / float(c) for c, s in zip(sys.argv[1:n + 1], sys.argv[n + 1:])]
print(' '.join(f'{x:.3f}' for x in r), f'geometric mean {math.exp(sum(map(math.log, r)) / n):.3f}')" "$@"; }
    echo "paired ratios service/cli, in episodes: $(pairs "${CLI_ALL[@]}" "${SVC_ALL[@]}")"
    echo "paired ratios service/cli, end to end: $(pairs "${CLI_WALL[@]}" "${SVC_WALL[@]}")"
    echo "paired ratios service/cli, per CPU second: $(pairs "${CLI_CPU[@]}" "${SVC_CPU[@]}")"
fi

[[ "${SKIP_LOAD:-0}" == 1 ]] && exit 0
echo "# 2. read load while two training jobs run (--workers 2)"
start_server "$WORK/load" 2
# 1,500 short episodes (no learning, 30 frames each) make the export's data quickly.
big=$(submit '{"kind":"train","preset":"seed","seed":3,"episodes":1500,
               "hyperparameters":{"max_episode_steps":30,"learning_starts":2000000}}')
wait_for "$big" succeeded
rows=$(curl -sf "$ADDR/v1/jobs/$big/episodes?format=csv" | wc -l)
bytes=$(curl -sf "$ADDR/v1/jobs/$big/episodes?format=csv" | wc -c)
echo "export: $((rows - 1)) episodes, $bytes bytes"
t1=$(submit '{"kind":"train","preset":"seed","seed":1,"episodes":100000}')
t2=$(submit '{"kind":"train","preset":"seed","seed":2,"episodes":100000}')
wait_for "$t1" running
wait_for "$t2" running
for target in "GET /v1/jobs/{id}|$ADDR/v1/jobs/$t1" "CSV export|$ADDR/v1/jobs/$big/episodes?format=csv"; do
    name=${target%%|*}
    url=${target#*|}
    out=$(wrk -t2 -c"$CONNECTIONS" -d"${DURATION}s" --latency "$url")
    rps=$(awk '/Requests\/sec/ {print $2}' <<<"$out")
    p50=$(awk '$1 == "50%" {print $2}' <<<"$out")
    p99=$(awk '$1 == "99%" {print $2}' <<<"$out")
    errors=$(grep -E "Non-2xx|Socket errors" <<<"$out" || true)
    echo "$name: $rps req/s, p50 $p50, p99 $p99 ($CONNECTIONS connections, ${DURATION}s) $errors"
done
for id in "$t1" "$t2"; do
    curl -sf "$ADDR/v1/jobs/$id" | json '"running job: " + str(d["progress"]["episodes_done"]) + " episodes, " + str(d["progress"]["steps_per_second"]) + " steps/s"'
    curl -sf -X POST "$ADDR/v1/jobs/$id/cancel" >/dev/null
done
stop_server
