"""Tests of the trot reference generator (faultquad.envs.gait) and action modes
(faultquad.envs.actions).

Kept small for a 2-core CPU: few jit compilations, small batches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.envs import actions, gait, robot

CFG = gait.GaitConfig()
DT = 0.02  # s, control step used to drive the clock
LO, HI = robot.JOINT_RANGE_BY_KIND[:, 0], robot.JOINT_RANGE_BY_KIND[:, 1]


def _lock(*names: str) -> np.ndarray:
    mask = np.zeros(robot.NUM_JOINTS, bool)
    for n in names:
        mask[robot.JOINT_NAMES.index(n)] = True
    return mask


# --- Kinematics ---------------------------------------------------------------------------


def test_jax_fk_matches_numpy_reference():
    rng = np.random.default_rng(0)
    q = rng.uniform(LO, HI, size=(64, 3))
    legs = np.arange(64) % 4
    with jax.enable_x64(True):
        p = np.asarray(jax.jit(jax.vmap(gait.leg_fk))(jnp.asarray(legs), jnp.asarray(q)))
    ref = np.stack([robot.leg_foot_position(int(lg), qi) for lg, qi in zip(legs, q, strict=True)])
    np.testing.assert_allclose(p, ref, atol=1e-12)
    # default float32 path agrees to float32 precision
    p32 = np.asarray(gait.legs_fk(jnp.asarray(q[:4].reshape(-1), jnp.float32)))
    ref4 = np.stack([robot.leg_foot_position(i, q[i]) for i in range(4)])
    np.testing.assert_allclose(p32, ref4, atol=2e-6)


@jax.jit
def _roundtrip(legs, q):
    p = jax.vmap(gait.leg_fk)(legs, q)
    q2 = jax.vmap(gait.leg_ik_unclipped)(legs, p)
    return p, q2, jax.vmap(gait.leg_fk)(legs, q2)


def test_fk_ik_roundtrip_float64():
    """FK(IK(p)) = p over the reachable workspace (joint angles sampled in their ranges)."""
    rng = np.random.default_rng(1)
    n = 2000
    q = rng.uniform(LO, HI, size=(n, 3))
    legs = np.arange(n) % 4
    with jax.enable_x64(True):
        p, q2, p2 = (np.asarray(a) for a in _roundtrip(jnp.asarray(legs), jnp.asarray(q)))
    assert p.dtype == np.float64
    err = np.linalg.norm(p2 - p, axis=-1)
    assert err.max() < 1e-6, err.max()
    # Where the sample lies on the IK's branch (foot below the hip in the leg plane), the
    # angles themselves are recovered.
    zl = -0.2 * np.cos(q[:, 1]) - 0.21 * np.cos(q[:, 1] + q[:, 2])
    on_branch = zl < -0.02
    assert on_branch.sum() > n // 3
    np.testing.assert_allclose(q2[on_branch], q[on_branch], atol=1e-8)


def test_fk_ik_roundtrip_float32_gait_workspace():
    """Default float32: honest tolerance 1e-5 m around the gait's workspace."""
    rng = np.random.default_rng(2)
    q = rng.uniform([-0.3, -1.6, 1.0], [0.3, -0.3, 2.5], size=(256, 3)).astype(np.float32)
    legs = np.arange(256) % 4
    p, _, p2 = (np.asarray(a) for a in _roundtrip(jnp.asarray(legs), jnp.asarray(q)))
    assert np.abs(p2 - p).max() < 1e-5


def test_ik_of_nominal_foot_is_standing_pose():
    q = np.asarray(gait.legs_ik(jnp.asarray(CFG.nominal_feet, jnp.float32)))
    np.testing.assert_allclose(q, robot.J_INIT, atol=1e-5)
    # nominal foot is under the hip plus the lateral thigh offset, at the J_init height
    nom = CFG.nominal_feet
    np.testing.assert_allclose(nom[:, 1], robot.LEG_SIGN_Y * (0.062 + 0.0974), atol=1e-12)
    np.testing.assert_allclose(nom[:, 2], -0.41 * np.cos(0.9), atol=1e-12)


