#!/usr/bin/env bash
# The paper's topology started from the hires head's trained network. The two topologies share
# every layer but the last: the paper's 1x1 classifier on the 1/8 grid against the hires head's
# learned upsampling (perception/bicnet.py). This run copies the shared tensors of SRC (default
# the four-times-the-frames, twice-the-schedule hires run, scripts/data_perception.sh with
# FACTOR=4 LENGTH=2), seeds the classifier as usual and fine-tunes the whole network on the same
# frames (`bennu-hd train --init SRC`): the paper's topology, a two-stage regime.
#
# Regime (chosen, not screened): the hires run's regime (every label pixel, channels_last,
# dropout 0.1, batch 8, poly decay) at a tenth of its learning rate (3e-4) for EPOCHS=5 epochs
# of the 2,880 ocams frames (1,800 steps). best.pt by validation AUROC on the held-out seed 1 of
# the training sites, never on Sandpiper. Resumable (STOP_AFTER=N ends a sitting). With
# SANDPIPER=1 it then reports best.pt on Sandpiper's ocams renders, once.
#
# DISTILL=W also distils SRC (`--distill SRC --distill-weight W`, perception/distill.py): W of
# the main head's loss is the cross entropy against SRC's P(safe), the rest the labels'; into
# OUT ..._distill. Everything else is the same, so the two runs compare paired.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data_ocams_x4}
VAL=${VAL:-runs/data_ocams}
SRC=${SRC:-runs/hires/nko_ocams_lr3e-3_x4_len2/best.pt}
EPOCHS=${EPOCHS:-5}
distill=()
suffix=""
if [ -n "${DISTILL:-}" ]; then
    distill=(--distill "$SRC" --distill-weight "$DISTILL")
    suffix="_distill"
fi
OUT=${OUT:-runs/hires/nko_ocams_x4_official_init_len2$suffix}
if [ ! -f "$SRC" ] && [ ! -f "$OUT/last.pt" ]; then
    echo "no source checkpoint $SRC: train it first (FACTOR=4 LENGTH=2 bash" \
        "scripts/data_perception.sh) or pass SRC=CKPT" >&2
    exit 2
fi
VAL="$VAL" BIN="$BIN" bash scripts/train_nko.sh "$DATA" "$OUT" --head official --lr 3e-4 \
    --epochs "$EPOCHS" --init "$SRC" "${distill[@]}"
if [ -n "${STOP_AFTER:-}" ]; then  # a sitting: run again without STOP_AFTER to finish
    exit 0
fi
if [ -n "${SANDPIPER:-}" ]; then
    BIN="$BIN" WORKERS="${WORKERS:-2}" bash scripts/sandpiper_ocams.sh "$OUT/best.pt" \
        "$OUT/eval" "$VAL"
fi
