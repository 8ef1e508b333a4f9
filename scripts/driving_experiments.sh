#!/usr/bin/env bash
# The paper's driving-world experiments (Section VI-D) on the default query database:
# H1 active vs random (oracle users), H2 noisy users, H3 different mode likelihoods p(m=M1).
# The database's quality report and contact sheet are written to OUT/querydb/.
# Usage: scripts/driving_experiments.sh [TRUTHS] [SEED] [OUT]   (defaults: 30 truths, seed 2,
# results/driving; two runs at a time, one thread each)
# Environment (for test-sized runs): QUERIES (100; the H3 runs use 60 or QUERIES if smaller),
# SAMPLES (1000), MODE_BIAS=1 adds --mode-bias, PRIOR_BOUND=B passes --prior-bound B (default 5;
# 1 = runs before issue 15), MODE_JUMPS=0 passes --no-mode-jumps (on by default since issue 15),
# DB (data/queries-s2-n10000-seed0.npz), SCREEN (0: every query scored on all M, as the
# recorded figures; 128:256 is rdyn simulate's default since issue 31),
# RDYN (.venv/bin/rdyn), JOBS (2: runs at a time; 1 runs them one after another).
# Writes OUT/summary.md (mean ± SE, worst truth, wall times), OUT/h*.png (means),
# OUT/h*-truths.png (one thin line per truth, mean bold) and OUT/diagnosis.md for the truths
# whose final r stays below 0.3.
set -euo pipefail
export OPENBLAS_NUM_THREADS=1  # two runs share the 2 cores; no BLAS threads on top
truths=${1:-30}
seed=${2:-2}
out=${3:-results/driving}
queries=${QUERIES:-100}
h3_queries=$((queries < 60 ? queries : 60))
samples=${SAMPLES:-1000}
jobs=${JOBS:-2}
screen=${SCREEN:-0}
db=${DB:-data/queries-s2-n10000-seed0.npz}
rdyn=${RDYN:-.venv/bin/rdyn}
bias=()
[ "${MODE_BIAS:-0}" = 1 ] && bias=(--mode-bias)
[ -n "${PRIOR_BOUND:-}" ] && bias+=(--prior-bound "$PRIOR_BOUND")
[ "${MODE_JUMPS:-1}" = 0 ] && bias+=(--no-mode-jumps)
[ -f "$db" ] || "$rdyn" build-queries --n 10000 --subqueries 2 --seed 0 --out "$db"
mkdir -p "$out"
run() {  # name, then simulate options
  local name=$1; shift
  "$rdyn" simulate --world driving --database "$db" --truths "$truths" --seed "$seed" \
    --samples "$samples" --threads 1 --screen "$screen" ${bias[@]+"${bias[@]}"} \
    --out "$out/$name" "$@" \
    >"$out/$name.log" 2>&1
}
pair() {  # two runs, "name options..." each, at the same time unless JOBS=1
  local a=$1 b=$2
  if [ "$jobs" -ge 2 ]; then
    # shellcheck disable=SC2086
    run $a & run $b & wait
  else
    # shellcheck disable=SC2086
    run $a; run $b
  fi
}
pair "oracle-volume --acquisition volume --user oracle --queries $queries" \
  "oracle-random --acquisition random --user oracle --queries $queries"
pair "oracle-information --acquisition information --user oracle --queries $queries" \
  "noisy-information --acquisition information --user noisy --queries $queries"
pair "noisy-volume --acquisition volume --user noisy --queries $queries" \
  "noisy-p0.3 --acquisition information --user noisy --queries $h3_queries --mode-likelihood 0.3"
pair "noisy-p0.5 --acquisition information --user noisy --queries $h3_queries --mode-likelihood 0.5" \
  "noisy-p0.7 --acquisition information --user noisy --queries $h3_queries --mode-likelihood 0.7"
checkpoints() {  # the paper's checkpoints up to $1
  local c
  c=$(printf '%s\n' 10 20 40 60 100 | awk -v q="$1" '$1 <= q' | paste -sd, -)
  echo "${c:-$1}"
}
at=$(checkpoints "$queries")
at3=$(checkpoints "$h3_queries")
for dir in "$out"/oracle-* "$out"/noisy-*; do
  [ -d "$dir" ] || continue
  "$rdyn" diagnose "$dir" --below 0.3 >"$dir.diagnosis.txt"
done
s() { "$rdyn" summarize "$@"; }
"$rdyn" querydb-report "$db" --out "$out/querydb" >"$out/querydb.log" 2>&1 || echo "querydb-report failed, see $out/querydb.log"
note="$truths truths, seed $seed"
[ "${MODE_BIAS:-0}" = 1 ] && note="$note, mode bias"
[ -n "${PRIOR_BOUND:-}" ] && note="$note, prior bound $PRIOR_BOUND"
[ "${MODE_JUMPS:-1}" = 0 ] && note="$note, no mode jumps"
{
  echo "Query database: $db ($(sed -n 's/.*"checksum": "\([0-9a-f]*\)".*/\1/p' "$out/querydb/querydb-report.json" 2>/dev/null | head -1))"
  echo "Seed $seed, $truths truths, $queries queries (H3: $h3_queries), M = $samples"
  echo
  echo "## H1: active vs random, oracle users"
  s "$out"/oracle-*/ --at "$at" --plot "$out/h1-oracle.png" --curves "$out/h1-oracle-truths.png" \
    --title "driving world, oracle users, $note (mean ± SE)"
  echo
  echo "## H2: noisy users"
  s "$out"/noisy-information "$out"/noisy-volume --at "$at" --plot "$out/h2-noisy.png" \
    --curves "$out/h2-noisy-truths.png" --title "driving world, noisy users, $note (mean ± SE)"
  echo
  echo "## H3: mode likelihood p(m=M1), noisy users, information gain"
  s "$out"/noisy-p0.3 "$out"/noisy-p0.5 "$out"/noisy-p0.7 --at "$at3" \
    --plot "$out/h3-mode-likelihood.png" --curves "$out/h3-mode-likelihood-truths.png" \
    --title "driving world, noisy users, p(m=M1) 0.3/0.5/0.7, $note"
} >"$out/summary.md"
for dir in "$out"/oracle-* "$out"/noisy-*; do
  [ -d "$dir" ] || continue
  echo "## $(basename "$dir")"
  cat "$dir.diagnosis.txt"
  echo
done >"$out/diagnosis.md"
rm -f "$out"/*.diagnosis.txt
cat "$out/summary.md"
