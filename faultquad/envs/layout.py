"""The (37,) observation layout, defined once: :data:`OBS_SLICES` for the env and its readers,
:data:`OBSERVATION_LAYOUT` for export manifests. No imports, so the numpy-only export and
inference path reads it without jax or mujoco.
"""

from __future__ import annotations

from typing import Any

# (key, size, unit, manifest name, extra manifest fields), in observation order.
_FIELDS: tuple[tuple[str, int, str, str, dict[str, str]], ...] = (
    ("base_lin_vel", 3, "m/s", "base_lin_vel", {"frame": "base"}),
    ("rpy", 3, "rad", "roll_pitch_yaw", {}),
    ("base_ang_vel", 3, "rad/s", "base_ang_vel", {"frame": "base"}),
    ("joint_pos", 12, "rad", "joint_pos", {}),
    ("joint_vel", 12, "rad/s", "joint_vel", {}),
    ("foot_contact", 4, "0/1", "foot_contact", {"order": "FL FR HL HR"}),
)


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for key, size, *_ in _FIELDS:
        out[key] = slice(start, start + size)
        start += size
    return out


#: Where each part of the observation lies (``obs[OBS_SLICES["rpy"]]``).
OBS_SLICES: dict[str, slice] = _slices()
OBS_SIZE: int = sum(size for _, size, *_ in _FIELDS)
#: The layout as export manifests record it (``manifest["observation"]["layout"]``).
OBSERVATION_LAYOUT: tuple[dict[str, Any], ...] = tuple(
    {"name": name, "start": OBS_SLICES[key].start, "stop": OBS_SLICES[key].stop, "unit": unit}
    | extra
    for key, _, unit, name, extra in _FIELDS
)
