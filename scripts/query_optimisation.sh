#!/usr/bin/env bash
# Issue 29 item 3: more information per answer from the queries themselves. On the same truths
# (noisy users, random features, k=2, s=2, d=5, M=1000, screened selection 128:256), for
# each seed: the paper's database of 10 000 queries (baseline), a database of 100 000, and
# queries optimised beyond the database (--optimise 3:256:50: L-BFGS-B in [-1, 1] from the
# selection's 3 best queries, on 256 posterior draws). Runs one at a time, one thread.
# Usage: scripts/query_optimisation.sh [TRUTHS] [SEEDS] [OUT]   (defaults: 30 truths,
# "101 102", results/query-optimisation)
# Environment (for test-sized runs): QUERIES (40), SAMPLES (1000), DATABASE_SIZE (10000),
# LARGE (100000), OPTIMISE (3:256:50), RDYN (.venv/bin/rdyn).
# Writes OUT/summary.md: per seed, r as reported and up to naming (mean ± SE, worst truth), the
# paired lead over the baseline, and the wall times.
set -euo pipefail
export OPENBLAS_NUM_THREADS=1
truths=${1:-30}
seeds=${2:-101 102}
out=${3:-results/query-optimisation}
queries=${QUERIES:-40}
samples=${SAMPLES:-1000}
small=${DATABASE_SIZE:-10000}
large=${LARGE:-100000}
optimise=${OPTIMISE:-3:256:50}
rdyn=${RDYN:-.venv/bin/rdyn}
mkdir -p "$out"
run() {  # seed name extra-options...
  local seed=$1 name=$2
  shift 2
  "$rdyn" simulate --world random --acquisition information --user noisy --modes 2 \
    --subqueries 2 --features 5 --queries "$queries" --samples "$samples" --truths "$truths" \
    --seed "$seed" --threads 1 --screen 128:256 "$@" --out "$out/s$seed/$name" \
    >"$out/s$seed-$name.log" 2>&1
}
checkpoints=$(printf '%s\n' 10 20 40 60 100 | awk -v q="$queries" '$1 <= q' | paste -sd, -)
[ -n "$checkpoints" ] || checkpoints=$queries
: >"$out/summary.md"
for seed in $seeds; do
  run "$seed" "db$small" --database-size "$small"
  run "$seed" "db$large" --database-size "$large"
  run "$seed" optimised --database-size "$small" --optimise "$optimise"
  dirs=("$out/s$seed/db$large" "$out/s$seed/optimised")
  {
    echo "## Seed $seed, $truths truths, $queries queries, M = $samples, noisy users"
    echo
    echo "### r as reported"
    echo
    "$rdyn" summarize "$out/s$seed/db$small" "${dirs[@]}" --at "$checkpoints" \
      --against "$out/s$seed/db$small"
    echo
    echo "### r up to naming"
    echo
    "$rdyn" summarize "$out/s$seed/db$small" "${dirs[@]}" --at "$checkpoints" \
      --against "$out/s$seed/db$small" --up-to-naming
    echo
  } >>"$out/summary.md"
done
cat "$out/summary.md"
