"""Robot constants of the Lite3-class quadruped (docs/method.md §1) and the MJCF loader.

Plain constants and pure functions of them: the joint order (:data:`JOINT_NAMES`), joint ranges,
torque and speed limits, leg geometry, PD gains and the standing pose :data:`J_INIT`;
:func:`leg_foot_position` (numpy forward kinematics), :func:`mjcf_path` and :func:`load_model`.
Only numpy is imported at import time (mujoco by :func:`load_model`, when called). Conventions:
docs/architecture.md ("Robot and MJCF").
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import mujoco

LEG_NAMES: tuple[str, ...] = ("FL", "FR", "HL", "HR")
JOINT_KINDS: tuple[str, ...] = ("abd", "hip", "knee")
JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{kind}" for leg in LEG_NAMES for kind in JOINT_KINDS)
NUM_LEGS = 4
NUM_JOINTS = 12

# Per joint kind (abd, hip, knee).
JOINT_RANGE_BY_KIND = np.array([[-0.523, 0.523], [-2.67, 0.314], [0.524, 2.792]])  # rad
TORQUE_LIMIT_BY_KIND = np.array([24.0, 24.0, 36.0])  # N·m
SPEED_LIMIT_BY_KIND = np.array([26.2, 26.2, 17.3])  # rad/s

JOINT_RANGE = np.tile(JOINT_RANGE_BY_KIND, (NUM_LEGS, 1))  # (12, 2) rad
TORQUE_LIMIT = np.tile(TORQUE_LIMIT_BY_KIND, NUM_LEGS)  # (12,) N·m
SPEED_LIMIT = np.tile(SPEED_LIMIT_BY_KIND, NUM_LEGS)  # (12,) rad/s

STAND_POSE_LEG = np.array([0.0, -0.9, 1.8])  # rad, the paper's J_init for one leg
J_INIT = np.tile(STAND_POSE_LEG, NUM_LEGS)  # (12,) rad

# PD law tau = kp (q_des - q) - kd qd, clipped to TORQUE_LIMIT (docs/method.md §2).
# Tuned on the default scene (tests/test_env.py::test_stands_still): kp = 80 keeps the standing
# sag under 0.09 rad and the explicit PD stable at dt = 0.004 s with the 0.01 kg·m² armature.
PD_KP = np.tile(np.array([80.0, 80.0, 80.0]), NUM_LEGS)  # N·m/rad
PD_KD = np.tile(np.array([2.0, 2.0, 2.0]), NUM_LEGS)  # N·m·s/rad

# Geometry (m), from the published Lite3 figures.
HIP_OFFSET_X = 0.1745  # torso centre -> abduction joint, forward/backward
HIP_OFFSET_Y = 0.062  # torso centre -> abduction joint, left/right
THIGH_OFFSET_Y = 0.0974  # abduction joint -> hip joint, lateral
THIGH_LENGTH = 0.200  # hip joint -> knee joint
SHANK_LENGTH = 0.210  # knee joint -> foot centre
FOOT_RADIUS = 0.022

# +1 for legs in front / on the left, -1 behind / on the right.
LEG_SIGN_X = np.array([1.0, 1.0, -1.0, -1.0])
LEG_SIGN_Y = np.array([1.0, -1.0, 1.0, -1.0])
HIP_POSITIONS = np.stack([LEG_SIGN_X * HIP_OFFSET_X, LEG_SIGN_Y * HIP_OFFSET_Y, np.zeros(4)], -1)

# Masses (kg), docs/method.md §1.
TORSO_MASS = 5.61
HIP_MASS = 0.55
THIGH_MASS = 0.86
SHANK_MASS = 0.153
FOOT_MASS = 0.02
TOTAL_MASS = TORSO_MASS + NUM_LEGS * (HIP_MASS + THIGH_MASS + SHANK_MASS + FOOT_MASS)


def leg_foot_position(leg: int, q_leg: np.ndarray) -> np.ndarray:
    """Foot centre in the torso frame (m) for one leg's (abd, hip, knee) angles (rad), numpy.

    A reference implementation kept next to the constants so tests can compare it with both
    MuJoCo's own forward kinematics and the JAX kinematics in :mod:`faultquad.envs.gait`.
    """
    abd, hip, knee = (float(v) for v in q_leg)
    # In the abduction-rotated frame: lateral thigh offset, then the planar 2-link chain
    # turning about -y (x forward, z up).
    x = THIGH_LENGTH * np.sin(hip) + SHANK_LENGTH * np.sin(hip + knee)
    z = -THIGH_LENGTH * np.cos(hip) - SHANK_LENGTH * np.cos(hip + knee)
    y = LEG_SIGN_Y[leg] * THIGH_OFFSET_Y
    # Abduction about +x.
    c, s = np.cos(abd), np.sin(abd)
    return HIP_POSITIONS[leg] + np.array([x, c * y - s * z, s * y + c * z])


def standing_height() -> float:
    """Torso-centre height (m) above the floor in the J_init pose on flat ground."""
    return float(-leg_foot_position(0, STAND_POSE_LEG)[2] + FOOT_RADIUS)


def mjcf_path(name: str = "scene.xml") -> str:
    """Path of an MJCF file: ``faultquad/mjcf/`` of an installed wheel (setuptools maps the
    repository's top-level ``mjcf/`` there), else ``mjcf/`` of the checkout (editable install,
    or run from the repository root)."""
    here = Path(__file__).resolve()
    candidates = (here.parents[1] / "mjcf", here.parents[2] / "mjcf")
    for folder in candidates:
        if (folder / name).is_file():
            return str(folder / name)
    raise FileNotFoundError(
        f"MJCF file {name!r} is in neither {candidates[0]} (installed) nor {candidates[1]} "
        "(checkout)"
    )


def load_model(name: str = "scene.xml") -> mujoco.MjModel:
    """Load a packaged MJCF scene as a MuJoCo model."""
    import mujoco  # here, not at the top: the constants are numpy-only (faultquad.envs.gaitcore)

    return mujoco.MjModel.from_xml_path(mjcf_path(name))
