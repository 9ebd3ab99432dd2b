"""Hazard-detection gymnasium: terrain, gravity, ALHAT ground truth (more modules follow)."""

import hd_gym.envs  # noqa: E402, F401 - registers BennuHD-v0 and BennuHDContinuous-v0
