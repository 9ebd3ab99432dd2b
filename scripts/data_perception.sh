#!/usr/bin/env bash
# Does more training data help at a fixed budget? The `ocams` candidate's run
# (scripts/look_perception.sh: hires head, lr 3e-3, dropout 0.1, batch 8, every label pixel,
# channels_last, best.pt by validation AUROC on the held-out seeds of the training sites,
# never on Sandpiper) on FACTOR times as many frames of the same sites, for the same number
# of iterations (60 / FACTOR epochs, the same poly schedule): 5,400 steps of 8 frames either
# way, so the two runs cost the same and differ only in how many distinct frames they see.
#
# The larger datasets are supersets of the candidate's: frame k of a dataset is drawn from
# (seed, site, k) alone (hd_gym/dataset.py), so its first 240 frames are the candidate's
# 240, and its scenes (seed 0: terrain seeds 0..FRAMES/8-1) never meet the validation
# scenes (seed 1: 1000..1003). The validation frames are the candidate's (seed 1, 32 a site).
#
# LENGTH=L trains L times as long (60 * L / FACTOR epochs, the poly schedule stretched over
# them; default 1), into OUT ..._x${FACTOR}_len${L} when L is not 1. HEAD=official trains the
# paper's topology instead of the hires head (same regime otherwise), into OUT ..._official.
# MODE=roughness_only trains on the roughness-only labels (experiment 1's second row; the
# datasets are the same, each frame holds both modes' labels), into OUT ..._rough; best.pt is
# then chosen by validation AUROC on the roughness-only labels, and SANDPIPER=1 reads them.
# SEED=S trains with another seed (initialisation, data order, augmentation, MC masks; default
# 0, the seed of every run before), into OUT ..._seed$S: the same frames and schedule, so two
# seeds differ by what a training seed moves, and may be pooled.
# SLOPE_WEIGHT=W counts each pixel unsafe by slope alone W times in the loss (bennu-hd train
# --slope-weight), into OUT ..._slopew$W; validation and selection stay unweighted.
# AUX_SLOPE=W adds the training-only head that scores safe against slope-alone pixels
# (bennu-hd train --aux-slope W), into OUT ..._auxslope$W; inference is unchanged.
# FACTORED=1 makes the main head predict P(not rough) and P(not steep | not rough), P(safe)
# their product (bennu-hd train --factored), into OUT ..._factored.
# CONDITION=NAMES (comma-separated, e.g. sun,up) feeds those per-frame values as input planes
# (perception.condition: the sun and gravity directions in the camera frame), into OUT
# ..._cond_<names joined by _>; everything else as the unconditioned run.
#
# Resumable (generate and train both resume); STOP_AFTER=N ends a sitting after N more
# epochs. On this 2-core CPU at FACTOR=4: 22 min of rendering (2,880 frames) and 72 min of
# training (5,400 iterations, alone), as the candidate; LENGTH=2 took 168 min of training over
# three sittings. With SANDPIPER=1 it then reports the run on Sandpiper's ocams renders (the
# candidate's test set), once. SHIP=1 packages best.pt as
# perception/weights/bicnet_ocams_x${FACTOR}${suffix}.pt, predicting with 8 dihedral views.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
FACTOR=${FACTOR:-4}
DATA=${DATA:-runs/data_ocams_x$FACTOR}
VAL=${VAL:-runs/data_ocams}
LENGTH=${LENGTH:-1}
HEAD=${HEAD:-hires}
MODE=${MODE:-slope_roughness}
SEED=${SEED:-0}
suffix=""
[ "$LENGTH" != 1 ] && suffix="_len$LENGTH"
head_env=""  # in the shipped provenance: the hires head's reads as it always did
case "$HEAD" in
    hires) ;;
    official) suffix="${suffix}_official" head_env=" HEAD=official" ;;
    *) echo "HEAD must be hires or official, got HEAD=$HEAD" >&2; exit 2 ;;
esac
train_args=()
case "$MODE" in
    slope_roughness) ;;
    roughness_only) suffix="${suffix}_rough" head_env="$head_env MODE=roughness_only"
        train_args=(--label-mode roughness_only) ;;
    *) echo "MODE must be slope_roughness or roughness_only, got MODE=$MODE" >&2; exit 2 ;;
esac
if ! [[ "$SEED" =~ ^[0-9]+$ ]]; then
    echo "SEED must be a non-negative integer, got SEED=$SEED" >&2
    exit 2
