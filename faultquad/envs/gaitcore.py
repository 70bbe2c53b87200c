"""The trot reference generator's maths (paper eq. 3-10), written once against an array namespace.

Every function takes ``xp``: ``numpy`` (the default; :mod:`faultquad.export.inference`) or
``jax.numpy`` (:mod:`faultquad.envs.gait`); only numpy and :mod:`faultquad.envs.robot` are
imported. :class:`GaitConfig` holds the parameters, :func:`reference_targets` is pi_G end to end,
:class:`ReferenceGenerator` steps it with numpy state as :mod:`faultquad.envs.env` steps it.
Design notes: docs/architecture.md ("Reference gait").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from functools import cached_property
from math import comb
from typing import Any

import numpy as np

from faultquad.envs import robot

# Trot phase offsets dS (fraction of T_stride) per leg FL, FR, HL, HR.
TROT_OFFSETS_FL_REF = np.array([0.0, 0.5, 0.5, 0.0])  # eq. 6
TROT_OFFSETS_FR_REF = np.array([0.5, 0.0, 0.0, 0.5])  # eq. 7
_TROT_OFFSETS = np.stack([TROT_OFFSETS_FL_REF, TROT_OFFSETS_FR_REF])  # (2, 4), by ref_leg
_TIME_EPS = 1e-5  # s

Array = Any  # a numpy or a JAX array
ClockState = tuple[Array, Array, Array]  # (t_touchdown, prev_contact, ref_leg)


@dataclasses.dataclass(frozen=True)
class GaitConfig:
    """Static parameters of the reference generator (hashable: usable as a jit static arg).

    Attributes:
        T_sw: swing duration (s), the paper's empirical 0.2 s.
        v_d: desired forward speed (m/s), 0.5 in the paper.
        L_span: half stride length (m). Not given by the paper; 0.05 m makes T_st = T_sw
            (duty 0.5, a clean trot).
        stance_depth: sigma of eq. 9 (m). The stance curve is ``p_z = -sigma cos(pi p_x /
            (2 L_span))``: the foot is pushed *below* the nominal height by sigma at mid-stance
            (we flip the paper's sign so that stance presses into the ground, not lifts).
        swing_height: apex of the swing curve above the nominal foot height (m), at S = 0.5.
            0.06 m: the low end of the usual 0.06-0.10 m foot lift (docs/method.md §4); a lower lift
            means smaller swing-leg accelerations and reaction moments on the torso.
        bezier_overshoot: how far (fraction of L_span) the swing's middle control points reach
            beyond +-L_span (Hyun et al. / Minitaur-style retraction before lift-off and
            extension before touch-down). The curve itself stays inside +-(1 + overshoot) L_span.
        nominal_pose_leg: joint angles (abd, hip, knee) (rad) whose foot position is the
            nominal foot (the J_init standing pose).
        foot_shift: (x, y, z) shift (m), in the torso frame, of all four feet's stance/swing
            curves relative to ``nominal_feet`` (which stays the FK of ``nominal_pose_leg``).
            Default (-0.05, 0, 0): the whole-robot COM sits 2.7 cm behind the torso centre (legs
            fold backwards in the J_init pose) while the J_init feet are centred 0.8 cm in front
            of it, so unshifted feet leave the COM ~3.5 cm behind the middle of each trot
            diagonal; every diagonal stance then pitches the nose up and overloads the hind legs
            (the front feet lift together, the robot yaws and falls). Moving the feet back puts
            the support diagonals through the COM; -0.045 .. -0.055 m all walk straight in plain
            MuJoCo (the extra cm over the static offset compensates the hind knees' larger sag).
        contact_threshold: vertical foot force (N) above which the foot counts as in contact.
        td_accept_frac: a rising contact edge is accepted once
            ``t_elapse > T_st + td_accept_frac * T_sw`` (0 = anywhere in the swing).
        restart_on_saturated_contact: restart the cycle when the clock is saturated at
            T_stride and the reference foot is in contact (no rising edge possible).
        clip_ik: clip the IK joint targets to the joint ranges in :func:`reference_targets`.
        yaw_stride_gain: heading feedback (ours, not the paper's; 0 = the paper's generator),
            1/rad: with the base turned by yaw from the commanded heading +x, each leg's stride
            (the x of its swing and stance curves) is scaled by ``1 + side * clip(gain * yaw,
            -yaw_stride_max, yaw_stride_max)``, side +1 for the left legs and -1 for the right,
            so a nose turned left (yaw > 0) lengthens the left strides and turns it back.
        yaw_stride_max: the largest fraction by which the feedback lengthens or shortens a
            stride.
    """

    T_sw: float = 0.2
    v_d: float = 0.5
    L_span: float = 0.05
    stance_depth: float = 0.01
    swing_height: float = 0.06
    bezier_overshoot: float = 0.5
    nominal_pose_leg: tuple[float, float, float] = (0.0, -0.9, 1.8)
    foot_shift: tuple[float, float, float] = (-0.05, 0.0, 0.0)
    contact_threshold: float = 5.0
    td_accept_frac: float = 0.0
    restart_on_saturated_contact: bool = True
    clip_ik: bool = True
    yaw_stride_gain: float = 0.0
    yaw_stride_max: float = 0.5

    def __post_init__(self) -> None:
        if self.T_sw <= 0 or self.v_d <= 0 or self.L_span <= 0:
            raise ValueError("GaitConfig: T_sw, v_d and L_span must be positive")
        if not 0.0 <= self.td_accept_frac < 1.0:
            raise ValueError("GaitConfig: td_accept_frac must lie in [0, 1)")
        if self.swing_height <= 0 or self.stance_depth < 0 or self.bezier_overshoot < 0:
            raise ValueError("GaitConfig: swing_height > 0, stance_depth >= 0, overshoot >= 0")
        if self.yaw_stride_gain < 0 or not 0.0 <= self.yaw_stride_max < 1.0:
            raise ValueError("GaitConfig: yaw_stride_gain >= 0 and yaw_stride_max in [0, 1)")

    @property
    def T_st(self) -> float:  # noqa: N802 (paper symbol)
        """Stance duration (s): 2 L_span / v_d."""
        return 2.0 * self.L_span / self.v_d

    @property
    def T_stride(self) -> float:  # noqa: N802 (paper symbol)
        """Stride period (s): T_sw + T_st."""
        return self.T_sw + self.T_st

    @property
    def td_accept_after(self) -> float:
        """Minimum t_elapse (s) for a touch-down event to be accepted."""
        return self.T_st + self.td_accept_frac * self.T_sw

    @cached_property
    def nominal_feet(self) -> np.ndarray:
        """(4, 3) nominal foot positions (m) in the torso frame (FK of ``nominal_pose_leg``)."""
        q = np.asarray(self.nominal_pose_leg, dtype=np.float64)
        return np.stack([robot.leg_foot_position(leg, q) for leg in range(robot.NUM_LEGS)])

    @cached_property
    def swing_control_points(self) -> np.ndarray:
        """(12, 2) Bezier control points (x, z) (m) of the swing curve, eq. 9.

        Symmetric about x = 0 (so S = 0.5 is the apex, at x = 0), from (-L_span, 0) to
        (+L_span, 0). The second and second-to-last points are set so that the swing's start
        and end velocities equal the stance curve's (C1 junctions in x and z); the z profile
        ``0, e, a, a, a, b, b, a, a, a, e, 0`` (b = 1.3 a) is unimodal so the apex is the maximum,
        and a is solved so that z(0.5) = swing_height exactly.
        """
        n = 11  # degree
        L, o = self.L_span, self.bezier_overshoot
        ratio = self.T_sw / self.T_st  # swing time / stance time
        d = 2.0 * L * ratio / n  # x step matching the stance velocity -2 L / T_st
        e = np.pi * self.stance_depth * ratio / n  # z step matching the stance curve's dz/dt
        xs = np.array([-L, -L - d, -(1 + o) * L, -(1 + o) * L, -(1 + o) * L, 0.0])
        xs = np.concatenate([xs, -xs[::-1]])
        b0 = bernstein(n, 0.5, xp=np, dtype=np.float64)
        unit = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 1.3, 1.3, 1.0, 1.0, 1.0, 0.0, 0.0])
        edge = np.zeros(12)
        edge[[1, 10]] = e
        a = (self.swing_height - edge @ b0) / (unit @ b0)
        zs = edge + a * unit
        return np.stack([xs, zs], -1)


def config_from_dict(data: Mapping[str, Any]) -> GaitConfig:
    """A :class:`GaitConfig` from its stored form (a manifest's ``generator``: field -> value,
    lists for tuples); missing fields keep their defaults, unknown ones raise ValueError."""
    known = {f.name for f in dataclasses.fields(GaitConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown GaitConfig field(s) {unknown}; known: {sorted(known)}")
    return GaitConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


# --- Phase clock (eq. 3-8) ------------------------------------------------------------------


def reference_leg(lock_mask: Array, *, xp: Any = np) -> Array:
    """Reference leg (int32): FL (0) unless any FL motor is locked, then FR (1) (§II-B).

    ``lock_mask`` is the (..., 12) bool motor-lock mask in the package's joint order. (A lock on
    both front legs is outside the paper's single-lock setting; FR is then still used.)
    """
    fl_locked = xp.any(xp.asarray(lock_mask)[..., 0:3].astype(bool), axis=-1)
    return fl_locked.astype(xp.int32)


def init_state(
    lock_mask: Array, time: Array | float = 0.0, prev_contact: bool = True, *, xp: Any = np
) -> ClockState:
    """Fresh state at ``time`` (s): the reference foot is treated as just touched down.

    ``prev_contact=True`` (standing start) means a foot already on the ground is not a
    rising edge.
    """
    ref = reference_leg(lock_mask, xp=xp)
    t_touchdown = xp.asarray(time, dtype=xp.float32) * xp.ones_like(ref, xp.float32)
    return t_touchdown, xp.full(ref.shape, prev_contact, dtype=bool), ref


def clock(t_touchdown: Array, time: Array | float, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """Eq. 3 without an event: t_elapse = clip(t - t_TD, 0, T_stride) (s)."""
    return xp.clip(time - t_touchdown, 0.0, cfg.T_stride)


def update_clock(
    state: ClockState,
    time: Array | float,
    foot_force_z: Array,
    cfg: GaitConfig,
    *,
    xp: Any = np,
) -> tuple[ClockState, Array]:
    """Eq. 3-5 clock update with the touch-down *event* (docs/method.md §4).

    Args:
        state: previous ``(t_touchdown, prev_contact, ref_leg)``.
        time: current simulation time (s), non-decreasing within an episode.
        foot_force_z: (4,) vertical contact force per foot (N), FL FR HL HR.
        cfg: static :class:`GaitConfig`.

    Returns:
        ``(new_state, t_elapse)`` with ``t_elapse`` (s) in ``[0, T_stride]``; it is 0 on the
        step a touch-down is accepted.
    """
    t_touchdown, prev_contact, ref_leg = state
    t_elapse = clock(t_touchdown, time, cfg, xp=xp)
    contact = xp.take(foot_force_z, ref_leg, axis=-1) > cfg.contact_threshold
    rising = contact & ~prev_contact
    late = t_elapse > cfg.td_accept_after
    accept = rising & late
    if cfg.restart_on_saturated_contact:
        # (a small tolerance: float32 times n * dt may land just below T_stride)
        accept = accept | (contact & (t_elapse >= cfg.T_stride - _TIME_EPS))
    new_td = xp.where(accept, time, t_touchdown).astype(t_touchdown.dtype)
    t_elapse = xp.where(accept, 0.0, t_elapse)
    return (new_td, contact, ref_leg), t_elapse


def set_reference_leg(
    state: ClockState, lock_mask: Array, time: Array | float, cfg: GaitConfig, *, xp: Any = np
) -> ClockState:
    """Re-pick the reference leg after a fault onset, keeping every leg's phase continuous.

    Switching FL <-> FR shifts dS by half a stride, so ``t_TD`` is moved by ``T_stride / 2``
    (modulo ``T_stride``) and the leg clocks t_i are unchanged (mod T_stride). ``prev_contact``
    is set to True (conservative: no spurious rising edge on the new reference foot).
    """
    t_touchdown, prev_contact, ref_leg = state
    new_ref = reference_leg(lock_mask, xp=xp)
    changed = new_ref != ref_leg
    t_e = clock(t_touchdown, time, cfg, xp=xp)
    t_e_new = xp.mod(t_e - 0.5 * cfg.T_stride, cfg.T_stride)
    return (
        xp.where(changed, time - t_e_new, t_touchdown).astype(t_touchdown.dtype),
        xp.where(changed, True, prev_contact),
        new_ref,
    )


def leg_clocks(t_elapse: Array, ref_leg: Array, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """Eq. 5: (4,) leg clocks t_i = t_elapse - dS_i T_stride (s), dS from eq. 6 / eq. 7.

    t_i may be negative (down to -T_stride/2); :func:`normalized_phase` wraps it as eq. 8 does.
    """
    offsets = xp.asarray(_TROT_OFFSETS, xp.float32)[ref_leg]
    return xp.asarray(t_elapse)[..., None] - offsets * cfg.T_stride


def normalized_phase(t_i: Array, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """Eq. 8: leg clock t_i (s) -> normalised phase S: swing in [0, 1), stance in [1, 2).

    t_i is first wrapped into ``tau in [0, T_stride)`` (eq. 8's two negative-t cases are the
    same as adding T_stride); ``tau < T_st`` is stance (``S = 1 + tau / T_st``, S = 1 at
    touch-down), the rest is swing (``S = (tau - T_st) / T_sw``).
    """
    tau = xp.mod(t_i, cfg.T_stride)
    stance = tau < cfg.T_st
    return xp.where(stance, 1.0 + tau / cfg.T_st, (tau - cfg.T_st) / cfg.T_sw)


def reference_phases(t_elapse: Array, ref_leg: Array, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """(4,) normalised phases S for the reference clock t_elapse (s) (eq. 5-8)."""
    return normalized_phase(leg_clocks(t_elapse, ref_leg, cfg, xp=xp), cfg, xp=xp)


# --- Foot curves (eq. 9) --------------------------------------------------------------------


def bernstein(n: int, t: Array | float, *, xp: Any = np, dtype: Any = None) -> Array:
    """(..., n + 1) Bernstein basis B_k^n(t); coefficients in ``dtype`` (default float32)."""
    k = np.arange(n + 1)
    coef = xp.asarray([comb(n, int(i)) for i in k], xp.float32 if dtype is None else dtype)
    t = xp.asarray(t)[..., None]
    return coef * t**k * (1.0 - t) ** (n - k)


def swing_curve(frac: Array, cfg: GaitConfig, *, xp: Any = np) -> tuple[Array, Array]:
    """Eq. 9 swing: Bezier curve sum_k c_k B_k^n(frac), frac = S in [0, 1].

    Returns offsets ``(x, z)`` (m) from the nominal foot: from (-L_span, 0) to (+L_span, 0),
    apex z = swing_height at frac = 0.5.
    """
    cp = cfg.swing_control_points
    frac = xp.clip(frac, 0.0, 1.0)
    basis = bernstein(cp.shape[0] - 1, frac, xp=xp)
    cp = xp.asarray(cp, basis.dtype)
    return basis @ cp[:, 0], basis @ cp[:, 1]


def stance_curve(frac: Array, cfg: GaitConfig, *, xp: Any = np) -> tuple[Array, Array]:
    """Eq. 9 stance, frac = S - 1 in [0, 1]: offsets ``(x, z)`` (m) from the nominal foot.

    ``x = L_span (1 - 2 frac)`` (from +L_span to -L_span), ``z = -sigma cos(pi x / (2 L_span))``
    (sign flipped vs. the paper: the foot presses sigma below nominal height at mid-stance).
    """
    frac = xp.clip(frac, 0.0, 1.0)
    x = cfg.L_span * (1.0 - 2.0 * frac)
    z = -cfg.stance_depth * xp.cos(xp.pi * x / (2.0 * cfg.L_span))
    return x, z


def foot_offsets(S: Array, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """(..., 3) foot offsets (m) from the nominal foot for normalised phases S (eq. 9)."""
    sx, sz = swing_curve(S, cfg, xp=xp)
    tx, tz = stance_curve(S - 1.0, cfg, xp=xp)
    swing = S < 1.0
    x = xp.where(swing, sx, tx)
    z = xp.where(swing, sz, tz)
    return xp.stack([x, xp.zeros_like(x), z], -1)


def stride_scales(yaw: Array | float, cfg: GaitConfig, *, xp: Any = np) -> Array:
    """(..., 4) per-leg stride scales of the heading feedback for base yaw (rad) from the
    commanded heading: ``1 + side * clip(yaw_stride_gain * yaw, +-yaw_stride_max)``."""
    turn = xp.clip(
        cfg.yaw_stride_gain * xp.asarray(yaw, xp.float32), -cfg.yaw_stride_max, cfg.yaw_stride_max
    )
    return 1.0 + xp.asarray(robot.LEG_SIGN_Y, xp.float32) * turn[..., None]


def foot_targets(S: Array, cfg: GaitConfig, yaw: Array | float = 0.0, *, xp: Any = np) -> Array:
    """(4, 3) foot targets (m) in the torso frame: nominal foot + ``foot_shift`` + eq. 9 offsets,
    their x scaled per leg by the heading feedback (:func:`stride_scales`; none at gain 0)."""
    base = cfg.nominal_feet + np.asarray(cfg.foot_shift, np.float64)
    offsets = foot_offsets(S, cfg, xp=xp)
    if cfg.yaw_stride_gain > 0:
        x = offsets[..., 0] * stride_scales(yaw, cfg, xp=xp)
        offsets = xp.stack([x, offsets[..., 1], offsets[..., 2]], -1)
    return xp.asarray(base, xp.float32) + offsets


# --- Kinematics (eq. 10; robot.py geometry and sign convention) -----------------------------


def _leg_consts(leg: Array | int, dtype: Any, xp: Any) -> tuple[Array, Array]:
    hip = xp.asarray(robot.HIP_POSITIONS, dtype)[leg]
    y_off = xp.asarray(robot.LEG_SIGN_Y * robot.THIGH_OFFSET_Y, dtype)[leg]
    return hip, y_off


def leg_fk(leg: Array | int, q_leg: Array, *, xp: Any = np) -> Array:
    """Foot centre (..., 3) in the torso frame (m) for (..., 3) (abd, hip, knee) (rad) of leg
    ``leg`` (an int, or an array broadcasting against q_leg's leading axes); the array twin of
    :func:`faultquad.envs.robot.leg_foot_position`."""
    q_leg = xp.asarray(q_leg)
    dtype = q_leg.dtype if xp.issubdtype(q_leg.dtype, xp.floating) else xp.float32
    hip_pos, y = _leg_consts(leg, dtype, xp)
    abd, hip, knee = q_leg[..., 0], q_leg[..., 1], q_leg[..., 2]
    l1, l2 = robot.THIGH_LENGTH, robot.SHANK_LENGTH
    x = l1 * xp.sin(hip) + l2 * xp.sin(hip + knee)
    z = -l1 * xp.cos(hip) - l2 * xp.cos(hip + knee)
    c, s = xp.cos(abd), xp.sin(abd)
    return hip_pos + xp.stack([x, c * y - s * z, s * y + c * z], -1)


def leg_ik_unclipped(leg: Array | int, p: Array, *, xp: Any = np) -> Array:
    """Closed-form IK (..., 3) (abd, hip, knee) (rad) for torso-frame foot positions p (..., 3)
    (m) of leg ``leg`` (int or broadcasting array).

    Abduction: the leg-plane point (y_off, z_l) rotated about +x must hit the hip-relative
    (r_y, r_z); we take the foot-below-hip solution z_l = -sqrt(r_y^2 + r_z^2 - y_off^2).
    Then the planar 2-link chain about -y with the knee-backward branch (knee > 0, as J_init).
    Unreachable targets are projected (clamped cosines), never NaN. No joint-range clipping.
    """
    p = xp.asarray(p)
    hip_pos, y_off = _leg_consts(leg, p.dtype, xp)
    r = p - hip_pos
    ry, rz = r[..., 1], r[..., 2]
    zl = -xp.sqrt(xp.maximum(ry * ry + rz * rz - y_off * y_off, 0.0))
    abd = xp.arctan2(rz, ry) - xp.arctan2(zl, y_off)
    abd = xp.arctan2(xp.sin(abd), xp.cos(abd))  # wrap to (-pi, pi]
    x = r[..., 0]
    l1, l2 = robot.THIGH_LENGTH, robot.SHANK_LENGTH
    d2 = x * x + zl * zl
    cos_k = xp.clip((d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2), -1.0, 1.0)
    knee = xp.arccos(cos_k)
    hip = xp.arctan2(x, -zl) - xp.arctan2(l2 * xp.sin(knee), l1 + l2 * xp.cos(knee))
    return xp.stack([abd, hip, knee], -1)


def clip_to_joint_range(q: Array, *, xp: Any = np) -> Array:
    """Clip (..., 12) joint angles (rad) to robot.JOINT_RANGE."""
    lo = xp.asarray(robot.JOINT_RANGE[:, 0], q.dtype)
    hi = xp.asarray(robot.JOINT_RANGE[:, 1], q.dtype)
    return xp.clip(q, lo, hi)


def leg_ik(leg: Array | int, p: Array, clip: bool = True, *, xp: Any = np) -> Array:
    """IK for one leg (3,) (rad), optionally clipped to that leg's joint ranges."""
    q = leg_ik_unclipped(leg, p, xp=xp)
    if clip:
        rng = xp.asarray(robot.JOINT_RANGE_BY_KIND, q.dtype)
        q = xp.clip(q, rng[:, 0], rng[:, 1])
    return q


def legs_fk(q: Array, *, xp: Any = np) -> Array:
    """(12,) joint angles (rad) -> (4, 3) torso-frame foot positions (m)."""
    q = xp.asarray(q).reshape(robot.NUM_LEGS, 3)
    return leg_fk(xp.arange(robot.NUM_LEGS), q, xp=xp)


def legs_ik(p: Array, clip: bool = False, *, xp: Any = np) -> Array:
    """(4, 3) torso-frame foot positions (m) -> (12,) joint angles (rad), eq. 10."""
    q = leg_ik_unclipped(xp.arange(robot.NUM_LEGS), xp.asarray(p), xp=xp)
    q = q.reshape(robot.NUM_JOINTS)
    return clip_to_joint_range(q, xp=xp) if clip else q


# --- pi_G end to end ------------------------------------------------------------------------


def reference_targets(
    state: ClockState,
    time: Array | float,
    foot_force_z: Array,
    cfg: GaitConfig,
    yaw: Array | float = 0.0,
    *,
    xp: Any = np,
) -> tuple[ClockState, Array]:
    """pi_G(s), eq. 10: clock update (eq. 3-5), phases (eq. 6-8), feet (eq. 9), IK (eq. 10).

    ``yaw`` (rad) is the base's yaw from the commanded heading, read only by the heading
    feedback (``cfg.yaw_stride_gain > 0``). Returns ``(new_state, q_ref)`` with q_ref (12,)
    reference joint angles (rad), clipped to the joint ranges if ``cfg.clip_ik``.
    """
    state, t_elapse = update_clock(state, time, foot_force_z, cfg, xp=xp)
    S = reference_phases(t_elapse, state[2], cfg, xp=xp)
    q_ref = legs_ik(foot_targets(S, cfg, yaw, xp=xp), clip=cfg.clip_ik, xp=xp)
    return state, q_ref


class ReferenceGenerator:
    """pi_G with numpy state for one robot, stepped as :mod:`faultquad.envs.env` steps it.

    ``reset(lock_mask)`` at the start of an episode; then once per control step
    ``step(time, foot_force_z, lock_mask) -> q_ref (12,)`` (rad), with the control step's time
    (s; kept in float32 as the env keeps it), the vertical foot forces measured with that step's
    observation (N, FL FR HL HR) and the locks in force at that time (the reference leg is
    re-picked first, :func:`set_reference_leg`, then :func:`reference_targets`).
    """

    def __init__(self, cfg: GaitConfig | None = None) -> None:
        self.cfg = cfg or GaitConfig()
        self.reset()

    def reset(self, lock_mask: Array | None = None, time: float = 0.0) -> None:
        """Fresh state: the reference foot just touched down at ``time`` (s)."""
        mask = np.zeros(robot.NUM_JOINTS, bool) if lock_mask is None else lock_mask
        self.state: ClockState = init_state(np.asarray(mask, bool), np.float32(time))

    @property
    def ref_leg(self) -> int:
        """The current reference leg: 0 = FL, 1 = FR."""
        return int(self.state[2])

    def step(
        self, time: float, foot_force_z: Array, lock_mask: Array, yaw: float = 0.0
    ) -> np.ndarray:
        """q_ref (12,) (rad) for this control step; advances the clock. ``yaw`` (rad): the
        base's yaw in that step's observation (read by the heading feedback only)."""
        t = np.float32(time)
        force = np.asarray(foot_force_z, np.float32)
        state = set_reference_leg(self.state, np.asarray(lock_mask, bool), t, self.cfg)
        self.state, q_ref = reference_targets(state, t, force, self.cfg, np.float32(yaw))
        return q_ref
