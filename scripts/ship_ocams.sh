#!/usr/bin/env bash
# Package an ocams-look run's best.pt as a shipped checkpoint predicting with 8 dihedral views
# (chosen on validation: scripts/views_screen.py, docs/training.md; VIEWS=4 SHIFTS=2 for 4 views
# at 2 phases of the logit grid, chosen so for the x4_len2 run): ship-checkpoint, then
# `bennu-hd views`, whose entropy threshold and temperature are recomputed over the run's
# training and validation datasets. Called by scripts/look_perception.sh and
# scripts/data_perception.sh with SHIP=1.
#
#   bash scripts/ship_ocams.sh RUN/best.pt OUT.pt TRAIN_ROOT VAL_ROOT "PROVENANCE"
#
# TRAIN_ROOT holds nightingale/, kingfisher/, osprey/; VAL_ROOT their *_val/ sets.
set -euo pipefail
if [ $# -ne 5 ]; then
    echo "usage: $0 RUN/best.pt OUT.pt TRAIN_ROOT VAL_ROOT PROVENANCE (got $# arguments)" >&2
    exit 2
fi
best=$1 ship=$2 train=$3 val=$4 provenance=$5
BIN=${BIN:-.venv/bin/bennu-hd}
"$BIN" ship-checkpoint "$best" --out "$ship" --provenance "$provenance"
"$BIN" views "$ship" --views "${VIEWS:-8}" --shifts "${SHIFTS:-1}" --out "$ship" \
    --train "$train/nightingale" "$train/kingfisher" "$train/osprey" \
    --val "$val/nightingale_val" "$val/kingfisher_val" "$val/osprey_val"
