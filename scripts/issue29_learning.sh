#!/usr/bin/env bash
# Issue 29's learning figures with noisy users at 40 queries, on truths of seeds chosen after
# the code (default 2901 2902 2903, TRUTHS=10 each: 30 truths), two runs at a time:
#   base      random features, the database of 10 000 (information gain, screened 128:256)
#   naming3   the same with --target naming --naming-weight 3
#   optimised the same with queries optimised beyond the database (--optimise 3:256:50)
#   weak      the database with the "about the same" answer (--weak-answers, default δ)
#   driving   the driving world's default database
#   ceiling   scripts/ceiling_selector.py: a selector that knows the truth (binary answers)
#   dceiling  the same in the driving world
# Usage: scripts/issue29_learning.sh [OUT] (default results/issue29); RUNS="base driving" picks.
# Environment (test-sized runs): SEEDS, TRUTHS (10), QUERIES (40), SAMPLES (1000),
# DATABASE_SIZE (10000, random features), SCREEN (128:256), DB (the driving database), PY.
# Writes OUT/<run>-<seed>/ per run and OUT/summary.md (scripts/issue29_table.py).
set -euo pipefail
export OPENBLAS_NUM_THREADS=1
out=${1:-results/issue29}
seeds=${SEEDS:-2901 2902 2903}
truths=${TRUTHS:-10}
queries=${QUERIES:-40}
runs=${RUNS:-base naming3 optimised weak driving ceiling dceiling}
samples=${SAMPLES:-1000}
size=${DATABASE_SIZE:-10000}
screen=${SCREEN:-128:256}
py=${PY:-.venv/bin/python}
db=${DB:-data/queries-s2-n10000-seed0.npz}
mkdir -p "$out"
common=(--truths "$truths" --samples "$samples" --threads 1 --user noisy --queries "$queries"
  --acquisition information --screen "$screen" --database-size "$size" --quiet)
job() {  # name seed
  local name=$1 seed=$2 dir="$out/$1-$2" extra=()
  case $name in
    base) extra=(--world random) ;;
    naming3) extra=(--world random --no-evidence --target naming --naming-weight 3) ;;
    optimised) extra=(--world random --no-evidence --optimise 3:256:50) ;;
    weak) extra=(--world random --no-evidence --weak-answers) ;;
    driving) extra=(--world driving --database "$db" --no-evidence) ;;
    ceiling|dceiling)
      mkdir -p "$dir"
      [ "$name" = dceiling ] && extra=(--database "$db")
      "$py" scripts/ceiling_selector.py --truths "$truths" --seed "$seed" --queries "$queries" \
        --samples "$samples" --database-size "$size" "${extra[@]}" --out "$dir/results.csv" \
        > "$dir/log.txt"
      return ;;
  esac
  "$py" -m app.cli simulate "${common[@]}" "${extra[@]}" --seed "$seed" --out "$dir" \
    > "$dir.log" 2>&1
}
pids=()
for name in $runs; do
  for seed in $seeds; do
    job "$name" "$seed" &
    pids+=($!)
    if [ "${#pids[@]}" -ge 2 ]; then wait "${pids[0]}"; pids=("${pids[@]:1}"); fi
  done
done
wait
args=()
for name in $runs; do args+=("$name=$out/$name-*/results.csv"); done
"$py" scripts/issue29_table.py --at "$queries" "${args[@]}" | tee "$out/summary.md"
