"""Trot reference action generator pi_G (paper §II-B, eq. 3-10; docs/method.md §4), JAX API.

The ``jax.numpy`` form of the maths of :mod:`faultquad.envs.gaitcore`, on a :class:`GaitState`
pytree; pure, jit- and vmap-safe. :func:`reference_targets` chains it all,
``(GaitState, time, foot_force_z) -> (GaitState, q_ref (12,))``; :func:`init_gait_state` starts a
state and :func:`set_reference_leg` re-picks the reference leg after a fault onset. Pipeline,
phase convention and touch-down event: docs/architecture.md ("Reference gait").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from faultquad.envs import gaitcore as core
from faultquad.envs import robot
from faultquad.envs.gaitcore import (  # noqa: F401 (re-exported: part of this module's API)
    TROT_OFFSETS_FL_REF,
    TROT_OFFSETS_FR_REF,
    GaitConfig,
)


@struct.dataclass
class GaitState:
    """Per-environment generator state (lives in ``env State.info['gait']``).

    Attributes:
        t_touchdown: time (s) of the reference leg's last accepted touch-down event.
        prev_contact: whether the reference foot was in contact at the previous update (bool).
        ref_leg: reference leg, int32: 0 = FL, 1 = FR.
    """

    t_touchdown: jax.Array
    prev_contact: jax.Array
    ref_leg: jax.Array

    def as_tuple(self) -> core.ClockState:
        """``(t_touchdown, prev_contact, ref_leg)``, the state form of
        :mod:`faultquad.envs.gaitcore`."""
        return self.t_touchdown, self.prev_contact, self.ref_leg


def reference_leg(lock_mask: jax.Array) -> jax.Array:
    """Reference leg (int32): FL (0) unless any FL motor is locked, then FR (1) (§II-B).

    ``lock_mask`` is the (12,) bool motor-lock mask in the package's joint order.
    """
    return core.reference_leg(lock_mask, xp=jnp)


def init_gait_state(
    lock_mask: jax.Array, time: jax.Array | float = 0.0, prev_contact: bool = True
) -> GaitState:
    """Fresh state at ``time`` (s): the reference foot is treated as just touched down.

    ``prev_contact=True`` (standing start) means a foot already on the ground is not a
    rising edge.
    """
    return GaitState(*core.init_state(lock_mask, time, prev_contact, xp=jnp))


def clock(state: GaitState, time: jax.Array | float, cfg: GaitConfig) -> jax.Array:
    """Eq. 3 without an event: t_elapse = clip(t - t_TD, 0, T_stride) (s)."""
    return core.clock(state.t_touchdown, time, cfg, xp=jnp)


def update_clock(
    state: GaitState, time: jax.Array | float, foot_force_z: jax.Array, cfg: GaitConfig
) -> tuple[GaitState, jax.Array]:
    """Eq. 3-5 clock update with the touch-down event: ``(new_state, t_elapse)``, t_elapse (s)
    in ``[0, T_stride]``, 0 on the step a touch-down is accepted (:func:`gaitcore.update_clock`).

    ``time`` (s) is the current simulation time, ``foot_force_z`` the (4,) vertical foot forces
    (N), FL FR HL HR.
    """
    new, t_elapse = core.update_clock(state.as_tuple(), time, foot_force_z, cfg, xp=jnp)
    return GaitState(*new), t_elapse


def set_reference_leg(
    state: GaitState, lock_mask: jax.Array, time: jax.Array | float, cfg: GaitConfig
) -> GaitState:
    """Re-pick the reference leg after a fault onset, keeping every leg's phase continuous
    (``t_TD`` moves by half a stride on a switch; :func:`gaitcore.set_reference_leg`)."""
    return GaitState(*core.set_reference_leg(state.as_tuple(), lock_mask, time, cfg, xp=jnp))


def leg_clocks(t_elapse: jax.Array, ref_leg: jax.Array, cfg: GaitConfig) -> jax.Array:
    """Eq. 5: (4,) leg clocks t_i = t_elapse - dS_i T_stride (s), dS from eq. 6 / eq. 7."""
    return core.leg_clocks(t_elapse, ref_leg, cfg, xp=jnp)


def normalized_phase(t_i: jax.Array, cfg: GaitConfig) -> jax.Array:
    """Eq. 8: leg clock t_i (s) -> normalised phase S: swing in [0, 1), stance in [1, 2)."""
    return core.normalized_phase(t_i, cfg, xp=jnp)


def swing_curve(frac: jax.Array, cfg: GaitConfig) -> tuple[jax.Array, jax.Array]:
    """Eq. 9 swing (Bezier), frac = S in [0, 1]: offsets ``(x, z)`` (m) from the nominal foot."""
    return core.swing_curve(frac, cfg, xp=jnp)


def stance_curve(frac: jax.Array, cfg: GaitConfig) -> tuple[jax.Array, jax.Array]:
    """Eq. 9 stance, frac = S - 1 in [0, 1]: offsets ``(x, z)`` (m) from the nominal foot."""
    return core.stance_curve(frac, cfg, xp=jnp)


def foot_offsets(S: jax.Array, cfg: GaitConfig) -> jax.Array:
    """(..., 3) foot offsets (m) from the nominal foot for normalised phases S (eq. 9)."""
    return core.foot_offsets(S, cfg, xp=jnp)


def foot_targets(S: jax.Array, cfg: GaitConfig, yaw: jax.Array | float = 0.0) -> jax.Array:
    """(4, 3) foot targets (m) in the torso frame: nominal foot + ``foot_shift`` + eq. 9 offsets,
    strides scaled by the heading feedback for base yaw (rad) (:func:`gaitcore.stride_scales`)."""
    return core.foot_targets(S, cfg, yaw, xp=jnp)


def leg_fk(leg: jax.Array | int, q_leg: jax.Array) -> jax.Array:
    """Foot centre (3,) in the torso frame (m) for (abd, hip, knee) (rad); JAX twin of
    :func:`faultquad.envs.robot.leg_foot_position`."""
    return core.leg_fk(leg, q_leg, xp=jnp)


def leg_ik_unclipped(leg: jax.Array | int, p: jax.Array) -> jax.Array:
    """Closed-form IK (3,) (abd, hip, knee) (rad) for a torso-frame foot position p (3,) (m);
    unreachable targets are projected, never NaN; no joint-range clipping."""
    return core.leg_ik_unclipped(leg, p, xp=jnp)


def clip_to_joint_range(q: jax.Array) -> jax.Array:
    """Clip (..., 12) joint angles (rad) to robot.JOINT_RANGE."""
    return core.clip_to_joint_range(q, xp=jnp)


def leg_ik(leg: jax.Array | int, p: jax.Array, clip: bool = True) -> jax.Array:
    """IK for one leg (3,) (rad), optionally clipped to that leg's joint ranges."""
    return core.leg_ik(leg, p, clip, xp=jnp)


