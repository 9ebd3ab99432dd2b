#!/usr/bin/env bash
# How much of BICNet's loss at an unseen site is the site being unseen? The short run of
# scripts/jitter_screen.sh (candidate regime: hires head, lr 3e-3, dropout 0.1, every label
# pixel, channels_last; EPOCHS epochs, default 20; 480 training frames over 60 terrains,
# `ocams` look, seed 0) trained on three mixtures that differ only in which sites give the
# frames:
#   nk   Nightingale + Kingfisher, 240 each (Osprey unseen; the jitter screen's preset run)
#   nko  Nightingale + Kingfisher + Osprey, 160 each (Osprey seen, among others)
#   o    Osprey alone, 480 (the in-site oracle: what these renders allow at Osprey)
# best.pt of every run is chosen on Osprey seed 2 (96 frames over 48 terrains), as in the
# jitter screen; the runs are compared, paired by scene, on other Osprey terrain (seed 3, 48
# terrains) and on held-out terrain of Nightingale + Kingfisher (seed 2). Sandpiper is not
# read: the oracle is a bound measured at a validation site, not a model to ship.
#
# Resumable (generate and train both resume). Needs the nk run and the validation sets of
# scripts/jitter_screen.sh (it renders them if missing). On this 2-core CPU: ~8 min of
# rendering, 15-17 min a training run and ~8 min of scoring, alone.
# Writes docs/results/site_oracle.md.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
ROOT=${ROOT:-runs/oracle}
JITTER=${JITTER:-runs/jitter}
VAL=${VAL:-runs/val_wide/ocams}
EPOCHS=${EPOCHS:-20}
WORKERS=${WORKERS:-2}
gen() {  # gen SITE FRAMES SEED OUT [extra]
    "$BIN" generate --site "$1" --frames "$2" --seed "$3" --out "$4" --look ocams \
        --workers "$WORKERS" "${@:5}"
}
for site in nightingale kingfisher; do
    gen "$site" 240 0 "$JITTER/plain/$site"
    gen "$site" 160 0 "$ROOT/nko/$site"
done
gen osprey 160 0 "$ROOT/nko/osprey"
gen osprey 480 0 "$ROOT/o/osprey"
for site in nightingale kingfisher osprey; do
    gen "$site" 96 2 "$VAL/${site}_val" --frames-per-scene 2
done
gen osprey 96 3 "$VAL/osprey_val3" --frames-per-scene 2
train() {  # train RUN_DIR SEED DATA_DIR...
    local out=$1 seed=$2 resume=()
    shift 2
    [ -f "$out/last.pt" ] && resume=(--resume)
    "$BIN" train --train "$@" --val "$VAL/osprey_val" --out "$out" \
        --epochs "$EPOCHS" --loss-resolution full --channels-last --select auroc --dropout 0.1 \
        --head hires --lr 3e-3 --seed "$seed" "${resume[@]}"
}
train "$JITTER/run_plain" 0 "$JITTER/plain/nightingale" "$JITTER/plain/kingfisher"
train "$ROOT/run_nko" 0 "$ROOT/nko/nightingale" "$ROOT/nko/kingfisher" "$ROOT/nko/osprey"
train "$ROOT/run_o" 0 "$ROOT/o/osprey"
python_bin=$(dirname "$BIN")/python
"$python_bin" scripts/checkpoint_pairs.py \
    --checkpoints "$JITTER/run_plain/best.pt" "$ROOT/run_nko/best.pt" "$ROOT/run_o/best.pt" \
    --by scene --pixels 1500 \
    --set "osprey (other terrain)=$VAL/osprey_val3" \
    --set "nightingale + kingfisher (held-out terrain)=$VAL/nightingale_val,$VAL/kingfisher_val" \
    --out docs/results/site_oracle.md
