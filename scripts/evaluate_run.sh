#!/usr/bin/env bash
# Evaluates every periodic checkpoint of a `kerb train` run on fixed seeds, under `standard` and
# `seed-test` rules, as docs/RESULTS.md reports them.
#   scripts/evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY]
# Writes RUN_DIR/evaluations.jsonl (one summary line per checkpoint and rule set) and
# RUN_DIR/evaluations.csv (episode,rules,mean,std,min,max).
set -euo pipefail
run=${1:?usage: evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY]}
episodes=${2:-100}
kerb=${3:-target/release/kerb}
out="$run/evaluations.jsonl"
: > "$out"
for checkpoint in $(ls "$run"/checkpoints/episode_*.safetensors | sort -t_ -k2 -n); do
  for rules in standard seed-test; do
    "$kerb" eval --checkpoint "$checkpoint" --episodes "$episodes" --seed 1000000 \
      --rules "$rules" 2>/dev/null >> "$out"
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
