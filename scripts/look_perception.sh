#!/usr/bin/env bash
# Does the `ocams` look (docs/rendering.md) show the labels better than `legacy`? The
# candidate regime of docs/training.md (hires head, lr 3e-3, dropout 0.1, batch 8, every label
# pixel, channels_last, best.pt by validation AUROC) on the paper's NKO experiment rendered in
# the `ocams` look: Nightingale + Kingfisher + Osprey (seed 0, 240 frames each), validation on
# held-out seeds of those sites (<site>_val, seed 1, 32 frames each), never on Sandpiper.
#
# Same seeds, poses, suns (20-70 deg, the legacy datasets' range) and DEMs as the legacy
# datasets of scripts/hires_perception.sh: the labels are bit-identical (the look changes the
# shading only), so the two looks' validation AUROCs score the same pixels against the same
# labels and differ only by what the image shows.
#
# Resumable: run it again after an interruption, or with STOP_AFTER=N to end a sitting after N
# more epochs. On this 2-core CPU: ~6 min of rendering and 79 min of training (60 epochs of
# 720 frames, 58-91 s an epoch, alone). With SANDPIPER=1 it then renders Sandpiper (seed 0, 240
# frames, the legacy test set's poses) in the same look and reports the run on it, once.
# With SHIP=1 it writes perception/weights/bicnet_ocams_lr3e-3.pt from best.pt, predicting with
# 8 dihedral views (chosen on validation: scripts/views_screen.py, docs/training.md).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data_ocams}
OUT=${OUT:-runs/hires/nko_ocams_lr3e-3}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$DATA/${site}_val" \
        --look ocams --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$DATA/$site" \
        --look ocams --workers "$WORKERS"
done
BIN="$BIN" bash scripts/train_nko.sh "$DATA" "$OUT" --lr 3e-3
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish
    exit 0
fi
python_bin=$(dirname "$BIN")/python
# validation AUROC by GSD and sun bin, pooled over the three validation sets
"$python_bin" scripts/depth_screen.py --input image --data "$DATA" --out "$OUT" --epochs 60 \
    --evaluate "$DATA/nightingale_val" "$DATA/kingfisher_val" "$DATA/osprey_val"
if [ -n "${SANDPIPER:-}" ]; then
    "$BIN" generate --site sandpiper --frames 240 --seed 0 --out "$DATA/sandpiper" \
        --look ocams --workers "$WORKERS"
    "$BIN" evaluate --checkpoint "$OUT/best.pt" --data "$DATA/sandpiper" --out "$OUT/eval" \
        --samples 8 --seed 0
fi
if [ -n "${SHIP:-}" ]; then  # the packaged candidate (not the default: it reads ocams frames only)
    commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
    BIN="$BIN" bash scripts/ship_ocams.sh "$OUT/best.pt" perception/weights/bicnet_ocams_lr3e-3.pt \
        "$DATA" "$DATA" \
        "bash scripts/look_perception.sh (commit $commit): the candidate regime (hires, lr 3e-3, dropout 0.1) on NKO datasets rendered with --look ocams, best.pt by validation AUROC on their held-out seeds; reads ocams-look frames only"
fi
