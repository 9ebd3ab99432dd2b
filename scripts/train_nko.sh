#!/usr/bin/env bash
# The hires NKO training run that scripts/hires_perception.sh and scripts/look_perception.sh
# share: `scripts/train_nko.sh DATA OUT [bennu-hd train args...]` trains on DATA/{nightingale,
# kingfisher,osprey}, chooses best.pt by validation AUROC on DATA/<site>_val (never Sandpiper),
# with the regime of perception.experiments.REGIME (every label pixel, channels_last, dropout
# 0.1, 60 epochs) plus the extra args, which come last and so override (e.g. --epochs 15).
# VAL=DIR takes the <site>_val datasets from DIR instead of DATA. Resumes from OUT/last.pt;
# STOP_AFTER=N ends a sitting after N more epochs.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
data=$1
out=$2
shift 2
val=${VAL:-$data}
resume=()
[ -f "$out/last.pt" ] && resume=(--resume)
"$BIN" train --train "$data/nightingale" "$data/kingfisher" "$data/osprey" \
    --val "$val/nightingale_val" "$val/kingfisher_val" "$val/osprey_val" \
    --out "$out" --epochs 60 --loss-resolution full --channels-last --select auroc \
    --dropout 0.1 --head hires ${STOP_AFTER:+--stop-after "$STOP_AFTER"} "$@" "${resume[@]}"
