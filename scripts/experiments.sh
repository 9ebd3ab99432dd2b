#!/usr/bin/env bash
# The paper's experiments on the project's synthetic sites, end to end (resumable):
#   1. render the datasets (240 survey frames per site, 32 validation frames per site on
#      other terrain seeds, the 42-frame TAG descent);
#   2. train NKO (the shipped default), NKO on roughness-only labels and KOS, 256 px, the
#      regime of perception.experiments.REGIME (the hires head, 60 epochs); best.pt chosen on
#      the validation frames;
#   3. evaluate (8 MC samples) and write docs/results/experiment{1,2}.{json,md,png}.
# Every step resumes where an interrupted run stopped (a run may be spread over sittings:
# interrupt it and run the script again). On a 2-core CPU: about 7 min of rendering, about
# 70 s per epoch of each run (docs/training.md), 10 min of evaluation. RESULTS=... limits
# the rows (e.g. RESULTS=sandpiper/slope_roughness,tag/nko trains only NKO).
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
# validation: held-out terrain seeds of every site that some run trains on (best.pt is chosen here)
for site in nightingale kingfisher osprey sandpiper; do
    "$BIN" generate --site "$site" --frames "${VAL_FRAMES:-32}" --seed 1 --out "$DATA/${site}_val" --workers "$WORKERS"
done
"$BIN" generate --site nightingale --trajectory tag --frames 42 --seed 0 --out "$DATA/tag" --workers "$WORKERS"
"$BIN" experiments --data-root "$DATA" --runs "$RUNS" --out "$OUT" ${EPOCHS:+--epochs "$EPOCHS"} ${RESULTS:+--results "$RESULTS"}
