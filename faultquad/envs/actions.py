"""Action modes: policy action (12,) in [-1, 1] -> desired joint angles (rad) (docs/method.md §6).

- ``residual`` (Ref+SAC, Ref+MetaRL; eq. 2): ``q = q_ref + residual_bound * clip(a, -1, 1)``
  with ``q_ref = pi_G(s)`` from :func:`faultquad.envs.gait.reference_targets`.
- ``absolute`` (NoRef+SAC, NoRef+MetaRL): ``q = J_init + absolute_bound * clip(a, -1, 1)``,
  the paper's J_final = J_init + J_act with J_act within [+-0.2, +-0.7, +-0.7] per leg.
- ``joint``: the action *is* the desired joint angles (rad), no scaling (scripted controllers,
  tests, MPC baselines that plan in joint space).

Every mode clips the result to the joint ranges (``robot.JOINT_RANGE``). A locked motor's
target is ignored by the env (the lock is mechanical, see ``faultquad.envs.env``), not here.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.envs import robot

ACTION_MODES: tuple[str, ...] = ("residual", "absolute", "joint")


@dataclasses.dataclass(frozen=True)
class ActionConfig:
    """Static action-mapping parameters (hashable: usable as a jit static arg).

    Attributes:
        mode: one of ``ACTION_MODES``.
        residual_bound: residual half-range (rad) per joint kind (abd, hip, knee). Default
            (0.2, 0.4, 0.4): abduction matches the paper's J_act range (no turning needed);
            0.4 rad on hip and knee is about 60 % of the reference's own swing of those joints
            over a stride (hip -1.38..-0.68, knee 1.74..2.26 rad with the default gait), enough
            to move a healthy leg's foot by several cm to compensate a locked joint, while
            keeping the generator's rhythm dominant.
        absolute_bound: half-range (rad) per kind around J_init, the paper's (0.2, 0.7, 0.7).
    """

    mode: str = "residual"
    residual_bound: tuple[float, float, float] = (0.2, 0.4, 0.4)
    absolute_bound: tuple[float, float, float] = (0.2, 0.7, 0.7)

    def __post_init__(self) -> None:
        if self.mode not in ACTION_MODES:
            raise ValueError(
                f"ActionConfig.mode must be one of {', '.join(map(repr, ACTION_MODES))}; "
                f"got {self.mode!r}"
            )
        for name in ("residual_bound", "absolute_bound"):
            bound = tuple(getattr(self, name))
            if len(bound) != 3 or any(b < 0 for b in bound):
                raise ValueError(f"ActionConfig.{name} must be 3 non-negative values (rad)")
            object.__setattr__(self, name, tuple(float(b) for b in bound))

    def bound(self) -> np.ndarray:
        """(12,) per-joint half-range (rad) of the current mode (zeros for ``joint``)."""
        if self.mode == "residual":
            return np.tile(np.asarray(self.residual_bound), robot.NUM_LEGS)
        if self.mode == "absolute":
            return np.tile(np.asarray(self.absolute_bound), robot.NUM_LEGS)
        return np.zeros(robot.NUM_JOINTS)


def joint_targets(policy_action: jax.Array, q_ref: jax.Array, cfg: ActionConfig) -> jax.Array:
    """Map a policy action (..., 12) to desired joint angles (..., 12) (rad).

    Args:
        policy_action: in [-1, 1] for ``residual`` / ``absolute`` (clipped here); desired
            angles (rad) for ``joint``.
        q_ref: (..., 12) reference joint angles (rad) of pi_G; used by ``residual`` only.
        cfg: static :class:`ActionConfig`.

    Returns:
        desired joint angles (rad), clipped to the joint ranges.
    """
    a = jnp.asarray(policy_action)
    dtype = a.dtype if jnp.issubdtype(a.dtype, jnp.floating) else jnp.float32
    a = a.astype(dtype)
    bound = jnp.asarray(cfg.bound(), dtype)
    if cfg.mode == "residual":
        q = jnp.asarray(q_ref, dtype) + bound * jnp.clip(a, -1.0, 1.0)
    elif cfg.mode == "absolute":
        q = jnp.asarray(robot.J_INIT, dtype) + bound * jnp.clip(a, -1.0, 1.0)
    else:  # joint
        q = a
    lo = jnp.asarray(robot.JOINT_RANGE[:, 0], dtype)
    hi = jnp.asarray(robot.JOINT_RANGE[:, 1], dtype)
    return jnp.clip(q, lo, hi)


def reference_policy(obs: jax.Array, rng: jax.Array | None = None) -> jax.Array:
    """Zero action (..., 12): pure pi_G in ``residual`` mode (J_init in ``absolute`` mode)."""
    del rng
    obs = jnp.asarray(obs)
    return jnp.zeros(obs.shape[:-1] + (robot.NUM_JOINTS,), jnp.float32)