def test_ik_clipping_and_unreachable_is_finite():
    far = jnp.asarray(CFG.nominal_feet[0] + np.array([0.0, 0.0, -1.0]), jnp.float32)
    q_unclipped = np.asarray(gait.leg_ik_unclipped(0, far))
    q = np.asarray(gait.leg_ik(0, far))
    assert np.all(np.isfinite(q_unclipped))
    assert q_unclipped[2] < LO[2]  # fully stretched knee is out of range ...
    assert np.all(q >= LO - 1e-7) and np.all(q <= HI + 1e-7)  # ... and clipped


# --- Phase clock --------------------------------------------------------------------------


@jax.jit
def _run_clock(lock_mask, forces):
    """Drive update_clock with forces (N, 4) at times k * DT; returns t_elapse (N,), ref_leg."""
    state = gait.init_gait_state(lock_mask, 0.0)
    times = jnp.arange(forces.shape[0], dtype=jnp.float32) * DT

    def body(s, inp):
        t, f = inp
        s, te = gait.update_clock(s, t, f, CFG)
        return s, te

    _, te = jax.lax.scan(body, state, (times, forces))
    return te, state.ref_leg


N_STEPS = 50  # 1.0 s
step_times = np.arange(N_STEPS) * DT


def _forces(contact_of_t, leg: int = 0, other: float = 0.0) -> np.ndarray:
    f = np.full((N_STEPS, 4), other, np.float32)
    f[:, leg] = [60.0 if contact_of_t(t) else 0.0 for t in step_times]
    return f


def _clock(contact_of_t, lock=None, leg: int = 0, other: float = 0.0):
    lock = np.zeros(12, bool) if lock is None else lock
    te, ref = _run_clock(jnp.asarray(lock), jnp.asarray(_forces(contact_of_t, leg, other)))
    return np.asarray(te), int(ref)


def _approx(a, b, tol=1e-5) -> bool:
    return abs(a - b) < tol


def test_clock_advances_during_stance():
    te, _ = _clock(lambda t: True)  # foot stays on the ground: no rising edge
    k = step_times < CFG.T_stride - 1e-6
    np.testing.assert_allclose(te[k], step_times[k], atol=1e-5)


def test_clock_restarts_at_late_touchdown():
    t_td = 0.34  # lift-off at T_st = 0.2, touch-down late in the swing
    te, _ = _clock(lambda t: t < 0.2 - 1e-6 or t > t_td - 1e-6)
    np.testing.assert_allclose(
        te[step_times < t_td - 1e-6], step_times[step_times < t_td - 1e-6], atol=1e-5
    )
    after = (step_times > t_td - 1e-6) & (step_times < t_td + CFG.T_stride - 1e-6)
    np.testing.assert_allclose(te[after], step_times[after] - t_td, atol=1e-5)


def test_early_rising_edge_is_ignored():
    # a bounce: contact lost at 0.04..0.08, regained at 0.10 (t_elapse < T_st)
    te, _ = _clock(lambda t: not (0.04 - 1e-6 < t < 0.1 - 1e-6) and t < 0.2 - 1e-6)
    k = step_times < CFG.T_stride - 1e-6
    np.testing.assert_allclose(te[k], step_times[k], atol=1e-5)


def test_clock_saturates_without_touchdown_then_restarts():
    t_td = 0.7
    te, _ = _clock(lambda t: t < 0.2 - 1e-6 or t > t_td - 1e-6)  # foot in the air 0.2..0.7
    sat = (step_times > CFG.T_stride - 1e-6) & (step_times < t_td - 1e-6)
    assert sat.sum() >= 10
    np.testing.assert_allclose(te[sat], CFG.T_stride, atol=1e-6)
    assert te.max() <= CFG.T_stride + 1e-6
    i = int(np.argmin(np.abs(step_times - t_td)))
    assert _approx(te[i], 0.0) and _approx(te[i + 1], DT)


