#!/usr/bin/env bash
# BICNet trained on the suns the benchmark flies. The env draws its suns from 30-75 deg; the
# NKO datasets of scripts/hires_perception.sh span 20-70. The candidate regime of
# docs/training.md (hires head, lr 3e-3, dropout 0.1, 60 epochs, best.pt by validation AUROC)
# on the same sites and seeds rendered with --sun-incidence 20 80 (legacy look): Nightingale +
# Kingfisher + Osprey (seed 0, 240 frames each), validation on held-out seeds (<site>_val, seed
# 1, 32 frames, 20-80 deg), never on Sandpiper. <site>_hisun (seed 1, 32 frames, 70-80 deg) are
# the high-sun frames the comparison reads.
#
# Resumable (STOP_AFTER=N ends a sitting after N more epochs). On this 2-core CPU: a few
# minutes of rendering, 54 min of training epochs alone. Then scripts/checkpoint_pairs.py scores
# it beside the 20-70 candidate on the same frames (docs/results/sun80_pairs.md, ~8 min). With
# SHIP=1 it writes perception/weights/bicnet_sun80_lr3e-3.pt from best.pt: a candidate, not
# the default (the stores, selectors and policy would have to be rebuilt on it).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data_sun80}
OUT=${OUT:-runs/hires/nko_sun80_lr3e-3}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$DATA/$site" \
        --sun-incidence 20 80 --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$DATA/${site}_val" \
        --sun-incidence 20 80 --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$DATA/${site}_hisun" \
        --sun-incidence 70 80 --workers "$WORKERS"
done
BIN="$BIN" bash scripts/train_nko.sh "$DATA" "$OUT" --lr 3e-3
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish
    exit 0
fi
python_bin=$(dirname "$BIN")/python
legacy=${LEGACY:-runs/data}  # the 20-70 validation sets of scripts/hires_perception.sh
"$python_bin" scripts/checkpoint_pairs.py \
    --checkpoints perception/weights/bicnet_hires_lr3e-3.pt "$OUT/best.pt" \
    perception/weights/bicnet_default.pt \
    --set "20-70 val=$legacy/nightingale_val,$legacy/kingfisher_val,$legacy/osprey_val" \
    --set "20-80 val=$DATA/nightingale_val,$DATA/kingfisher_val,$DATA/osprey_val" \
    --set "70-80=$DATA/nightingale_hisun,$DATA/kingfisher_hisun,$DATA/osprey_hisun" \
    --out docs/results/sun80_pairs.md
if [ -n "${SHIP:-}" ]; then
    commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
    "$BIN" ship-checkpoint "$OUT/best.pt" --out perception/weights/bicnet_sun80_lr3e-3.pt \
        --provenance "bash scripts/sun_perception.sh (commit $commit): the candidate regime (hires, lr 3e-3, dropout 0.1) on NKO datasets rendered with --sun-incidence 20 80, best.pt by validation AUROC on their held-out seeds (20-80 deg)"
fi
