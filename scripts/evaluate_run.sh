#!/usr/bin/env bash
# Evaluates every periodic checkpoint of a `kerb train` run on fixed seeds, under `standard` and
# `seed-test` rules, as docs/RESULTS.md reports them.
#   scripts/evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY]
# Appends to RUN_DIR/evaluations.jsonl (one summary line per checkpoint and rule set; pairs
# already there are skipped, so it can be rerun as training goes on) and rewrites
# RUN_DIR/evaluations.csv (episode,rules,mean,std,min,max,episodes), and each evaluation's
# per-episode CSV as RUN_DIR/eval/RULES_EPISODE.csv (for `kerb plot --eval-csv`).
set -euo pipefail
run=${1:?usage: evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY]}
episodes=${2:-100}
kerb=${3:-target/release/kerb}
out="$run/evaluations.jsonl"
touch "$out"
mkdir -p "$run/eval"
for checkpoint in $(ls "$run"/checkpoints/episode_*.safetensors | sort -t_ -k2 -n); do
  for rules in standard seed-test; do
    if grep -q "\"checkpoint\":\"$checkpoint\".*\"rules\":\"$rules\"" "$out"; then continue; fi
    trained=$(basename "$checkpoint" .safetensors); trained=${trained#episode_}
    "$kerb" eval --checkpoint "$checkpoint" --episodes "$episodes" --seed 1000000 \
      --rules "$rules" --out "$run/eval/${rules}_${trained}.csv" 2>/dev/null >> "$out"
    tail -n 1 "$out" >&2
  done
done
python3 - "$out" "$run/evaluations.csv" <<'PY'
import csv, json, sys
rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
with open(sys.argv[2], "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["episode", "rules", "mean", "std", "min", "max", "episodes"])
    for r in rows:
        w.writerow([r["trained_episodes"], r["rules"], r["mean"], r["std"], r["min"], r["max"], r["episodes"]])
PY