def test_saturated_contact_restarts_cycle():
    te, _ = _clock(lambda t: True)
    i = int(np.argmin(np.abs(step_times - CFG.T_stride)))
    assert _approx(te[i], 0.0) and _approx(te[i + 2], 2 * DT)


def test_reference_leg_selection():
    assert int(gait.reference_leg(jnp.asarray(np.zeros(12, bool)))) == 0
    for name in ("FL_abd", "FL_hip", "FL_knee"):
        assert int(gait.reference_leg(jnp.asarray(_lock(name)))) == 1
    for name in ("FR_hip", "FR_knee", "HL_hip", "HL_knee", "HR_hip", "HR_knee"):
        assert int(gait.reference_leg(jnp.asarray(_lock(name)))) == 0
    batch = np.stack([_lock("FL_knee"), _lock("HR_hip")])
    np.testing.assert_array_equal(np.asarray(gait.reference_leg(jnp.asarray(batch))), [1, 0])


def test_fr_reference_follows_fr_foot():
    """With FL locked, FR's contact drives the clock; FL's force is ignored."""
    t_td = 0.34
    contact = lambda t: t < 0.2 - 1e-6 or t > t_td - 1e-6  # noqa: E731
    # FL force is constantly high (no edges) in both runs; FR carries the touch-down
    te_fr, ref = _clock(contact, lock=_lock("FL_knee"), leg=1, other=60.0)
    assert ref == 1
    i = int(np.argmin(np.abs(step_times - t_td)))
    assert _approx(te_fr[i], 0.0)
    # same forces with FL as reference: FL never lifts, so no touch-down at t_td
    te_fl, ref = _clock(contact, lock=None, leg=1, other=60.0)
    assert ref == 0 and _approx(te_fl[i], t_td)


def _phase_of_cycle(S: np.ndarray) -> np.ndarray:
    """Normalised phase -> fraction of the stride since the leg's touch-down (duty 0.5)."""
    return np.where(S >= 1.0, (S - 1.0) * 0.5, 0.5 + S * 0.5)


def test_diagonal_pairs_in_opposite_phase():
    te = jnp.linspace(0.0, CFG.T_stride, 41)
    for ref in (0, 1):
        S = np.asarray(jax.vmap(lambda t, r=ref: gait.reference_phases(t, r, CFG))(te))
        np.testing.assert_allclose(S[:, 0], S[:, 3], atol=1e-6)  # FL ~ HR
        np.testing.assert_allclose(S[:, 1], S[:, 2], atol=1e-6)  # FR ~ HL
        d = np.mod(_phase_of_cycle(S[:, 0]) - _phase_of_cycle(S[:, 1]), 1.0)
        assert np.all(np.minimum(np.abs(d - 0.5), 1.0 - np.abs(d - 0.5)) < 1e-5)
    # right after the reference touch-down: ref leg (dS = 0) at stance start, dS = 0.5 in swing
    S0 = np.asarray(gait.reference_phases(jnp.float32(0.0), 0, CFG))
    np.testing.assert_allclose(S0, [1.0, 0.0, 0.0, 1.0], atol=1e-6)
    S0 = np.asarray(gait.reference_phases(jnp.float32(0.0), 1, CFG))  # eq. 7
    np.testing.assert_allclose(S0, [0.0, 1.0, 1.0, 0.0], atol=1e-6)
    S1 = np.asarray(gait.reference_phases(jnp.float32(0.05), 0, CFG))
    np.testing.assert_allclose(S1, [1.25, 0.25, 0.25, 1.25], atol=1e-5)


