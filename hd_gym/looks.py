"""The renderer's named looks, as plain data (importable without the renderer).

:func:`hd_gym.render.look_settings` turns a name into its photometry and sub-cell relief.
"""

from __future__ import annotations

LOOKS = ("legacy", "ocams")

# chosen on real frame A alone by scripts/fit_look.py (docs/results/look_fit/look_fit.md)
OCAMS_PHOTOMETRY = {"gamma": 0.45, "psf_sigma_px": 0.6, "bias_dn": 0.5, "exposure_percentile": 98.0}
OCAMS_MICRO = {"rock_rms_m": 0.004, "coverage": 2.0, "albedo_sigma": 0.6}

# Versions of the looks whose settings have changed since datasets first recorded them: a
# dataset manifest of such a look records its version ("look_version"), and one without the
# key was made with the first (``ocams-1``: gamma 0.5, PSF 0.45 px, exposure at the 99th
# percentile, clast albedo sigma 0.35). ``legacy`` has never changed and records none.
LOOK_VERSIONS = {"ocams": "ocams-2"}
FIRST_LOOK_VERSIONS = {"ocams": "ocams-1"}


def look_version_entry(look: str) -> dict[str, str]:
    """What a manifest of ``look`` records of its version: ``{"look_version": ...}``, or
    nothing for a look that has never changed (its manifests stay as they always were)."""
    return {"look_version": LOOK_VERSIONS[look]} if look in LOOK_VERSIONS else {}


def stale_look_version(look: str, record: dict) -> str | None:
    """The version a manifest (``record``) of ``look`` was made with, when it is not the
    version this code renders; None when they match or the look has no versions."""
    if look not in LOOK_VERSIONS:
        return None
    was = record.get("look_version", FIRST_LOOK_VERSIONS[look])
    return None if was == LOOK_VERSIONS[look] else str(was)
