"""Does a checkpoint score better on the frames it was trained on than on fresh frames of the
same sites? Eval-mode AUROC of P(safe), every labelled pixel, pooled over the sites, on
``--per-site`` frames evenly spaced in each frame range of each site's dataset::

    python scripts/seen_frames.py \\
        --checkpoints perception/weights/bicnet_ocams_lr3e-3.pt \\
            runs/hires/nko_ocams_lr3e-3_x4/best.pt \\
        --data runs/data_ocams_x4 --ranges 0-239 240-959

Frame ``k`` of a dataset is drawn from (seed, site, ``k``) alone, so the first 240 frames of
the 960-frame datasets of ``scripts/data_perception.sh`` are the candidate's training frames
and frames 240-959 are frames of the same sites that only the larger run saw. About 20 s here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from depth_screen import aurocs, histograms  # noqa: E402

from hd_gym.dataset import Dataset  # noqa: E402
from perception import train as T  # noqa: E402
from perception.bicnet import BICNet  # noqa: E402

SITES = ("nightingale", "kingfisher", "osprey")


def _range(text: str) -> tuple[int, int]:
    lo, sep, hi = text.partition("-")
    if not sep or not lo.isdigit() or not hi.isdigit() or int(lo) > int(hi):
        raise argparse.ArgumentTypeError(f"expected a frame range LO-HI, got {text!r}")
    return int(lo), int(hi)


def range_auroc(model: BICNet, data: str, lo: int, hi: int, per_site: int) -> float:
    """Pooled eval-mode AUROC over ``per_site`` frames evenly spaced in ``lo..hi`` a site."""
    pooled = 0
    for site in SITES:
        ds = Dataset(f"{data}/{site}")
        if hi >= len(ds):
            raise SystemExit(f"{data}/{site} has {len(ds)} frames, fewer than the range {lo}-{hi}")
        frames = np.linspace(lo, hi, per_site).round().astype(int)
        pooled = pooled + histograms(model, ds, False, frames)["all"]
    return aurocs({"all": pooled})["all"][0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoints", nargs="+", required=True, metavar="PT")
    ap.add_argument("--data", required=True, help="root of <site>/ datasets")
    ap.add_argument("--ranges", nargs="+", type=_range, required=True, metavar="LO-HI")
    ap.add_argument("--per-site", type=int, default=32, help="frames a site and range")
    a = ap.parse_args()
    print("| checkpoint | " + " | ".join(f"frames {lo}-{hi}" for lo, hi in a.ranges) + " |")
    print("|---|" + "---:|" * len(a.ranges))
    for path in a.checkpoints:
        model, _ = T.load_checkpoint(path)
        cells = [f"{range_auroc(model, a.data, lo, hi, a.per_site):.4f}" for lo, hi in a.ranges]
        print(f"| `{path}` | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
