#!/usr/bin/env bash
# Replays the first episodes of a recorded `kerb train` run and checks them row for row.
#   scripts/reproduce-episodes.sh REFERENCE_CSV SEED [EPISODES] [KERB_BINARY] [PRESET] [TRAIN_ARGS...]
# Trains `--preset PRESET --seed SEED --episodes EPISODES` (kerb, 50), with any further
# arguments passed on to `kerb train` (`--set key=value` for a run made with overrides), in a temporary directory
# and compares its episodes.csv with the first EPISODES rows of REFERENCE_CSV (an episodes.csv
# kept in docs/results) in every column but `wall_time_s`, the one that is not reproducible.
# Exits 1 on the first difference, naming it. The update shards fix the arithmetic, so the
# thread count does not matter: the check runs on whatever cores there are, and neither does
# the CPU's vector width on x86-64, except for runs an AVX-512 machine made before the kernels
# rounded alike (`206590f`, 2026-12-19): those need a binary of their time (docs/CHECKPOINTS.md).
set -euo pipefail
reference=${1:?usage: reproduce-episodes.sh REFERENCE_CSV SEED [EPISODES] [KERB_BINARY] [PRESET] [TRAIN_ARGS...]}
seed=${2:?usage: reproduce-episodes.sh REFERENCE_CSV SEED [EPISODES] [KERB_BINARY] [PRESET] [TRAIN_ARGS...]}
episodes=${3:-50}
kerb=${4:-target/release/kerb}
preset=${5:-kerb}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$kerb" train --preset "$preset" --seed "$seed" --episodes "$episodes" --out "$work/run" --quiet "${@:6}"
# Rows without the wall time (found by its header, wherever it is).
comparable() {
  head -n "$((episodes + 1))" "$1" | awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) if ($i == "wall_time_s") skip = i }
    { line = ""; for (i = 1; i <= NF; i++) if (i != skip) line = line (line == "" ? "" : ",") $i; print line }'
}
if diff <(comparable "$reference") <(comparable "$work/run/episodes.csv") > "$work/diff"; then
  echo "reproduced: the first $episodes episodes of $reference, row for row (seed $seed, preset $preset)"
else
  echo "NOT reproduced: $reference differs from a fresh run (seed $seed, preset $preset):" >&2
  head -n 20 "$work/diff" >&2
  exit 1
fi
