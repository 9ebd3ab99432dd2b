"""Held-out terrain of one site with some of another site's preset fields: which statistic
makes a site hard for the image?

    python scripts/site_swap.py --out runs/site_swap

Renders, for each swap of ``SWAPS``, the validation protocol of scripts/site_oracle.sh (seed
2, 96 frames over 48 terrains, 2 frames a scene, 256 px, the ``ocams`` look) of the host site
with the named preset fields taken from the donor site (``terrain.SITES``, patched inside the
call only, so one worker: spawned workers would not see the patch). The same seed gives the
same scenes, poses and suns as the unswapped set (the camera's altitude follows the terrain by
millimetres), so the two differ in the swapped fields' terrain alone. Score them with
scripts/site_difficulty.py. ``OUT/NAME.swap.json`` records what set ``OUT/NAME`` swapped, written
before its frames; the manifest does not know the patch, so a set resumes like ``bennu-hd generate``
only when its record matches, and is refused otherwise. Sandpiper is not used.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realism_frontier import overridden_sites  # noqa: E402

from hd_gym import terrain  # noqa: E402
from hd_gym.dataset import generate_dataset  # noqa: E402
from hd_gym.files import write_atomic  # noqa: E402

BOULDERS = ("boulder_density_gt1m", "boulder_sfd_index_small", "boulder_d_max_m", "burial_range")
# name: (host site, donor site, fields)
SWAPS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "kingfisher_osprey_boulders": ("kingfisher", "osprey", BOULDERS),
    "osprey_kingfisher_boulders": ("osprey", "kingfisher", BOULDERS),
    "osprey_no_landmark": ("osprey", "kingfisher", ("landmark_boulder_d_m",)),
}


def render_swap(out: Path, name: str, *, frames: int = 96, size: int = 256,
                progress: bool = True) -> Path:  # fmt: skip
    """Render swap ``name`` of ``SWAPS`` into ``out/name`` (seed 2, 2 frames a scene, the
    ``ocams`` look), after writing its record ``out/name.swap.json``; returns the set's path.
    A record that names another swap is refused (ValueError), so a set never resumes under
    another patch."""
    if name not in SWAPS:
        raise ValueError(f"unknown swap {name!r}: choose one of {sorted(SWAPS)}")
    host, donor, fields = SWAPS[name]
    ov = {f: getattr(terrain.SITES[donor], f) for f in fields}
    record = json.dumps({"host": host, "donor": donor, "overrides": ov}, indent=2)
    path = out / f"{name}.swap.json"
    if path.exists() and path.read_text() != record:
        raise ValueError(f"{path} records another swap than {name!r} now names: remove "
                         "that record and its set, or write into another --out")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(path, record.encode())
    with overridden_sites([host], ov):
        return generate_dataset(out / name, site=host, frames=frames, seed=2, size=size,
                                frames_per_scene=2, look="ocams", progress=progress)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--only", nargs="+", choices=sorted(SWAPS), default=sorted(SWAPS))
    args = ap.parse_args()
    for name in args.only:
        try:
            render_swap(args.out, name)
        except ValueError as e:
            raise SystemExit(str(e)) from None


if __name__ == "__main__":
    main()