def test_normalized_phase_wraps_negative_clocks():
    t = jnp.asarray([-0.35, -0.1, 0.0, 0.1, 0.3], jnp.float32)  # T_st = T_sw = 0.2
    S = np.asarray(gait.normalized_phase(t, CFG))
    np.testing.assert_allclose(S, [1.25, 0.5, 1.0, 1.5, 0.5], atol=1e-5)


def test_set_reference_leg_keeps_phases():
    st = gait.init_gait_state(jnp.asarray(np.zeros(12, bool)), 0.0)
    t = 0.13
    S_before = np.asarray(gait.reference_phases(gait.clock(st, t, CFG), st.ref_leg, CFG))
    st2 = gait.set_reference_leg(st, jnp.asarray(_lock("FL_hip")), t, CFG)
    assert int(st2.ref_leg) == 1
    S_after = np.asarray(gait.reference_phases(gait.clock(st2, t, CFG), st2.ref_leg, CFG))
    np.testing.assert_allclose(S_after, S_before, atol=1e-5)


# --- Foot curves --------------------------------------------------------------------------


def test_swing_and_stance_curves_join_and_apex():
    sx0, sz0 = (float(v) for v in gait.swing_curve(jnp.float32(0.0), CFG))
    sx1, sz1 = (float(v) for v in gait.swing_curve(jnp.float32(1.0), CFG))
    tx0, tz0 = (float(v) for v in gait.stance_curve(jnp.float32(0.0), CFG))
    tx1, tz1 = (float(v) for v in gait.stance_curve(jnp.float32(1.0), CFG))
    L = CFG.L_span
    assert _approx(sx0, -L, 1e-7) and _approx(tx1, -L, 1e-7)  # swing starts where stance ends
    assert _approx(sx1, L, 1e-7) and _approx(tx0, L, 1e-7)  # swing ends where stance starts
    assert _approx(sz0, tz1, 1e-7) and _approx(sz1, tz0, 1e-7)
    f = jnp.linspace(0.0, 1.0, 1001)
    x, z = (np.asarray(v) for v in gait.swing_curve(f, CFG))
    assert _approx(z[500], CFG.swing_height, 1e-6) and _approx(x[500], 0.0, 1e-7)
    assert z.max() <= CFG.swing_height + 1e-6 and z.min() >= -1e-7
    _, zs = gait.stance_curve(jnp.float32(0.5), CFG)
    assert _approx(float(zs), -CFG.stance_depth, 1e-7)  # stance presses down by sigma


def test_foot_path_over_a_stride_is_continuous_and_c1():
    """Dense sweep of the reference clock: no jumps in the feet, stance at -v_d, smooth joins."""
    n = 4000
    te = jnp.linspace(0.0, CFG.T_stride, n + 1)
    dt = CFG.T_stride / n
    off = np.asarray(
        jax.vmap(lambda t: gait.foot_offsets(gait.reference_phases(t, 0, CFG), CFG))(te)
    )  # (n + 1, 4, 3)
    # closed loop: the end of the stride is its start again
    np.testing.assert_allclose(off[-1], off[0], atol=1e-6)
    vel = np.diff(off, axis=0) / dt  # (n, 4, 3) m/s
    assert np.abs(vel).max() < 5.0  # a jump of even 1 cm would give 100 m/s here
    S = np.asarray(jax.vmap(lambda t: gait.reference_phases(t, 0, CFG))(te))
    stance = (S[:-1] > 1.0 + 1e-3) & (S[1:] < 2.0 - 1e-3) & (S[1:] > S[:-1])
    np.testing.assert_allclose(vel[..., 0][stance], -CFG.v_d, rtol=1e-3)
    acc = np.abs(np.diff(vel, axis=0))  # velocity change per sample: C1 joins
    assert acc.max() < 0.05, acc.max()
    np.testing.assert_array_equal(off[..., 1], 0.0)


