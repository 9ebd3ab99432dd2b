#!/usr/bin/env bash
# Does a training set that spans more terrain than its sites carry BICNet to an unseen site?
# Leave one site out, as the benchmark's protocol does: the same short run of the candidate
# regime (hires head, lr 3e-3, dropout 0.1, every label pixel, channels_last; EPOCHS epochs,
# default 20) on Nightingale + Kingfisher (`ocams` look, seed 0, 240 frames each) rendered
# from the presets (training seeds 0 and 1: what the seed alone moves) and with
# --terrain-jitter SIGMA for each of SIGMAS (default "0.25 0.5"; the same scenes, poses and
# suns, each scene's statistics scaled). best.pt is chosen on Osprey (seed 2, 96
# frames over 48 terrains), a site neither run trained on; the runs are then compared, paired
# by scene, on other Osprey terrain (seed 3, 48 terrains) and on held-out terrain of the
# training sites (seed 2, 48 terrains each). Sandpiper is not read.
#
# Resumable (generate and train both resume). On this 2-core CPU: ~15 min of rendering, 15-17
# min a training run and ~10 min of scoring, alone. Writes docs/results/jitter_screen.md.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
ROOT=${ROOT:-runs/jitter}
VAL=${VAL:-runs/val_wide/ocams}
SIGMAS=${SIGMAS:-0.25 0.5}
EPOCHS=${EPOCHS:-20}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher; do
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$ROOT/plain/$site" \
        --look ocams --workers "$WORKERS"
    for sigma in $SIGMAS; do
        "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$ROOT/j$sigma/$site" \
            --look ocams --workers "$WORKERS" --terrain-jitter "$sigma"
    done
done
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 96 --seed 2 --frames-per-scene 2 \
        --out "$VAL/${site}_val" --look ocams --workers "$WORKERS"
done
"$BIN" generate --site osprey --frames 96 --seed 3 --frames-per-scene 2 \
    --out "$VAL/osprey_val3" --look ocams --workers "$WORKERS"
train() {  # train RUN_DIR DATA_DIR SEED
    local resume=()
    [ -f "$1/last.pt" ] && resume=(--resume)
    "$BIN" train --train "$2/nightingale" "$2/kingfisher" --val "$VAL/osprey_val" --out "$1" \
        --epochs "$EPOCHS" --loss-resolution full --channels-last --select auroc --dropout 0.1 \
        --head hires --lr 3e-3 --seed "$3" "${resume[@]}"
}
train "$ROOT/run_plain" "$ROOT/plain" 0
train "$ROOT/run_plain_seed1" "$ROOT/plain" 1  # what the training seed alone moves
checkpoints=("$ROOT/run_plain/best.pt" "$ROOT/run_plain_seed1/best.pt")
for sigma in $SIGMAS; do
    train "$ROOT/run_j$sigma" "$ROOT/j$sigma" 0
    checkpoints+=("$ROOT/run_j$sigma/best.pt")
done
python_bin=$(dirname "$BIN")/python
"$python_bin" scripts/checkpoint_pairs.py --checkpoints "${checkpoints[@]}" --by scene \
    --pixels 1500 \
    --set "osprey (unseen site)=$VAL/osprey_val3" \
    --set "nightingale + kingfisher (held-out terrain)=$VAL/nightingale_val,$VAL/kingfisher_val" \
    --out docs/results/jitter_screen.md
