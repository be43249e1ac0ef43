#!/usr/bin/env bash
# Evaluates every periodic checkpoint of a `kerb train` run on fixed seeds, as docs/NOTEBOOK.md
# reports them.
#   scripts/evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY] [SPLIT] [ACTION_REPEAT]
# SPLIT `test` (the default): the 100 test tracks from seed 1,000,000, under `standard` and
# `seed-test` rules. Appends to RUN_DIR/evaluations.jsonl (one summary line per checkpoint and
# rule set; pairs already there are skipped, so it can be rerun as training goes on), rewrites
# RUN_DIR/evaluations.csv (episode,rules,mean,std,min,max,episodes), and keeps each
# evaluation's per-episode CSV as RUN_DIR/eval/RULES_EPISODE.csv (for `kerb plot --eval-csv`).
# SPLIT `validation`: tracks from seed 2,000,000 (disjoint from the test tracks), `standard`
# only, into RUN_DIR/validation.{jsonl,csv} and RUN_DIR/eval_validation/; the checkpoint with
# the best validation mean is the one to report on the test tracks.
# ACTION_REPEAT: env frames per decision under `standard` rules (default: each checkpoint's own
# `eval_action_repeat`, else its `action_repeat`).
set -euo pipefail
run=${1:?usage: evaluate_run.sh RUN_DIR [EPISODES] [KERB_BINARY] [test|validation] [ACTION_REPEAT]}
episodes=${2:-100}
kerb=${3:-target/release/kerb}
split=${4:-test}
repeat=(${5:+--action-repeat "$5"})
case "$split" in
  test) seed=1000000; rule_sets="standard seed-test"; name=evaluations; per_episode="$run/eval" ;;
  validation) seed=2000000; rule_sets="standard"; name=validation; per_episode="$run/eval_validation" ;;
  *) echo "SPLIT must be test or validation, not $split" >&2; exit 2 ;;
esac
out="$run/$name.jsonl"
touch "$out"
mkdir -p "$per_episode"
for checkpoint in $(ls "$run"/checkpoints/episode_*.safetensors | sort -t_ -k2 -n); do
  for rules in $rule_sets; do
    if grep -q "\"checkpoint\":\"$checkpoint\".*\"rules\":\"$rules\"" "$out"; then continue; fi
    trained=$(basename "$checkpoint" .safetensors); trained=${trained#episode_}
    "$kerb" eval --checkpoint "$checkpoint" --episodes "$episodes" --seed "$seed" \
      --rules "$rules" "${repeat[@]}" --out "$per_episode/${rules}_${trained}.csv" 2>/dev/null >> "$out"
    tail -n 1 "$out" >&2
  done
done
python3 - "$out" "$run/$name.csv" <<'PY'
import csv, json, sys
rows = [json.loads(line) for line in open(sys.argv[1]) if line.strip()]
with open(sys.argv[2], "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["episode", "rules", "mean", "std", "min", "max", "episodes"])
    for r in rows:
        w.writerow([r["trained_episodes"], r["rules"], r["mean"], r["std"], r["min"], r["max"], r["episodes"]])
best = max((r for r in rows if r["rules"] == "standard"), key=lambda r: r["mean"], default=None)
if best:
    print(f"best standard mean: {best['mean']:.1f} ± {best['std']:.1f} at episode {best['trained_episodes']}")
PY
