#!/usr/bin/env bash
# The paper's driving-world experiments (Section VI-D) on the default query database:
# H1 active vs random (oracle users), H2 noisy users, H3 different mode likelihoods p(m=M1).
# The database's quality report and contact sheet are written to OUT/querydb/.
# Usage: scripts/driving_experiments.sh [TRUTHS] [OUT]
set -euo pipefail
export OPENBLAS_NUM_THREADS=1
truths=${1:-5}
out=${2:-results/driving}
db=${DB:-data/queries-s2-n10000-seed0.npz}
rdyn=${RDYN:-.venv/bin/rdyn}
[ -f "$db" ] || "$rdyn" build-queries --n 10000 --subqueries 2 --seed 0 --out "$db"
mkdir -p "$out"
run() {  # name, then simulate options
  local name=$1; shift
  "$rdyn" simulate --world driving --database "$db" --truths "$truths" --seed 2 --threads 1 \
    --out "$out/$name" "$@" >"$out/$name.log" 2>&1
}
run oracle-volume --acquisition volume --user oracle --queries 100 &
run oracle-random --acquisition random --user oracle --queries 100 &
wait
run oracle-information --acquisition information --user oracle --queries 100 &
run noisy-information --acquisition information --user noisy --queries 100 &
wait
run noisy-volume --acquisition volume --user noisy --queries 100 &
run noisy-p0.3 --acquisition information --user noisy --queries 60 --mode-likelihood 0.3 &
wait
run noisy-p0.5 --acquisition information --user noisy --queries 60 --mode-likelihood 0.5 &
run noisy-p0.7 --acquisition information --user noisy --queries 60 --mode-likelihood 0.7 &
wait
s() { "$rdyn" summarize "$@"; }
"$rdyn" querydb-report "$db" --out "$out/querydb" >"$out/querydb.log" 2>&1 || echo "querydb-report failed, see $out/querydb.log"
{
  echo "Query database: $db ($(sed -n 's/.*"checksum": "\([0-9a-f]*\)".*/\1/p' "$out/querydb/querydb-report.json" | head -1))"
  echo
  echo "## H1: active vs random, oracle users"
  s "$out"/oracle-*/ --at 10,20,40,60,100 --plot "$out/h1-oracle.png" \
    --title "driving world, oracle users, $truths truths (mean ± SE)"
  echo "## H2: noisy users"
  s "$out"/noisy-information "$out"/noisy-volume --at 10,20,40,60,100 --plot "$out/h2-noisy.png" \
    --title "driving world, noisy users, $truths truths (mean ± SE)"
  echo "## H3: mode likelihood p(m=M1), noisy users, information gain"
  s "$out"/noisy-p0.3 "$out"/noisy-p0.5 "$out"/noisy-p0.7 --at 10,20,40,60 \
    --plot "$out/h3-mode-likelihood.png" --title "driving world, noisy users, p(m=M1) 0.3/0.5/0.7"
} >"$out/summary.md"
cat "$out/summary.md"
