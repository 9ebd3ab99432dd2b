"""Rendered frames of the four sites beside the two real OCAMS images, with grey statistics.

    python examples/realism_figure.py --out docs/realism.jpg [--size 512]

Each site is rendered near-nadir (10 deg) at a 5 cm-class GSD with the sun at 45-60 deg
incidence, through the default photometry (Lommel-Seeliger, albedo 0.044, auto exposure,
shot and read noise). Titles give mean / median / 99th percentile / fraction below 5.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from hd_gym import reference, terrain, viz
from hd_gym.camera import get_camera, place_camera
from hd_gym.photometry import Photometry
from hd_gym.render import make_renderer
from hd_gym.scene import Scene, Sun


def main() -> None:
    """Render, compare and save the figure (and print the statistics as JSON)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/realism.jpg")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--renderer", default="pyrender")
    ap.add_argument("--gamma", type=float, default=Photometry().gamma)
    args = ap.parse_args()

    renderer = make_renderer(args.renderer, photometry=Photometry(gamma=args.gamma))
    camera = get_camera("mapcam", args.size)
    images, stats = {}, {}
    for k, site in enumerate(terrain.SITES):
        scene = Scene.from_site(site, 0)
        pose = place_camera(camera, np.zeros(3), gsd_m=40.0 / args.size, viewing_angle_deg=10,
                            azimuth_deg=60.0 * k)  # fmt: skip
        frame = renderer.render(scene, camera, pose, Sun(40.0 + 5 * k, 30.0 + 80 * k), seed=k)
        images[f"rendered {site}"] = frame.image
    for name, img in reference.real_images().items():
        images[f"real {name}"] = img
    panels = []
    for name, img in images.items():
        s = reference.grey_statistics(img)
        stats[name] = {k: round(v, 3) for k, v in s.items()}
        title = (f"{name}: {s['mean']:.0f} / {s['median']:.0f} / {s['p99']:.0f} / "
                 f"{s['frac_below_5']:.2f}")  # fmt: skip
        panels.append(viz.titled(viz.fit(viz.to_rgb(img), 384), title))
    viz.save_png(args.out, viz.grid(panels, 3))
    print(json.dumps(stats, indent=2))


if __name__ == "__main__":
    main()
