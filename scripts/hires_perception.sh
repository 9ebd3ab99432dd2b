#!/usr/bin/env bash
# BICNet with the higher-resolution head (BICNet(head="hires"), docs/training.md) on the paper's
# NKO experiment: trained on Nightingale + Kingfisher + Osprey (seed 0, 240 frames each),
# best.pt chosen by validation AUROC on held-out seeds of those sites (<site>_val, seed 1, 32
# frames each), never on Sandpiper. Otherwise the regime of perception.experiments.REGIME
# (every label pixel, channels_last, dropout 0.1), 60 epochs.
#
# Resumable: run it again after an interruption, or with STOP_AFTER=N to end a sitting after N
# more epochs. On this 2-core CPU: ~7 min of rendering and 71 min of training (720 frames x 60
# epochs, median 11.5 images/s). Writes the shipped default,
# perception/weights/bicnet_default.pt, at the end (bicnet_hires.pt until this head became
# the default; the official topology's NKO run is now bicnet_official.pt).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data}
OUT=${OUT:-runs/hires/nko}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$DATA/$site" --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$DATA/${site}_val" --workers "$WORKERS"
done
BIN="$BIN" bash scripts/train_nko.sh "$DATA" "$OUT"
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish and ship
    exit 0
fi
commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
"$BIN" ship-checkpoint "$OUT/best.pt" --out perception/weights/bicnet_default.pt \
    --provenance "bash scripts/hires_perception.sh (commit $commit): BICNet head=hires, train on nightingale + kingfisher + osprey, best.pt by validation AUROC on <site>_val (seed 1), regime of perception.experiments.REGIME, 60 epochs"