fi
if [ "$SEED" != 0 ]; then
    suffix="${suffix}_seed$SEED" head_env="$head_env SEED=$SEED"
    train_args+=(--seed "$SEED")
fi
CONDITION=${CONDITION:-}
if [ -n "$CONDITION" ]; then
    if ! [[ "$CONDITION" =~ ^[a-z]+(,[a-z]+)*$ ]]; then
        echo "CONDITION must be comma-separated condition names (e.g. sun,up), got" \
            "CONDITION=$CONDITION" >&2
        exit 2
    fi
    suffix="${suffix}_cond_${CONDITION//,/_}" head_env="$head_env CONDITION=$CONDITION"
    train_args+=(--condition "$CONDITION")
fi
# NAME=VALUE, VALUE a positive number other than OFF: passes FLAG VALUE to training and names
# the run ..._TAG$VALUE; both options need the slope & roughness labels
number_option() {  # NAME VALUE OFF FLAG TAG
    local name=$1 value=$2 off=$3 flag=$4 tag=$5
    [ "$value" = "$off" ] && return 0
    if ! [[ "$value" =~ ^[0-9]+(\.[0-9]+)?$ ]] || [ "$MODE" != slope_roughness ]; then
        echo "$name must be a positive number and needs MODE=slope_roughness, got" \
            "$name=$value MODE=$MODE" >&2
        exit 2
    fi
    suffix="${suffix}_$tag$value" head_env="$head_env $name=$value"
    train_args+=("$flag" "$value")
}
number_option SLOPE_WEIGHT "${SLOPE_WEIGHT:-1}" 1 --slope-weight slopew
number_option AUX_SLOPE "${AUX_SLOPE:-0}" 0 --aux-slope auxslope
case "${FACTORED:-0}" in
    0) ;;
    1)
        if [ "$MODE" != slope_roughness ]; then
            echo "FACTORED=1 needs MODE=slope_roughness, got MODE=$MODE" >&2
            exit 2
        fi
        suffix="${suffix}_factored" head_env="$head_env FACTORED=1"
        train_args+=(--factored) ;;
    *) echo "FACTORED must be 0 or 1, got FACTORED=$FACTORED" >&2; exit 2 ;;
esac
OUT=${OUT:-runs/hires/nko_ocams_lr3e-3_x$FACTOR$suffix}
WORKERS=${WORKERS:-2}
frames=$((240 * FACTOR))
if ! [[ "$LENGTH" =~ ^[1-9][0-9]*$ ]] || [ $((60 * LENGTH % FACTOR)) -ne 0 ]; then
    echo "LENGTH must be a positive integer and FACTOR must divide 60 * LENGTH (the" \
        "candidate's epochs), got FACTOR=$FACTOR LENGTH=$LENGTH" >&2
    exit 2
fi
epochs=$((60 * LENGTH / FACTOR))
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$VAL/${site}_val" \
        --look ocams --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames "$frames" --seed 0 --out "$DATA/$site" \
        --look ocams --workers "$WORKERS"
done
VAL="$VAL" BIN="$BIN" bash scripts/train_nko.sh "$DATA" "$OUT" --lr 3e-3 --epochs "$epochs" \
    --head "$HEAD" "${train_args[@]}"
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish
    exit 0
fi
if [ -n "${SANDPIPER:-}" ]; then
    BIN="$BIN" WORKERS="${WORKERS:-2}" MODE="$MODE" bash scripts/sandpiper_ocams.sh \
        "$OUT/best.pt" "$OUT/eval" "$VAL"
fi
if [ -n "${SHIP:-}" ]; then  # a packaged candidate (not the default: it reads ocams frames only)
    commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
    BIN="$BIN" bash scripts/ship_ocams.sh "$OUT/best.pt" \
        "perception/weights/bicnet_ocams_x$FACTOR$suffix.pt" "$DATA" "$VAL" \
        "FACTOR=$FACTOR LENGTH=$LENGTH${head_env} bash scripts/data_perception.sh (commit $commit): the ocams candidate's regime ($HEAD, lr 3e-3, dropout 0.1, batch 8) on $frames ocams frames a site of Nightingale, Kingfisher and Osprey for $epochs epochs, best.pt by validation AUROC on the held-out seed 1, never on Sandpiper; reads ocams-look frames only"
fi
