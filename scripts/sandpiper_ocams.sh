#!/usr/bin/env bash
# The test set of the ocams runs, read once: `scripts/sandpiper_ocams.sh CKPT OUT [VAL]` renders
# Sandpiper's 240 ocams frames into VAL/sandpiper (default runs/data_ocams; generate resumes and
# the set regenerates byte for byte) and writes `bennu-hd evaluate` of CKPT there to OUT
# (8 MC samples, seed 0). Used by scripts/data_perception.sh and scripts/transfer_perception.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
ckpt=$1
out=$2
val=${3:-runs/data_ocams}
"$BIN" generate --site sandpiper --frames 240 --seed 0 --out "$val/sandpiper" \
    --look ocams --workers "${WORKERS:-2}"
"$BIN" evaluate --checkpoint "$ckpt" --data "$val/sandpiper" --out "$out" --samples 8 --seed 0