def test_heading_feedback_scales_strides_and_turns_the_body_back():
    """Gain g: every leg's x offset times 1 + side * clip(g * yaw); off at yaw 0 and gain 0.
    The turn it asks for, from the stance feet's sweep speeds (no slip: a stance foot moving at
    u relative to the body drives that side at -u), opposes the yaw: w = (v_R - v_L) / (y_L -
    y_R) from v_x(y) = v - w y of a body turning at w."""
    steer = gait.GaitConfig(yaw_stride_gain=2.0)
    S = np.asarray(gait.reference_phases(jnp.float32(0.13), 0, CFG))
    base = np.asarray(gait.foot_targets(jnp.asarray(S), CFG))
    nominal = CFG.nominal_feet + np.asarray(CFG.foot_shift)
    off = base - nominal
    np.testing.assert_array_equal(np.asarray(gait.foot_targets(jnp.asarray(S), steer)), base)
    for yaw, turn in ((0.1, 0.2), (-0.05, -0.1), (0.4, 0.5), (-1.0, -0.5)):  # clipped at 0.5
        got = np.asarray(gait.foot_targets(jnp.asarray(S), steer, jnp.float32(yaw))) - nominal
        side = robot.LEG_SIGN_Y
        np.testing.assert_allclose(got[:, 0], off[:, 0] * (1 + side * turn), atol=1e-7)
        np.testing.assert_allclose(got[:, 1:], off[:, 1:], atol=1e-7)
    # stance sweep speeds just after the reference foot's touch-down (FL + HR in stance), with
    # the nose turned left
    yaw, te, dt = jnp.float32(0.1), jnp.float32(0.05), 1e-3
    S0, S1 = (gait.reference_phases(t, 0, steer) for t in (te, te + dt))
    feet0, feet1 = (np.asarray(gait.foot_targets(s_, steer, yaw)) for s_ in (S0, S1))
    u = (feet1[:, 0] - feet0[:, 0]) / dt  # (4,) m/s, foot x velocity relative to the body
    np.testing.assert_array_equal(np.asarray(S0) >= 1.0, [True, False, False, True])
    left, right = 0, 3  # FL (y > 0), HR (y < 0)
    v_left, v_right = -u[left], -u[right]
    y_left, y_right = nominal[left, 1], nominal[right, 1]
    w = (v_right - v_left) / (y_left - y_right)
    assert v_left > CFG.v_d > v_right > 0 and w < 0  # turns right (clockwise), against yaw > 0
    np.testing.assert_allclose(v_left + v_right, 2 * CFG.v_d, rtol=1e-3)  # same mean speed
    with pytest.raises(ValueError, match="yaw_stride"):
        gait.GaitConfig(yaw_stride_gain=-1.0)
    with pytest.raises(ValueError, match="yaw_stride"):
        gait.GaitConfig(yaw_stride_max=1.0)


# --- pi_G end to end ----------------------------------------------------------------------


def test_reference_targets_one_compilation_1024_envs():
    traces = {"n": 0}

    def pi_g(lock_mask, time, force):
        traces["n"] += 1
        state = gait.init_gait_state(lock_mask, 0.0)
        return gait.reference_targets(state, time, force, CFG)

    fn = jax.jit(jax.vmap(pi_g))
    n = 1024
    rng = np.random.default_rng(3)
    masks = np.zeros((n, 12), bool)
    which = rng.integers(-1, 12, size=n)
    masks[np.arange(n)[which >= 0], which[which >= 0]] = True
    times = np.zeros(n, np.float32)
    forces = np.full((n, 4), 30.0, np.float32)
    state, q = fn(jnp.asarray(masks), jnp.asarray(times), jnp.asarray(forces))
    state, q = fn(jnp.asarray(np.roll(masks, 1, 0)), jnp.asarray(times + 0.1), jnp.asarray(forces))
    assert traces["n"] == 1
    q = np.asarray(q)
    assert q.shape == (n, 12) and np.all(np.isfinite(q))
    assert np.all(q >= robot.JOINT_RANGE[:, 0] - 1e-6) and np.all(q <= robot.JOINT_RANGE[:, 1])
    ref = np.asarray(state.ref_leg)
    expect_ref = np.roll(masks, 1, 0)[:, 0:3].any(-1).astype(int)
    np.testing.assert_array_equal(ref, expect_ref)
    assert 0 < ref.sum() < n
    # at t_elapse = 0.1 the two references give different targets (half a stride apart),
    # and each equals IK of the feet at the eq. 6 / eq. 7 phases
    for r in (0, 1):
        S = np.asarray(gait.reference_phases(jnp.float32(0.1), r, CFG))
        expected = np.asarray(gait.legs_ik(gait.foot_targets(jnp.asarray(S), CFG), clip=True))
        np.testing.assert_allclose(
            q[ref == r], np.broadcast_to(expected, q[ref == r].shape), atol=1e-5
        )
    assert np.abs(q[ref == 0][0] - q[ref == 1][0]).max() > 0.1


