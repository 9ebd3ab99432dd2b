#!/usr/bin/env bash
# The test set of the ocams runs, read once: `scripts/sandpiper_ocams.sh CKPT OUT [VAL]` renders
# Sandpiper's 240 ocams frames into VAL/sandpiper (default runs/data_ocams; generate resumes and
# the set regenerates byte for byte) and writes `bennu-hd evaluate` of CKPT there to OUT
# (8 MC samples, seed 0). Used by scripts/data_perception.sh and scripts/transfer_perception.sh.
# SET=tag reads experiment 2's test set instead: the 42-frame TAG descent over Nightingale
# (scripts/experiments.sh's, in the ocams look) in VAL/tag. MODE=roughness_only scores the
# roughness-only labels (default: the datasets' own, slope & roughness).
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
ckpt=$1
out=$2
val=${3:-runs/data_ocams}
case "${SET:-sandpiper}" in
sandpiper)
    "$BIN" generate --site sandpiper --frames 240 --seed 0 --out "$val/sandpiper" \
        --look ocams --workers "${WORKERS:-2}"
    ;;
tag)
    "$BIN" generate --site nightingale --trajectory tag --frames 42 --seed 0 --out "$val/tag" \
        --look ocams --workers "${WORKERS:-2}"
    ;;
*)
    echo "SET must be sandpiper or tag, got ${SET}" >&2
    exit 2
    ;;
esac
"$BIN" evaluate --checkpoint "$ckpt" --data "$val/${SET:-sandpiper}" --out "$out" --samples 8 \
    --seed 0 ${MODE:+--mode "$MODE"}
