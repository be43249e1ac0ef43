#!/usr/bin/env bash
# Reports a finished `kerb train` run the way docs/RESULTS.md does: its validation-selected
# checkpoint (`best.safetensors`) on the 100 test tracks under `standard` and `seed-test` rules,
# its data copied into docs/results, and its learning curve drawn.
#   scripts/report_run.sh RUN_DIR NAME [KERB_BINARY]
# Writes docs/results/NAME_episodes.csv (the training log), NAME_validation.csv (the in-training
# validations), NAME_test_standard.csv and NAME_test_seed_test.csv (per test episode) and
# NAME_curve.png (training returns, the in-training validations, the selected checkpoint's
# test mean), then prints the summary lines (scripts/eval_summary.py). EVAL_EPISODES (default
# 100) shortens the test evaluations for a trial of the script itself.
set -euo pipefail
run=${1:?usage: report_run.sh RUN_DIR NAME [KERB_BINARY]}
name=${2:?usage: report_run.sh RUN_DIR NAME [KERB_BINARY]}
kerb=${3:-target/release/kerb}
out=docs/results
best="$run/checkpoints/best.safetensors"
# The episode of the best validation mean (the first of equals, as the run keeps it).
best_episode=$(awk -F, 'NR > 1 && (NR == 2 || $4 > mean) { mean = $4; episode = $1 } END { print episode }' \
  "$run/training_evaluations.csv")
echo "$name: best validation at episode $best_episode"
cp "$run/episodes.csv" "$out/${name}_episodes.csv"
cp "$run/training_evaluations.csv" "$out/${name}_validation.csv"
for rules in standard seed-test; do
  "$kerb" eval --checkpoint "$best" --episodes "${EVAL_EPISODES:-100}" --seed 1000000 --rules "$rules" \
    --out "$out/${name}_test_${rules//-/_}.csv" 2>/dev/null | tail -n 1
done
"$kerb" plot --run "$run" --reference 900 --reference-label "solved (mean of 100 standard episodes)" \
  --title "kerb preset, run $name" --out "$out/${name}_curve.png" \
  --eval-csv "$best_episode=$out/${name}_test_standard.csv" \
  --eval-label "test tracks, the selected checkpoint (mean ± std)" >/dev/null
scripts/eval_summary.py "$out/${name}_test_standard.csv" "$out/${name}_test_seed_test.csv"
