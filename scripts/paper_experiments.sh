#!/usr/bin/env bash
# The paper's random-feature comparison (Section VI-C/D): 3 acquisitions x 2 samplers,
# k=2, s=2, d=5, 10 000 queries with features uniform in [-1, 1], oracle users.
# Usage: scripts/paper_experiments.sh [TRUTHS] [OUT]   (two runs at a time, one thread each)
set -euo pipefail
export OPENBLAS_NUM_THREADS=1  # two runs share the 2 cores; no BLAS threads on top
truths=${1:-10}
out=${2:-results/paper}
rdyn=${RDYN:-.venv/bin/rdyn}
mkdir -p "$out"
run() {
  "$rdyn" simulate --world random --acquisition "$1" --sampler "$2" --user oracle \
    --modes 2 --subqueries 2 --features 5 --queries 100 --database-size 10000 \
    --truths "$truths" --seed 1 --threads 1 --out "$out/$2-$1" >"$out/$2-$1.log" 2>&1
}
for sampler in smc mh; do
  run information "$sampler" & run volume "$sampler" & wait
  run random "$sampler"
done
"$rdyn" summarize "$out"/smc-*/ "$out"/mh-*/ --plot "$out/comparison.png" \
  --title "random features, k=2 s=2 d=5, oracle users, $truths truths (mean ± SE)" \
  >"$out/summary.md"
cat "$out/summary.md"