# --- Action modes -------------------------------------------------------------------------


def test_action_modes():
    rng = np.random.default_rng(4)
    a = rng.uniform(-1.5, 1.5, 12).astype(np.float32)
    q_ref = np.asarray(gait.legs_ik(jnp.asarray(CFG.nominal_feet + [0.03, 0.0, 0.02])))
    lo, hi = robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]

    res = actions.ActionConfig("residual")
    q = np.asarray(actions.joint_targets(jnp.asarray(a), jnp.asarray(q_ref), res))
    expect = np.clip(q_ref + np.tile([0.2, 0.4, 0.4], 4) * np.clip(a, -1, 1), lo, hi)
    np.testing.assert_allclose(q, expect, atol=1e-6)
    zero = actions.reference_policy(jnp.zeros(37))
    assert zero.shape == (12,) and not np.any(np.asarray(zero))
    np.testing.assert_allclose(
        np.asarray(actions.joint_targets(zero, jnp.asarray(q_ref), res)), q_ref, atol=1e-7
    )
    assert actions.reference_policy(jnp.zeros((5, 37))).shape == (5, 12)

    ab = actions.ActionConfig("absolute")
    q = np.asarray(actions.joint_targets(jnp.asarray(a), jnp.asarray(q_ref), ab))
    expect = np.clip(robot.J_INIT + np.tile([0.2, 0.7, 0.7], 4) * np.clip(a, -1, 1), lo, hi)
    np.testing.assert_allclose(q, expect, atol=1e-6)
    q = np.asarray(actions.joint_targets(jnp.ones(12), jnp.asarray(q_ref), ab))
    np.testing.assert_allclose(q, robot.J_INIT + np.tile([0.2, 0.7, 0.7], 4), atol=1e-6)

    jt = actions.ActionConfig("joint")
    desired = np.tile([0.1, -1.0, 3.5], 4).astype(np.float32)  # knee beyond its range
    q = np.asarray(actions.joint_targets(jnp.asarray(desired), jnp.asarray(q_ref), jt))
    np.testing.assert_allclose(q, np.tile([0.1, -1.0, 2.792], 4), atol=1e-6)

    custom = actions.ActionConfig("residual", residual_bound=(0.0, 0.1, 0.3))
    q = np.asarray(actions.joint_targets(jnp.ones(12), jnp.asarray(q_ref), custom))
    np.testing.assert_allclose(q - q_ref, np.tile([0.0, 0.1, 0.3], 4), atol=1e-6)


def test_action_config_validation():
    with pytest.raises(ValueError, match="residual.*absolute.*joint"):
        actions.ActionConfig("torque")
    with pytest.raises(ValueError):
        actions.ActionConfig("residual", residual_bound=(0.1, 0.2))
    with pytest.raises(ValueError):
        gait.GaitConfig(td_accept_frac=1.5)
