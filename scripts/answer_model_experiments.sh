#!/usr/bin/env bash
# Issue 29's answer models, measured (docs/core.md, "Answer models"): the lapse rate ε of the
# model against oracle users lapsing 10 % / 20 % of the time and noisy users, and the weak
# answer "about the same" (δ = 0.75) against A/B answers with noisy users. Random features,
# k=2, s=2, d=5, information gain with --screen 128:256, one run at a time, one thread.
# Usage: scripts/answer_model_experiments.sh [TRUTHS] [SEED] [OUT]   (defaults: 30 truths,
# seed 101, results/answer-models)
# Environment (for test-sized runs): QUERIES (40), DATABASE_SIZE (10000), SAMPLES (1000),
# SCREEN (128:256), RDYN (.venv/bin/rdyn). Writes OUT/summary.md (r as reported, mean ± SE,
# worst truth, wall times; results.csv of every run holds rn_* = r up to naming).
set -euo pipefail
export OPENBLAS_NUM_THREADS=1
truths=${1:-30}
seed=${2:-101}
out=${3:-results/answer-models}
rdyn=${RDYN:-.venv/bin/rdyn}
mkdir -p "$out"
run() {
  name=$1
  shift
  "$rdyn" simulate --world random --modes 2 --subqueries 2 --features 5 \
    --acquisition information --queries "${QUERIES:-40}" --database-size "${DATABASE_SIZE:-10000}" \
    --samples "${SAMPLES:-1000}" --screen "${SCREEN:-128:256}" --truths "$truths" --seed "$seed" \
    --threads 1 --quiet "$@" --out "$out/$name" >"$out/$name.log" 2>&1
}
run noisy --user noisy
run noisy-same --user noisy --weak-answers --delta 0.75
for eps in 0.05 0.1; do run "noisy-eps$eps" --user noisy --lapse "$eps"; done
for lapse in 0.1 0.2; do
  run "lapse$lapse" --user oracle --user-lapse "$lapse"
  for eps in 0.05 "$lapse"; do
    run "lapse$lapse-eps$eps" --user oracle --user-lapse "$lapse" --lapse "$eps"
  done
done
"$rdyn" summarize "$out"/*/ --at 10,20,40 >"$out/summary.md"
cat "$out/summary.md"
