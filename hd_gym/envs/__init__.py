"""The BennuHD Gymnasium environments and their registration.

``register_envs()`` (run by ``import hd_gym``) registers ``BennuHD-v0`` (discrete G x G
target grid) and ``BennuHDContinuous-v0`` (image-plane offset) with string entry points, so
registering imports neither torch nor pyrender. It is idempotent.
"""

from __future__ import annotations

from hd_gym.envs.config import CONFIG_DOC, DEFAULT_CONFIG, QUICK_CONFIG, make_config

__all__ = [
    "CONFIG_DOC",
    "DEFAULT_CONFIG",
    "ENV_IDS",
    "QUICK_CONFIG",
    "make_config",
    "register_envs",
]

ENV_IDS: dict[str, str] = {
    "BennuHD-v0": "hd_gym.envs.bennu_hd:BennuHDEnv",
    "BennuHDContinuous-v0": "hd_gym.envs.bennu_hd:BennuHDContinuousEnv",
}


def register_envs() -> tuple[str, ...]:
    """Register the BennuHD ids with Gymnasium (once); returns the ids."""
    from gymnasium.envs.registration import register, registry

    for env_id, entry in ENV_IDS.items():
        if env_id not in registry:
            # No TimeLimit: every episode terminates at its D-th decision, whatever D is.
            register(id=env_id, entry_point=entry)
    return tuple(ENV_IDS)


def __getattr__(name: str):  # noqa: ANN202 - lazy exports keep registration torch-free
    if name in ("BennuHDEnv", "BennuHDContinuousEnv", "STATE_FIELDS"):
        from hd_gym.envs import bennu_hd

        return getattr(bennu_hd, name)
    if name == "FullMapsInInfo":
        from hd_gym.envs.wrappers import FullMapsInInfo

        return FullMapsInInfo
    if name in ("LiveSource", "make_view"):
        from hd_gym.envs import live

        return getattr(live, name)
    raise AttributeError(f"module 'hd_gym.envs' has no attribute {name!r}")


register_envs()
