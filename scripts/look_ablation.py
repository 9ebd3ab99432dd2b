"""Which half of the `ocams` look makes the labels easier to read? (docs/training.md)

A diagnostic: renders the NKO datasets of ``scripts/look_perception.sh`` (same seeds, poses,
suns 20-70 deg and labels) with only the look's sensor (``OCAMS_PHOTOMETRY``: PSF, dark floor,
tone curve, exposure) over the legacy shading, no sub-cell relief, into ``runs/data_sensor``.
Then screen it as the looks were screened::

    python scripts/look_ablation.py      # ~4 min of rendering here, one process
    python scripts/depth_screen.py --input image --data runs/data_sensor \
        --out runs/screen_look/sensor6 --epochs 6 --evaluate runs/data_sensor/*_val

The datasets' manifests say ``legacy`` (the renderer is swapped under that name in this one
process), so they are for this screen only, never for training a model to ship.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hd_gym import dataset
from hd_gym.looks import OCAMS_PHOTOMETRY
from hd_gym.photometry import Photometry
from hd_gym.render import make_renderer


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/data_sensor"))
    p.add_argument("--renderer", default="pyrender")
    a = p.parse_args()
    dataset._RENDERERS[a.renderer, "legacy"] = make_renderer(
        a.renderer, photometry=Photometry(**OCAMS_PHOTOMETRY), micro=None
    )
    for site in ("nightingale", "kingfisher", "osprey"):
        for name, frames, seed in ((f"{site}_val", 32, 1), (site, 240, 0)):
            dataset.generate_dataset(a.out / name, site=site, frames=frames, seed=seed,
                                     size=256, renderer=a.renderer, workers=1)  # fmt: skip


if __name__ == "__main__":
    main()
