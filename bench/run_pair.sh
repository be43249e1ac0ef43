#!/usr/bin/env bash
# Whole-run wall time of two `kerb train` runs in one sitting, on a host whose speed drifts
# (this one's halves within an hour at times): the runs take turns in slices of SLICE seconds,
# so both see the same host on average. A slice ends with SIGTERM, on which a run keeps its
# last episode boundary and `kerb train --resume` continues it exactly; the episode a slice
# cuts is played again in the next one, which both runs pay once per slice.
#
# Usage: bench/run_pair.sh OUT_DIR "TRAIN_ARGS_A" "TRAIN_ARGS_B"
#   e.g. bench/run_pair.sh /tmp/pair "--preset kerb --seed 3" \
#          "--preset kerb --seed 3 --episodes 1500 --set update_shards=1 --set early_stop_patience=null --set skipped_tile_penalty=0 --threads 1"
# Settings (environment): KERB (binary, default target/release/kerb), KERB_B (run b's binary,
# default KERB: another commit's build, to time today's code against that day's), SLICE
# (seconds, default 300), SLICE_B (run b's slice, default SLICE: make it the expected ratio of
# the runs times SLICE so that both end near the same time; once one has ended the other runs
# on alone).
# Writes OUT_DIR/a and OUT_DIR/b (the run directories) and OUT_DIR/{a,b}.slices ("wall user
# system" per slice); prints each run's slices, wall (their sum), CPU time and cores busy, and
# the ratio of the walls, b over a.
set -euo pipefail

KERB=${KERB:-target/release/kerb}
declare -A binary=([a]=$KERB [b]=${KERB_B:-$KERB})
SLICE=${SLICE:-300}
declare -A slice_seconds=([a]=$SLICE [b]=${SLICE_B:-$SLICE})
out=${1:?usage: run_pair.sh OUT_DIR TRAIN_ARGS_A TRAIN_ARGS_B}
declare -A args=([a]=${2:?usage: run_pair.sh OUT_DIR TRAIN_ARGS_A TRAIN_ARGS_B} [b]=${3:?usage: run_pair.sh OUT_DIR TRAIN_ARGS_A TRAIN_ARGS_B})
declare -A finished=([a]=0 [b]=0)
mkdir -p "$out"

# One slice of run NAME; sets finished[NAME]=1 when the run ended by itself.
slice() {
  local name=$1 dir="$out/$1" rc=0
  local command=("${binary[$name]}" train --quiet)
  if [ -f "$dir/run.json" ]; then
    command+=(--resume "$dir")
  else
    # The run's own arguments, split on spaces as given.
    read -r -a own <<< "${args[$name]}"
    command+=("${own[@]}" --out "$dir")
  fi
  /usr/bin/time --quiet -f "%e %U %S" -o "$out/$name.slice" timeout -s TERM "${slice_seconds[$name]}" "${command[@]}" || rc=$?
  cat "$out/$name.slice" >> "$out/$name.slices"
  case $rc in
    0) finished[$name]=1 ;;
    124) ;; # timeout's status: the slice ran out and the run stopped at its boundary
    *) echo "run $name failed with status $rc" >&2; exit "$rc" ;;
  esac
}

while [ "${finished[a]}" = 0 ] || [ "${finished[b]}" = 0 ]; do
  for name in a b; do
    if [ "${finished[$name]}" = 0 ]; then
      slice "$name"
      echo "$name: slice $(wc -l < "$out/$name.slices") done $(date -Is)" >&2
    fi
  done
done

for name in a b; do
  awk -v name="$name" '{ wall += $1; cpu += $2 + $3 } END {
    printf "%s: %d slices, wall %.0f s, CPU %.0f s (%.2f cores)\n", name, NR, wall, cpu, cpu / wall }' "$out/$name.slices"
done
awk 'FNR == 1 { file++ } { wall[file] += $1 } END { printf "wall b / a: %.2f\n", wall[2] / wall[1] }' \
  "$out/a.slices" "$out/b.slices"
