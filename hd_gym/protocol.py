"""The benchmark protocol: which sites and scene seeds form the train, validation and test splits.

A split is a set of sites and a base seed; scene ``i`` of ``site`` in a split draws its terrain
seed, sun and render seeds from ``SeedSequence([seed, crc32(site), i])``
(:func:`hd_gym.envs.precompute.draw_scene`), so a split's scenes are rebuilt from these numbers
alone. The default protocol trains on Nightingale and Kingfisher, chooses every tuned thing
(a checkpoint, a threshold, a weight) on Osprey and reports on Sandpiper, which nothing may be
selected on. The splits have different base seeds as well as different sites, so no two splits
share a scene even when a user puts one site in two splits (:func:`check_disjoint`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["DEFAULT_SPLITS", "SPLIT_NAMES", "Split", "check_disjoint", "get_split"]

SPLIT_NAMES = ("train", "validation", "test")


@dataclass(frozen=True)
class Split:
    """One split of the protocol: its sites and the base seed of its scene draws."""

    name: str
    sites: tuple[str, ...]
    seed: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {"name": self.name, "sites": list(self.sites), "seed": self.seed}


DEFAULT_SPLITS: dict[str, Split] = {
    "train": Split("train", ("nightingale", "kingfisher"), 1000),
    "validation": Split("validation", ("osprey",), 2000),
    "test": Split("test", ("sandpiper",), 3000),
}


def get_split(name: str, splits: Mapping[str, Split] | None = None) -> Split:
    """The split called ``name`` (of ``splits``, default :data:`DEFAULT_SPLITS`)."""
    table = DEFAULT_SPLITS if splits is None else splits
    key = str(name).strip().lower()
    if key not in table:
        raise ValueError(f"unknown split {name!r}; choose one of {', '.join(table)}")
    return table[key]


def check_disjoint(splits: Mapping[str, Split], scenes_per_site: Mapping[str, int]) -> None:
    """Raise ValueError if two splits would draw the same terrain seed for the same site.

    ``scenes_per_site``: how many scenes each split uses per site.
    """
    from hd_gym.envs.precompute import ReplayConfig, draw_scene

    cfg = ReplayConfig()
    seen: dict[tuple[str, int], str] = {}
    for name, sp in splits.items():
        for site in sp.sites:
            for i in range(int(scenes_per_site.get(name, 0))):
                key = (site, draw_scene(cfg, site, i, sp.seed).scene_seed)
                if key in seen and seen[key] != name:
                    raise ValueError(f"splits {seen[key]!r} and {name!r} share the scene "
                                     f"{site} terrain seed {key[1]}")  # fmt: skip
                seen[key] = name
