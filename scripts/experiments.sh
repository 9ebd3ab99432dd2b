#!/usr/bin/env bash
# The paper's experiments on the project's synthetic sites, end to end (resumable):
#   1. render the datasets (240 survey frames per site, the 42-frame TAG descent);
#   2. train NKO (15 epochs, the shipped default), NKO on roughness-only labels and KOS
#      (8 epochs each), 256 px;
#   3. evaluate (8 MC samples) and write docs/results/experiment{1,2}.{json,md,png}.
# Every step resumes where an interrupted run stopped. On a 2-core CPU: about 6 min of
# rendering, 25-40 min for NKO and 15-25 min for each other run, 10 min of evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data}
RUNS=${RUNS:-runs}
OUT=${OUT:-docs/results}
FRAMES=${FRAMES:-240}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher osprey sandpiper; do
    "$BIN" generate --site "$site" --frames "$FRAMES" --seed 0 --out "$DATA/$site" --workers "$WORKERS"
done
"$BIN" generate --site nightingale --trajectory tag --frames 42 --seed 0 --out "$DATA/tag" --workers "$WORKERS"
"$BIN" experiments --data-root "$DATA" --runs "$RUNS" --out "$OUT" ${EPOCHS:+--epochs "$EPOCHS"}