def legs_fk(q: jax.Array) -> jax.Array:
    """(12,) joint angles (rad) -> (4, 3) torso-frame foot positions (m).

    (A vmap over the legs, where :func:`gaitcore.legs_fk` broadcasts: the same numbers, and the
    program this module has always traced.)
    """
    q = jnp.asarray(q).reshape(robot.NUM_LEGS, 3)
    return jax.vmap(leg_fk)(jnp.arange(robot.NUM_LEGS), q)


def legs_ik(p: jax.Array, clip: bool = False) -> jax.Array:
    """(4, 3) torso-frame foot positions (m) -> (12,) joint angles (rad), eq. 10 (a vmap over the
    legs, as :func:`legs_fk`)."""
    q = jax.vmap(leg_ik_unclipped)(jnp.arange(robot.NUM_LEGS), jnp.asarray(p))
    q = q.reshape(robot.NUM_JOINTS)
    return clip_to_joint_range(q) if clip else q


def reference_phases(t_elapse: jax.Array, ref_leg: jax.Array, cfg: GaitConfig) -> jax.Array:
    """(4,) normalised phases S for the reference clock t_elapse (s) (eq. 5-8)."""
    return core.reference_phases(t_elapse, ref_leg, cfg, xp=jnp)


def reference_targets(
    state: GaitState,
    time: jax.Array | float,
    foot_force_z: jax.Array,
    cfg: GaitConfig,
    yaw: jax.Array | float = 0.0,
) -> tuple[GaitState, jax.Array]:
    """pi_G(s), eq. 10: clock update (eq. 3-5), phases (eq. 6-8), feet (eq. 9), IK (eq. 10).

    Args:
        state: :class:`GaitState` of this environment.
        time: simulation time (s) of the current control step.
        foot_force_z: (4,) vertical foot contact forces (N), FL FR HL HR.
        cfg: static :class:`GaitConfig`.
        yaw: base yaw (rad) from the commanded heading +x; read only by the heading feedback
            (``cfg.yaw_stride_gain > 0``).

    Returns:
        ``(new_state, q_ref)`` with q_ref (12,) reference joint angles (rad), clipped to the
        joint ranges if ``cfg.clip_ik``.
    """
    state, t_elapse = update_clock(state, time, foot_force_z, cfg)
    S = reference_phases(t_elapse, state.ref_leg, cfg)
    q_ref = legs_ik(foot_targets(S, cfg, yaw), clip=cfg.clip_ik)
    return state, q_ref
