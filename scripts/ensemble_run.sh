#!/usr/bin/env bash
# Evaluates a finished `kerb train` run's three best checkpoints as an ensemble (docs/RESULTS.md,
# "An ensemble of each run's three best checkpoints") beside its selected checkpoint alone.
#   scripts/ensemble_run.sh RUN_DIR NAME [KERB_BINARY]
# The members are the checkpoints of the three highest in-training validation means (the first
# of equals first, as the run keeps its best). Both policies play 200 held-out validation tracks
# (from seed 2,000,300, which no selection uses) and the 100 test tracks under `standard` rules,
# the ensemble the test tracks under `seed-test` rules too. Writes docs/results/NAME_heldout_
# {single,ensemble}.csv, NAME_test_{single,ensemble}_standard.csv and
# NAME_test_ensemble_seed_test.csv, then prints the members and one summary line per file
# (scripts/eval_summary.py). THREADS (default 2) is passed to `kerb eval` (speed only);
# EVAL_EPISODES shortens every evaluation to that many episodes, for a trial of the script itself.
set -euo pipefail
run=${1:?usage: ensemble_run.sh RUN_DIR NAME [KERB_BINARY]}
name=${2:?usage: ensemble_run.sh RUN_DIR NAME [KERB_BINARY]}
kerb=${3:-target/release/kerb}
out=docs/results
# Rows of the validation log by mean, highest first; equal means keep their episode order.
mapfile -t members < <(tail -n +2 "$run/training_evaluations.csv" | sort -t, -k4,4gr -k1,1n -s |
  head -n 3 | cut -d, -f1)
[ "${#members[@]}" = 3 ] || { echo "$run has fewer than 3 validations" >&2; exit 1; }
echo "$name: members (episodes) ${members[*]}"
checkpoint() { echo "$run/checkpoints/episode_$1.safetensors"; }
single=(--checkpoint "$(checkpoint "${members[0]}")")
ensemble=("${single[@]}" --ensemble "$(checkpoint "${members[1]}")" --ensemble "$(checkpoint "${members[2]}")")
evaluate() { # FILE RULES SEED EPISODES POLICY...
  local file=$1 rules=$2 seed=$3 episodes=${EVAL_EPISODES:-$4}
  shift 4
  "$kerb" eval "$@" --episodes "$episodes" --seed "$seed" --rules "$rules" --threads "${THREADS:-2}" \
    --out "$out/$file" 2>/dev/null | tail -n 1
}
evaluate "${name}_heldout_single.csv" standard 2000300 200 "${single[@]}"
evaluate "${name}_heldout_ensemble.csv" standard 2000300 200 "${ensemble[@]}"
evaluate "${name}_test_single_standard.csv" standard 1000000 100 "${single[@]}"
evaluate "${name}_test_ensemble_standard.csv" standard 1000000 100 "${ensemble[@]}"
evaluate "${name}_test_ensemble_seed_test.csv" seed-test 1000000 100 "${ensemble[@]}"
for f in heldout_single heldout_ensemble test_single_standard test_ensemble_standard test_ensemble_seed_test; do
  printf '%s: ' "$f"
  scripts/eval_summary.py "$out/${name}_$f.csv"
done
