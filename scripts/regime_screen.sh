#!/usr/bin/env bash
# Short screening runs of BICNet's training regime (docs/training.md, "Screening the regime"):
# the hires head on the NKO frames of scripts/hires_perception.sh (same data, same validation
# seeds, never Sandpiper), EPOCHS epochs a run (default 6: 4,320 images, 3-4 min on this
# 2-core CPU, alone), one setting changed at a time against the shipped regime (AdamW lr 1e-3,
# dropout 0.1, batch 8). Each run's best.pt is chosen by validation AUROC, as in the long runs.
# A short run ranks the settings by how fast they learn; it does not say where each converges.
# Resumable (a finished run is skipped). Then: python scripts/regime_screen_table.py
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin/bennu-hd}
DATA=${DATA:-runs/data}
OUT=${OUT:-runs/screen}
EPOCHS=${EPOCHS:-6}
WORKERS=${WORKERS:-2}
for site in nightingale kingfisher osprey; do
    "$BIN" generate --site "$site" --frames 240 --seed 0 --out "$DATA/$site" --workers "$WORKERS"
    "$BIN" generate --site "$site" --frames 32 --seed 1 --out "$DATA/${site}_val" --workers "$WORKERS"
done
run() {  # NAME ARGS...: one run with the shipped regime plus ARGS
    local name=$1; shift
    if [ -f "$OUT/$name/best.pt" ] && [ "$(tail -n +2 "$OUT/$name/log.csv" | wc -l)" -ge "$EPOCHS" ]; then
        return
    fi
    local resume=()
    [ -f "$OUT/$name/last.pt" ] && resume=(--resume)
    "$BIN" train --train "$DATA/nightingale" "$DATA/kingfisher" "$DATA/osprey" \
        --val "$DATA/nightingale_val" "$DATA/kingfisher_val" "$DATA/osprey_val" \
        --out "$OUT/$name" --epochs "$EPOCHS" --loss-resolution full --channels-last \
        --select auroc --head hires "$@" "${resume[@]}" > "$OUT/$name.log" 2>&1
    echo "$name done $(date +%T)"
}
mkdir -p "$OUT"
run shipped --lr 1e-3 --dropout 0.1
run lr3e-3 --lr 3e-3 --dropout 0.1
run dropout0 --lr 1e-3 --dropout 0.0
run lr3e-3_dropout0 --lr 3e-3 --dropout 0.0
run batch4 --lr 1e-3 --dropout 0.1 --batch-size 4
# the seed's share of the spread: the shipped regime and the best short run again, seed 1
run shipped_seed1 --lr 1e-3 --dropout 0.1 --seed 1
run lr3e-3_dropout0_seed1 --lr 3e-3 --dropout 0.0 --seed 1
# the two faster settings together
run lr3e-3_batch4 --lr 3e-3 --dropout 0.1 --batch-size 4
