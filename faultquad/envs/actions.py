"""Action modes: policy action (12,) in [-1, 1] -> desired joint angles (rad) (docs/method.md §6).

:func:`joint_targets` maps an action per :class:`ActionConfig` (``residual``: pi_G + bounded
residual; ``absolute``: around J_init; ``joint``: the angles themselves), clipped to the joint
ranges; :func:`reference_policy` is the zero action. The modes: docs/architecture.md ("Env and
reward terms").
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
