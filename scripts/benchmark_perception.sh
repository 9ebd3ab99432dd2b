#!/usr/bin/env bash
# BICNet for the landing benchmark's protocol (docs/benchmark.md): trained on the train split's
# sites (Nightingale, Kingfisher), best.pt chosen on the validation site (Osprey, held-out
# seed), so that perception has not seen Osprey, as it has not seen the test site Sandpiper.
# The shipped default checkpoint is the NKO model (hires head), which was trained on Osprey too.
#
# The paper's topology in the regime of the paper-topology NKO run (perception.experiments.REGIME
# but head="official", 90 epochs). Resumable: run it again after an interruption, or with
# STOP_AFTER=N to end a sitting after N more epochs.
# On this 2-core CPU: ~3 min of rendering and 62 min of training (480 frames x 90 epochs,
# median 13.2 images/s). Writes perception/weights/bicnet_benchmark.pt at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data}
OUT=${OUT:-runs/nk}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher; do
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$DATA/$site" --workers "$WORKERS"
done
"$BIN" generate --site osprey --frames 32 --seed 1 --out "$DATA/osprey_val" --workers "$WORKERS"
resume=()
[ -f "$OUT/last.pt" ] && resume=(--resume)
"$BIN" train --train "$DATA/nightingale" "$DATA/kingfisher" --val "$DATA/osprey_val" \
    --out "$OUT" --epochs 90 --loss-resolution full --channels-last --select auroc \
    --dropout 0.1 ${STOP_AFTER:+--stop-after "$STOP_AFTER"} "${resume[@]}"
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish and ship
    exit 0
fi
commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
"$BIN" ship-checkpoint "$OUT/best.pt" --out perception/weights/bicnet_benchmark.pt \
    --provenance "bash scripts/benchmark_perception.sh (commit $commit): train on nightingale + kingfisher, best.pt by validation AUROC on osprey_val, full loss, channels_last, dropout 0.1, official head, 90 epochs"
