#!/usr/bin/env bash
# The paper's random-feature comparison (Section VI-C/D): 3 acquisitions x 2 samplers,
# k=2, s=2, d=5, 10 000 queries with features uniform in [-1, 1], oracle users.
# Usage: scripts/paper_experiments.sh [TRUTHS] [SEED] [OUT]   (defaults: 30 truths, seed 1,
# results/paper; two runs at a time, one thread each)
# Environment (for test-sized runs): QUERIES (100), DATABASE_SIZE (10000), SAMPLES (1000),
# SAMPLERS ("smc mh"), MODE_BIAS=1 adds --mode-bias, PRIOR_BOUND=B passes --prior-bound B
# (default 5; 1 = runs before issue 15), MODE_JUMPS=0 passes --no-mode-jumps (the SMC's
# mode jumps are on by default since issue 15), TARGET=T passes --target T (information gain's
# target: all, alpha, auto or naming; the other acquisitions ignore it), SCREEN (0: every query
# scored on all M, as the recorded figures; 128:256 is rdyn simulate's default since issue 31),
# RDYN (.venv/bin/rdyn).
# Writes OUT/summary.md (mean ± SE, worst truth, wall times), OUT/comparison.png (means) and
# OUT/truths.png (one thin line per truth, mean bold), and OUT/diagnosis.md for the truths
# whose final r stays below 0.3.
set -euo pipefail
export OPENBLAS_NUM_THREADS=1  # two runs share the 2 cores; no BLAS threads on top
truths=${1:-30}
seed=${2:-1}
out=${3:-results/paper}
queries=${QUERIES:-100}
dbsize=${DATABASE_SIZE:-10000}
samples=${SAMPLES:-1000}
samplers=${SAMPLERS:-smc mh}
screen=${SCREEN:-0}
bias=()
[ "${MODE_BIAS:-0}" = 1 ] && bias=(--mode-bias)
[ -n "${PRIOR_BOUND:-}" ] && bias+=(--prior-bound "$PRIOR_BOUND")
[ "${MODE_JUMPS:-1}" = 0 ] && bias+=(--no-mode-jumps)
[ -n "${TARGET:-}" ] && bias+=(--target "$TARGET")
rdyn=${RDYN:-.venv/bin/rdyn}
mkdir -p "$out"
run() {
  "$rdyn" simulate --world random --acquisition "$1" --sampler "$2" --user oracle \
    --modes 2 --subqueries 2 --features 5 --queries "$queries" --database-size "$dbsize" \
    --samples "$samples" --truths "$truths" --seed "$seed" --threads 1 --screen "$screen" \
    ${bias[@]+"${bias[@]}"} --out "$out/$2-$1" >"$out/$2-$1.log" 2>&1
}
dirs=()
for sampler in $samplers; do
  run information "$sampler" & run volume "$sampler" & wait
  run random "$sampler"
  dirs+=("$out/$sampler"-*/)
done
checkpoints=$(printf '%s\n' 10 20 40 60 100 | awk -v q="$queries" '$1 <= q' | paste -sd, -)
[ -n "$checkpoints" ] || checkpoints=$queries
title="random features, k=2 s=2 d=5, oracle users, $truths truths, seed $seed"
[ "${MODE_BIAS:-0}" = 1 ] && title="$title, mode bias"
[ -n "${PRIOR_BOUND:-}" ] && title="$title, prior bound $PRIOR_BOUND"
[ "${MODE_JUMPS:-1}" = 0 ] && title="$title, no mode jumps"
[ -n "${TARGET:-}" ] && title="$title, target $TARGET"
{
  echo "Seed $seed, $truths truths, $queries queries, database $dbsize, M = $samples${TARGET:+, target of information gain: $TARGET}"
  echo
  "$rdyn" summarize "${dirs[@]}" --at "$checkpoints" --plot "$out/comparison.png" \
    --curves "$out/truths.png" --title "$title (mean ± SE)"
} >"$out/summary.md"
for dir in "${dirs[@]}"; do
  echo "## $(basename "$dir")"
  "$rdyn" diagnose "$dir" --below 0.3
  echo
done >"$out/diagnosis.md"
cat "$out/summary.md"
