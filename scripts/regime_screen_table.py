"""The table of scripts/regime_screen.sh: one row per run, from its log.csv.

python scripts/regime_screen_table.py [runs/screen]
"""

from __future__ import annotations

import csv
import statistics
import sys
from pathlib import Path

SETTINGS = {
    "shipped": "AdamW lr 1e-3, dropout 0.1, batch 8 (the shipped regime)",
    "lr3e-3": "lr 3e-3",
    "dropout0": "dropout 0",
    "lr3e-3_dropout0": "lr 3e-3, dropout 0",
    "batch4": "batch 4 (twice the iterations)",
    "shipped_seed1": "the shipped regime, seed 1",
    "lr3e-3_dropout0_seed1": "lr 3e-3, dropout 0, seed 1",
    "lr3e-3_batch4": "lr 3e-3, batch 4",
}


def main() -> None:
    """Print the markdown table."""
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/screen")
    print("| run | change | training loss, first -> last epoch | validation AUROC by epoch "
          "| best (epoch) | median images/s |")  # fmt: skip
    print("|---|---|---|---|---|---:|")
    for name, what in SETTINGS.items():
        log = root / name / "log.csv"
        if not log.exists():
            continue
        rows = list(csv.DictReader(log.open()))
        auc = [float(r["val_auroc"]) for r in rows]
        best = max(range(len(auc)), key=auc.__getitem__)
        ips = statistics.median(float(r["images_per_s"]) for r in rows)
        print(f"| {name} | {what} | {float(rows[0]['train_loss']):.3f} -> "
              f"{float(rows[-1]['train_loss']):.3f} | {' / '.join(f'{a:.3f}' for a in auc)} "
              f"| {auc[best]:.3f} ({best + 1}) | {ips:.1f} |")  # fmt: skip


if __name__ == "__main__":
    main()
