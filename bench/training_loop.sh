#!/usr/bin/env bash
# Whole-training-loop benchmark (not run by CI): decisions/s of the `kerb` preset's loop as it
# was before issue 13 (one update shard, one thread), with two shards on one thread and on two
# threads, REPS rounds interleaved so that every loop sees the same host speed; then the `seed`
# preset's loop and, when VENV is set, the PyTorch + Gymnasium loop of shared/bench.
#
# Usage: cargo build --release && bench/training_loop.sh
# Settings (environment): KERB (binary), EPISODES (per kerb-preset run, default 40), REPS
# (default 3), VENV (a virtual environment with gymnasium[box2d] and torch; unset: no PyTorch
# row), TORCH_LOOP (default ../shared/bench/bench_torch_ddqn_loop.py).
# Decisions/s are counted inside episodes 10 to EPISODES-1 (sum of `decisions` over sum of
# `wall_time_s` in episodes.csv): from decision 1,000 every decision makes one update, so the
# figure is updates/s too. Wall and CPU time (user + system) are the whole process's.
set -euo pipefail

KERB=${KERB:-target/release/kerb}
EPISODES=${EPISODES:-40}
REPS=${REPS:-3}
TORCH_LOOP=${TORCH_LOOP:-../shared/bench/bench_torch_ddqn_loop.py}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

# Runs one loop; appends "decisions_per_s wall_s cpu_s" to $WORK/NAME.
time_loop() {
  local name=$1
  shift
  local out="$WORK/run-$name"
  rm -rf "$out"
  /usr/bin/time -f "%e %U %S" -o "$WORK/time" "$KERB" train "$@" --out "$out" --quiet
  local rate
  rate=$(awk -F, -v from=10 'NR == 1 { for (i = 1; i <= NF; i++) { if ($i == "decisions") d = i; if ($i == "wall_time_s") w = i } }
    NR > 1 && $1 >= from { decisions += $d; wall += $w } END { printf "%.1f", decisions / wall }' "$out/episodes.csv")
  read -r wall user sys < "$WORK/time"
  echo "$rate $wall $(awk -v u="$user" -v s="$sys" 'BEGIN { print u + s }')" >> "$WORK/$name"
}

kerb_preset=(--preset kerb --seed 0 --episodes "$EPISODES" --set eval_interval=0)
for rep in $(seq "$REPS"); do
  echo "round $rep of $REPS" >&2
  time_loop one-shard-one-thread "${kerb_preset[@]}" --set update_shards=1 --threads 1
  time_loop two-shards-one-thread "${kerb_preset[@]}" --threads 1
  time_loop two-shards-two-threads "${kerb_preset[@]}" --threads 2
  time_loop seed-preset-one-thread --preset seed --seed 0 --episodes 150 --threads 1
done

# Median of column K of a file of rows.
median() {
  cut -d' ' -f"$2" "$1" | sort -g | awk '{ v[NR] = $1 } END { print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2 }'
}

ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", a / b }'; }

echo "| loop | decisions/s (median of $REPS) | wall (median) | CPU time (median) | cores busy |"
echo "| --- | ---: | ---: | ---: | ---: |"
for name in one-shard-one-thread two-shards-one-thread two-shards-two-threads seed-preset-one-thread; do
  rate=$(median "$WORK/$name" 1)
  wall=$(median "$WORK/$name" 2)
  cpu=$(median "$WORK/$name" 3)
  echo "| $name | $rate | $wall s | $cpu s | $(ratio "$cpu" "$wall") |"
  echo "  $name, every round: $(tr '\n' ';' < "$WORK/$name")" >&2
done
base=$(median "$WORK/one-shard-one-thread" 1)
echo "two shards on two threads against the loop before: $(ratio "$(median "$WORK/two-shards-two-threads" 1)" "$base")x"

if [ -n "${VENV:-}" ]; then
  "$VENV/bin/python" "$TORCH_LOOP" --decisions 1500 --threads 1 --repeat 1
fi
