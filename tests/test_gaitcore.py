"""The generator's maths with numpy (faultquad.envs.gaitcore) against its JAX form
(faultquad.envs.gait).

One jitted JAX rollout (vmapped over a few episodes) is the reference; the numpy generator
replays the same foot forces, locks and float32 times step by step.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.envs import gait, gaitcore, robot
from faultquad.training.config import config_to_dict

# with the heading feedback on, so the parity covers it (yaws drawn, some beyond its clip)
CFG = gait.GaitConfig(yaw_stride_gain=2.0)
DT = 0.02  # s
STEPS = 1500  # 30 s per episode


def _lock(names: str) -> np.ndarray:
    return np.isin(np.asarray(robot.JOINT_NAMES), names.split("+"))


def _contact_forces(rng: np.random.Generator, steps: int) -> np.ndarray:
    """(steps, 4) vertical forces (N): per foot, alternating contact / air phases of random
    length (1 step to 1 s: long swings saturate the clock, long stances restart it), contact
    forces of random size, some of them near the 5 N threshold."""
    out = np.zeros((steps, 4), np.float32)
    for foot in range(4):
        t, on = 0, bool(rng.integers(2))
        while t < steps:
            n = int(rng.integers(1, 51))
            if on:
                out[t : t + n, foot] = rng.uniform(2.0, 80.0, size=min(n, steps - t))
            t, on = t + n, not on
    return out


# (lock names, onset step): healthy, FL locks striking mid-episode (reference FL -> FR), an FL
# lock from the start, a hind lock, two motors.
LOCKS = [("", 0), ("FL_knee", 400), ("FL_hip", 0), ("HR_knee", 200), ("FL_abd+HR_knee", 900)]


@jax.jit
def _jax_rollout(mask0, masks, forces, yaws):
    def body(carry, inp):
        state, t = carry
        mask, force, yaw = inp
        state = gait.set_reference_leg(state, mask, t, CFG)  # as FaultQuadEnv.step
        state, q = gait.reference_targets(state, t, force, CFG, yaw)
        return (state, t + DT), (q, state.t_touchdown, state.ref_leg, t)

    def one(m0, ms, fs, ys):
        init = (gait.init_gait_state(m0, 0.0), jnp.float32(0.0))
        return jax.lax.scan(body, init, (ms, fs, ys))[1]

    return jax.vmap(one)(mask0, masks, forces, yaws)


def test_numpy_generator_matches_jax_on_long_random_rollouts():
    rng = np.random.default_rng(0)
    forces = np.stack([_contact_forces(rng, STEPS) for _ in LOCKS])
    masks = np.zeros((len(LOCKS), STEPS, robot.NUM_JOINTS), bool)
    for i, (names, onset) in enumerate(LOCKS):
        if names:
            masks[i, onset:] = _lock(names)
    yaws = rng.uniform(-0.4, 0.4, (len(LOCKS), STEPS)).astype(np.float32)
    rollout = _jax_rollout(masks[:, 0], masks, forces, yaws)
    q_j, td_j, ref_j, time_j = (np.asarray(a) for a in rollout)
    gen = gaitcore.ReferenceGenerator(CFG)
    worst = 0.0
    for i in range(len(LOCKS)):
        gen.reset(masks[i, 0])
        t = np.float32(0.0)
        for k in range(STEPS):
            assert t == time_j[i, k]
            q = gen.step(t, forces[i, k], masks[i, k], yaws[i, k])
            # the clock's events land on the same steps: equal state, to the bit
            assert gen.state[0] == td_j[i, k] and gen.ref_leg == ref_j[i, k], (i, k)
            worst = max(worst, float(np.abs(q - q_j[i, k]).max()))
            t = np.float32(t + np.float32(DT))
    assert worst <= 1e-5, worst
    # What the rollouts went through (else the parity would prove little):
    t_elapse = time_j - td_j
    assert np.sum(t_elapse >= CFG.T_stride - 1e-5) > 50  # the clock saturated at T_stride
    assert np.sum(np.diff(td_j, axis=1) > 0) > 200  # many accepted touch-downs
    np.testing.assert_array_equal(ref_j[:, -1], [0, 1, 1, 0, 1])
    assert ref_j[1, 399] == 0 and ref_j[1, 400] == 1  # the FL -> FR switch at the onset
    assert np.abs(q_j[:, 1:] - q_j[:, :-1]).max() > 0.1  # the targets move


def test_numpy_kinematics_match_the_reference_and_round_trip():
    rng = np.random.default_rng(1)
    q = rng.uniform(robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1], size=(64, 12))
    for qi in q[:8]:
        p = gaitcore.legs_fk(qi)
        ref = [robot.leg_foot_position(leg, qi[3 * leg : 3 * leg + 3]) for leg in range(4)]
        np.testing.assert_allclose(p, ref, atol=1e-12)
    # FK(IK(p)) = p in float64, around the standing pose
    q = robot.J_INIT + rng.uniform(-0.3, 0.3, size=(64, 12))
    for qi in q:
        p = gaitcore.legs_fk(qi)
        np.testing.assert_allclose(gaitcore.legs_fk(gaitcore.legs_ik(p)), p, atol=1e-9)
        np.testing.assert_allclose(gaitcore.legs_ik(p), qi, atol=1e-8)


def test_config_from_dict_round_trips_and_refuses_unknown_fields():
    cfg = gait.GaitConfig(swing_height=0.08, foot_shift=(-0.04, 0.0, 0.0))
    stored = config_to_dict(cfg)  # what a manifest's "generator" holds
    assert gaitcore.config_from_dict(stored) == cfg
    assert gaitcore.config_from_dict({}) == gait.GaitConfig()
    with pytest.raises(ValueError, match="t_swing"):
        gaitcore.config_from_dict({"t_swing": 0.2})
    assert gait.GaitConfig is gaitcore.GaitConfig  # one class, re-exported


def test_gaitcore_imports_no_jax_nor_mujoco():
    code = (
        "import sys; import faultquad.envs.gaitcore as g; "
        "g.ReferenceGenerator().step(0.0, [30.0] * 4, [False] * 12); "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('jax', 'jaxlib', 'flax', 'mujoco')); assert not bad, bad; print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr
