"""MJX env: physics vs plain MuJoCo, mechanical locks, one compilation, NaN resets, API.

One env and one compiled batched step and reset serve the whole module (compiles are the slow
part on a 2-core CPU): every batched call runs ``N_ENVS`` envs, padded with healthy ones.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from faultquad.envs import actions, faults, robot
from faultquad.envs import env as E

# Joint-angle actions: the test drives the PD targets directly.
CFG = E.EnvConfig(action=actions.ActionConfig(mode="joint"))
N_ENVS = 3  # the one batch size of vstep / vreset (each compiles once)


@pytest.fixture(scope="module")
def env() -> E.FaultQuadEnv:
    return E.FaultQuadEnv(CFG)


@pytest.fixture(scope="module")
def vstep(env):
    return jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="module")
def vreset(env):
    return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="module")
def train_vec(env):
    """8 auto-resetting envs over the training locks, with their reset and step jitted once."""
    vec = E.VecEnv(env, faults.parse_fault_set("train"), num_envs=8)
    return vec, jax.jit(vec.reset), jax.jit(vec.step)


def _faults(specs: list[str]) -> faults.Fault:
    """Stack single faults (repeats allowed, unlike a FaultSet)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[faults.parse_fault(s)[1] for s in specs])


def _reset(vreset, specs: list[str], seed: int = 0) -> E.State:
    """``N_ENVS`` envs: ``specs`` first, then healthy ones."""
    assert len(specs) <= N_ENVS, specs
    padded = list(specs) + ["none"] * (N_ENVS - len(specs))
    keys = jax.random.split(jax.random.PRNGKey(seed), N_ENVS)
    return vreset(keys, _faults(padded), jnp.arange(N_ENVS, dtype=jnp.int32))


def _batch(q_target: np.ndarray) -> jax.Array:
    """One joint-target vector for every env of the batch."""
    return jnp.asarray(np.tile(q_target, (N_ENVS, 1)), jnp.float32)


def test_model_matches_published_figures():
    m = robot.load_model()
    assert m.nq == 19 and m.nv == 18 and m.nu == 12 and m.neq == 12 and m.npair == 4
    assert m.body_subtreemass[m.body("torso").id] == pytest.approx(robot.TOTAL_MASS, abs=1e-6)
    assert abs(robot.TOTAL_MASS - 11.94) < 0.01
    for j, name in enumerate(robot.JOINT_NAMES):
        np.testing.assert_allclose(m.jnt_range[m.joint(name).id], robot.JOINT_RANGE[j])
    # Only the feet collide: every geom is off for contype/conaffinity; feet go by explicit pairs.
    assert not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)
    # The packaged MJCF forward kinematics equals the numpy reference (independent formula).
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1])
        d.qpos[:] = 0
        d.qpos[3] = 1
        d.qpos[7:] = q
        mujoco.mj_kinematics(m, d)
        for leg, name in enumerate(robot.LEG_NAMES):
            foot = d.site_xpos[m.site(f"{name}_foot_site").id] - d.xpos[m.body("torso").id]
            np.testing.assert_allclose(
                foot, robot.leg_foot_position(leg, q[3 * leg : 3 * leg + 3]), atol=1e-9
            )


def _c_rollout(env, qpos0, targets, lock_mask, lock_angle, xfrc_applied=None):
    """The same PD law, locks and physics in plain MuJoCo (C), float64."""
    m = robot.load_model()
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    if xfrc_applied is not None:
        d.xfrc_applied[:] = xfrc_applied
    d.eq_active[:] = lock_mask
    m.eq_data[:, 0] = lock_angle
    kp, kd = np.tile(CFG.pd_kp, 4), np.tile(CFG.pd_kd, 4)
    out = []
    for q_target in targets:
        for _ in range(env.n_substeps):
            q, qd = d.qpos[7:], d.qvel[6:]
            tau = np.clip(kp * (q_target - q) - kd * qd, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
            over = (np.abs(qd) > robot.SPEED_LIMIT) & (tau * qd > 0)
            tau[lock_mask | over] = 0.0
            d.ctrl[:] = tau
            mujoco.mj_step(m, d)
        out.append((d.qpos.copy(), d.qvel.copy()))
    return out


@pytest.mark.slow
def test_mjx_matches_plain_mujoco(env, vreset, vstep):
    """A short rollout under the same controls agrees with MuJoCo C (float32 vs float64)."""
    specs = ["none", "FR_knee"]
    state = _reset(vreset, specs, seed=1)
    rng = np.random.default_rng(1)
    targets = robot.J_INIT + rng.uniform(-0.2, 0.2, (10, 12))
    mjx_traj = []
    for q_target in targets:
        state = vstep(state, _batch(q_target))
        mjx_traj.append((np.asarray(state.data.qpos), np.asarray(state.data.qvel)))
    fault = _faults(specs)
    for i in range(len(specs)):
        c_traj = _c_rollout(
            env,
            np.asarray(_reset(vreset, specs, seed=1).data.qpos[i], np.float64),
            np.clip(targets, robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]),
            np.asarray(fault.lock_mask[i]),
            np.asarray(fault.lock_angle[i], np.float64),
        )
        for t, ((qpos_j, qvel_j), (qpos_c, qvel_c)) in enumerate(
            zip(mjx_traj, c_traj, strict=True)
        ):
            # 0.2 s of contact-rich motion: positions within 2 mm / 2 mrad, velocities 0.05.
            np.testing.assert_allclose(
                qpos_j[i], qpos_c, atol=2e-3, err_msg=f"qpos env {i} step {t}"
            )
            np.testing.assert_allclose(
                qvel_j[i], qvel_c, atol=5e-2, err_msg=f"qvel env {i} step {t}"
            )


@pytest.mark.slow
def test_locks_hold_under_random_commands(vreset, vstep):
    """Each of the 12 motors locked in turn holds within 0.01 rad for 2 s of random commands."""
    specs = list(faults.ALL12_LOCKS)
    locked_idx = np.array([robot.JOINT_NAMES.index(s) for s in specs])
    lock_angle = np.asarray(_faults(specs).lock_angle)[np.arange(len(specs)), locked_idx]
    rng = np.random.default_rng(2)
    worst = np.zeros(len(specs))
    spread = np.zeros((len(specs), 12))
    for first in range(0, len(specs), N_ENVS):  # N_ENVS motors at a time
        rows = slice(first, first + N_ENVS)
        state = _reset(vreset, specs[rows], seed=2 + first)
        for _ in range(100):  # 2 s
            cmd = robot.J_INIT + rng.uniform(-1, 1, (N_ENVS, 12)) * np.tile([0.5, 1.2, 1.0], 4)
            state = vstep(state, jnp.asarray(cmd, jnp.float32))
            assert not np.any(np.asarray(state.info["nan_reset"]))
            q = np.asarray(state.data.qpos[:, 7:])
            dev = np.abs(q[np.arange(N_ENVS), locked_idx[rows]] - lock_angle[rows])
            worst[rows] = np.maximum(worst[rows], dev)
            spread[rows] = np.maximum(spread[rows], np.abs(q - robot.J_INIT))
    assert worst.max() < 0.01, dict(zip(specs, worst.round(4), strict=True))
    # The commands really moved the other joints (the test is not vacuous).
    others = np.ones((len(specs), 12), bool)
    others[np.arange(len(specs)), locked_idx] = False
    assert np.median(spread[others]) > 0.3


@pytest.mark.slow
def test_unlocked_joints_track_pd_targets(vreset, vstep):
    """Held targets are reached up to the static sag under the robot's weight (~load / kp)."""
    state = _reset(vreset, ["none", "HL_hip"], seed=3)
    rng = np.random.default_rng(3)
    target = robot.J_INIT + rng.uniform(-0.25, 0.25, 12)
    cmd = _batch(target)
    for _ in range(50):
        state = vstep(state, cmd)
    q = np.asarray(state.data.qpos[:, 7:])
    err = np.abs(q - np.clip(target, robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]))
    assert err[0].max() < 0.12, err[0].round(3)
    hl_hip = robot.JOINT_NAMES.index("HL_hip")
    assert np.delete(err[1], hl_hip).max() < 0.15
    assert abs(q[1, hl_hip] - faults.DEFAULT_LOCK_ANGLE_BY_KIND["hip"]) < 0.01


@pytest.mark.slow
def test_stands_still_for_10s(vreset, vstep):
    state = _reset(vreset, ["none"], seed=4)
    stand = _batch(robot.J_INIT)
    positions = []
    for _ in range(500):  # 10 s
        state = vstep(state, stand)
        positions.append(np.asarray(state.info["base_pos"][0]))
    positions = np.array(positions)
    assert not np.any(np.asarray(state.done)) or float(state.info["truncated"][0]) == 1.0
    drift = np.abs(positions[-1] - positions[50])  # after the first second of settling
    assert drift.max() < 0.01, drift
    assert positions[-1, 2] > 0.24
    np.testing.assert_array_equal(np.asarray(state.info["foot_contact"][0]), np.ones(4))
    # The feet carry the robot's weight.
    assert float(state.info["foot_force_z"][0].sum()) == pytest.approx(
        robot.TOTAL_MASS * 9.81, rel=0.05
    )


@pytest.mark.slow
def test_one_compilation_serves_all_faults(env):
    traces = []

    def step(s, a):
        traces.append(1)
        return env.step(s, a)

    vstep = jax.jit(jax.vmap(step))
    vreset = jax.jit(jax.vmap(env.reset))
    for specs in (["none", "FL_hip", "HR_knee@1.2"], ["FR_abd", "HL_knee:0.5", "FL_hip+HR_knee"]):
        state = _reset(vreset, specs)
        state = vstep(state, _batch(robot.J_INIT))
        jax.block_until_ready(state.obs)
    assert len(traces) == 1
    assert vstep._cache_size() == 1


@pytest.mark.slow
def test_lock_onset_mid_episode(vreset, vstep):
    """A lock with onset 0.4 s lets the joint move before and holds it after the onset."""
    state = _reset(vreset, ["FR_knee@1.5:0.4"], seed=5)
    j = robot.JOINT_NAMES.index("FR_knee")
    cmd = robot.J_INIT.copy()
    cmd[j] = 2.2
    qs = []
    for _ in range(60):
        state = vstep(state, _batch(cmd))
        qs.append(float(state.data.qpos[0, 7 + j]))
    qs = np.array(qs)
    assert qs[15] > 2.0  # before onset (0.32 s) the knee followed its command
    assert np.abs(qs[30:] - 1.5).max() < 0.01  # from 0.2 s after the onset on, held at 1.5 rad


@pytest.mark.slow
def test_nan_resets_only_that_env(vreset, vstep):
    state = _reset(vreset, ["none", "none", "FL_knee"], seed=6)
    cmd = _batch(robot.J_INIT)
    clean = vstep(state, cmd)
    qvel = state.data.qvel.at[1, 8].set(jnp.nan)
    poisoned = vstep(state.replace(data=state.data.replace(qvel=qvel)), cmd)
    flags = np.asarray(poisoned.info["nan_reset"])
    np.testing.assert_array_equal(flags, [0.0, 1.0, 0.0])
    for leaf in jax.tree.leaves(poisoned):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(poisoned.done[1]) == 1.0 and float(poisoned.reward[1]) == 0.0
    # The reset env is back in the standing pose at t = 0; the others are untouched.
    assert float(poisoned.info["time"][1]) == 0.0
    assert float(poisoned.data.qpos[1, 2]) == pytest.approx(
        float(robot.standing_height()), abs=0.01
    )
    for i in (0, 2):
        np.testing.assert_array_equal(np.asarray(poisoned.obs[i]), np.asarray(clean.obs[i]))


@pytest.mark.slow
def test_termination_truncation_and_observation(env, vreset, vstep):
    state = _reset(vreset, ["none", "none"], seed=7)
    assert (
        state.obs.shape == (N_ENVS, E.OBS_SIZE)
        and env.observation_size == 37
        and env.action_size == 12
    )
    # Drop env 1 near the floor: a fall terminates (not truncates).
    qpos = state.data.qpos.at[1, 2].set(0.1)
    state = state.replace(data=state.data.replace(qpos=qpos))
    state = vstep(state, _batch(robot.J_INIT))
    np.testing.assert_array_equal(np.asarray(state.info["terminated"])[:2], [0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(state.info["truncated"])[:2], [0.0, 0.0])
    # Observation layout: joint angles and contacts where docs/architecture.md says.
    obs = np.asarray(state.obs[0])
    np.testing.assert_allclose(
        obs[E.OBS_SLICES["joint_pos"]], np.asarray(state.data.qpos[0, 7:]), atol=1e-6
    )
    np.testing.assert_array_equal(
        obs[E.OBS_SLICES["foot_contact"]], np.asarray(state.info["foot_contact"][0])
    )
    assert set(state.metrics) == {f"reward/{k}" for k in E.REWARD_TERMS}
    total = sum(np.asarray(v[0]) for v in state.metrics.values())
    assert total == pytest.approx(float(state.reward[0]), abs=1e-5)
    # Truncation at the episode length: env 0, one step before it, truncates (not terminates).
    assert E.FaultQuadEnv(dataclasses.replace(CFG, episode_length_s=0.04)).episode_steps == 2
    s = _reset(vreset, ["none"], seed=8)
    last = s.info["step"].at[0].set(env.episode_steps - 1)
    s = vstep(s.replace(info={**s.info, "step": last}), _batch(robot.J_INIT))
    np.testing.assert_array_equal(np.asarray(s.info["truncated"]), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(s.info["terminated"]), [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(s.done), [1.0, 0.0, 0.0])


@pytest.mark.slow
def test_lock_angle_spread_draws_angles_within_range_and_the_lock_holds_there(vreset, vstep):
    """FaultSet.sample with a spread: the task id and mask stay, each locked angle moves by at
    most the spread (clipped to the joint range), unlocked ones not at all, the draws cover the
    interval, and the env holds the joint at the drawn angle."""
    fault_set = faults.parse_fault_set("FL_hip,HR_knee")
    n, spread = 256, 0.5
    ids, fault = fault_set.sample(jax.random.PRNGKey(3), (n,), lock_angle_spread=spread)
    base = np.asarray(fault_set.faults.lock_angle)[np.asarray(ids)]
    mask = np.asarray(fault.lock_mask)
    np.testing.assert_array_equal(mask, np.asarray(fault_set.faults.lock_mask)[np.asarray(ids)])
    moved = np.asarray(fault.lock_angle) - base
    assert np.all(moved[~mask] == 0.0)
    assert np.all(np.abs(moved[mask]) <= spread + 1e-6)
    assert moved[mask].min() < -0.4 and moved[mask].max() > 0.4  # covers the interval
    lo, hi = robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]
    assert np.all((np.asarray(fault.lock_angle) >= lo) & (np.asarray(fault.lock_angle) <= hi))
    # Clipping at the joint range: a knee locked near its upper limit stays inside it.
    _, near_limit = faults.parse_fault("HR_knee@2.7")
    clipped = faults.spread_lock_angles(jax.random.PRNGKey(0), near_limit, 1.0)
    assert float(clipped.lock_angle[11]) <= robot.JOINT_RANGE[11, 1]
    # The first 12 draws run in the env (N_ENVS at a time): each locked joint starts and stays
    # at its own angle.
    some = jax.tree.map(lambda x: x[:12], fault)
    q = []
    for first in range(0, 12, N_ENVS):
        part = jax.tree.map(lambda x: x[first : first + N_ENVS], some)  # noqa: B023
        keys = jax.random.split(jax.random.PRNGKey(4 + first), N_ENVS)
        state = vreset(keys, part, ids[first : first + N_ENVS])
        for _ in range(25):  # 0.5 s of standing commands
            state = vstep(state, _batch(robot.J_INIT))
        q.append(np.asarray(state.data.qpos[:, 7:]))
    q = np.concatenate(q)
    locked = np.asarray(some.lock_mask)
    np.testing.assert_allclose(q[locked], np.asarray(some.lock_angle)[locked], atol=0.01)
    assert np.ptp(np.asarray(some.lock_angle)[locked]) > 0.3  # the angles really differ


@pytest.mark.slow
def test_vec_env_auto_reset_draws_faults_and_keeps_transition(train_vec):
    vec, reset, step = train_vec
    fault_set = vec.fault_set
    state = reset(jax.random.PRNGKey(0))
    ids = np.asarray(state.info["task_id"])
    assert ids.min() >= 0 and ids.max() < fault_set.size
    np.testing.assert_array_equal(
        np.asarray(state.info["fault"].lock_mask), np.asarray(fault_set.faults.lock_mask)[ids]
    )
    # Push half the envs into a fall: they terminate and come back reset with a fresh fault.
    qpos = state.data.qpos.at[:4, 2].set(0.1)
    state = state.replace(data=state.data.replace(qpos=qpos))
    cmd = jnp.asarray(np.tile(robot.J_INIT, (8, 1)), jnp.float32)
    new = step(state, cmd)
    done = np.asarray(new.done)
    np.testing.assert_array_equal(done, [1, 1, 1, 1, 0, 0, 0, 0])
    assert np.all(np.asarray(new.info["time"])[:4] == 0.0)
    assert np.all(np.asarray(new.info["time"])[4:] > 0.0)
    # next_obs keeps the fallen state's observation; obs is the fresh episode's.
    assert np.any(np.asarray(new.info["next_obs"])[:4] != np.asarray(new.obs)[:4], axis=1).all()
    np.testing.assert_array_equal(np.asarray(new.info["next_obs"])[4:], np.asarray(new.obs)[4:])


def test_feet_world_positions_equal_mujoco_kinematics():
    """The closed-form world foot positions (used for the foot-velocity reward) equal the
    ``<leg>_foot_site`` positions of plain MuJoCo's kinematics, base rotated and displaced."""
    m = robot.load_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    lo, hi = robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]
    sites = [m.site(f"{leg}_foot_site").id for leg in robot.LEG_NAMES]
    for _ in range(5):
        quat = rng.normal(size=4)
        d.qpos[:] = np.concatenate(
            [rng.normal(size=3), quat / np.linalg.norm(quat), rng.uniform(lo, hi)]
        )
        mujoco.mj_kinematics(m, d)
        got = np.asarray(E.feet_world_positions(jnp.asarray(d.qpos, jnp.float32)))
        np.testing.assert_allclose(got, d.site_xpos[sites], atol=2e-6)


@pytest.mark.slow
def test_vec_env_auto_reset_equals_a_full_reset_and_never_leaks_nan(env, train_vec):
    """An auto-reset env carries the state fields, obs and info of ``env.reset`` (which runs
    kinematics) to float rounding (the two are different XLA programs: 1 ulp of the joint noise
    may differ); its next step equals stepping that full reset; an exploded env leaves no
    NaN anywhere in the batch state."""
    _, reset, step = train_vec
    state = reset(jax.random.PRNGKey(4))
    qpos = state.data.qpos.at[0, 2].set(0.1)  # env 0 falls
    qvel = state.data.qvel.at[1, 8].set(jnp.nan)  # env 1 explodes
    state = state.replace(data=state.data.replace(qpos=qpos, qvel=qvel))
    cmd = jnp.asarray(np.tile(robot.J_INIT, (8, 1)), jnp.float32)
    new = step(state, cmd)
    np.testing.assert_array_equal(np.asarray(new.info["nan_reset"]), [0.0, 1.0] + [0.0] * 6)
    np.testing.assert_array_equal(np.asarray(new.done), [1.0, 1.0] + [0.0] * 6)
    for leaf in jax.tree.leaves(new):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    # The fresh episode of env 0 is env.reset's with the same key and fault (kinematics on).
    # (VecEnv: rng -> (rng, reset_rng); reset_rng -> (fault_rng, key of env.reset).)
    one = jax.tree.map(lambda x: x[0], new)
    full = jax.jit(env.reset)(
        jax.random.split(jax.random.split(state.info["rng"][0])[1])[1],
        one.info["fault"],
        one.info["task_id"],
    )
    for f in E.DATA_STATE_FIELDS:
        for a, b in zip(
            jax.tree.leaves(getattr(one.data, f)),
            jax.tree.leaves(getattr(full.data, f)),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, err_msg=f)
    np.testing.assert_allclose(np.asarray(one.obs), np.asarray(full.obs), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(one.info["foot_pos"]), np.asarray(full.info["foot_pos"]))
    # Stepping the auto-reset env equals stepping the fully consistent reset.
    a = jnp.asarray(robot.J_INIT, jnp.float32)
    s_auto, _ = jax.jit(env.step_unchecked)(one, a)
    full = full.replace(info={**full.info, "rng": one.info["rng"]})
    s_full, _ = jax.jit(env.step_unchecked)(full, a)
    np.testing.assert_allclose(np.asarray(s_auto.obs), np.asarray(s_full.obs), atol=1e-5)
    np.testing.assert_allclose(float(s_auto.reward), float(s_full.reward), atol=1e-5)


@pytest.mark.slow
def test_random_actions_stay_finite(env):
    """Thousands of env steps of random policy actions: no explosion, no NaN reset."""
    cfg = dataclasses.replace(CFG, action=actions.ActionConfig(mode="absolute"))
    vec = E.VecEnv(E.FaultQuadEnv(cfg), faults.parse_fault_set("all12,none"), num_envs=16)

    @jax.jit
    def run(rng):
        def body(s, key):
            s = vec.step(s, jax.random.uniform(key, (16, 12), minval=-1, maxval=1))
            return s, (s.info["nan_reset"], s.done, jnp.abs(s.data.qvel).max())

        s0 = vec.reset(rng)
        return jax.lax.scan(body, s0, jax.random.split(rng, 200))[1]

    nan_reset, done, max_qvel = run(jax.random.PRNGKey(8))
    assert float(nan_reset.sum()) == 0.0  # 3200 env steps
    assert np.all(np.isfinite(np.asarray(max_qvel)))
    assert float(done.sum()) > 0  # random actions do make it fall and auto-reset


def test_bad_fault_specs_are_refused_with_clear_errors():
    with pytest.raises(faults.FaultSpecError, match="unknown motor 'HR_kne'.*allowed"):
        faults.parse_fault("HR_kne")
    with pytest.raises(faults.FaultSpecError, match="outside the joint's range"):
        faults.parse_fault("HR_knee@3.5")
    with pytest.raises(faults.FaultSpecError, match="malformed"):
        faults.parse_fault("HR_knee@@1")
    with pytest.raises(faults.FaultSpecError, match="twice"):
        faults.parse_fault("HR_knee+HR_knee@1.0")
    with pytest.raises(faults.FaultSpecError, match="named set"):
        faults.parse_fault_set("train+HR_knee")
    with pytest.raises(faults.FaultSpecError, match="listed twice"):
        faults.parse_fault_set("train,FL_hip")
    with pytest.raises(faults.FaultSpecError, match="empty"):
        faults.parse_fault_set("FL_hip,")


def test_fault_specs_parse():
    name, f = faults.parse_fault("HR_knee@1.2:2.5+FL_hip")
    assert name == "HR_knee@1.2:2.5+FL_hip"
    j, k = robot.JOINT_NAMES.index("HR_knee"), robot.JOINT_NAMES.index("FL_hip")
    assert np.asarray(f.lock_mask).sum() == 2 and bool(f.lock_mask[j]) and bool(f.lock_mask[k])
    assert float(f.lock_angle[j]) == pytest.approx(1.2) and float(f.onset_s[j]) == pytest.approx(
        2.5
    )
    assert float(f.lock_angle[k]) == pytest.approx(-0.9) and float(f.onset_s[k]) == 0.0
    assert not bool(f.active(2.0)[j]) and bool(f.active(2.5)[j])
    sets = {name: faults.parse_fault_set(name) for name in faults.NAMED_SETS}
    assert [sets[n].size for n in ("none", "train", "test", "all8", "all12")] == [1, 4, 4, 8, 12]
    assert sets["test"].names == ("HL_hip", "HL_knee", "HR_hip", "HR_knee")
    assert not np.any(np.asarray(sets["none"].faults.lock_mask))
    abd = faults.parse_fault("FL_abd")[1]
    assert float(abd.lock_angle[0]) == 0.0


def test_overspeed_term_closed_form_and_off_by_default():
    """Our overspeed term is -(max(v_x - v_d, 0) / v_d)^2 in the world frame, weight 0 by
    default; reward_from_obs turns the observed base-frame velocity by yaw before it."""
    v_d = 0.5
    vx = jnp.asarray([0.0, 0.5, 0.75, 1.0, -1.0])
    vel = jnp.stack([vx, jnp.zeros_like(vx), jnp.zeros_like(vx)], axis=1)
    got = np.asarray(jax.vmap(lambda v: E.reward_overspeed(v, v_d))(vel))
    np.testing.assert_allclose(got, [0.0, 0.0, -0.25, -1.0, 0.0], atol=1e-7)
    assert E.EnvConfig().reward.overspeed == 0.0
    obs = np.zeros(E.OBS_SIZE, np.float32)
    yaw = 0.4
    obs[E.OBS_SLICES["rpy"]] = [0.0, 0.0, yaw]
    obs[E.OBS_SLICES["base_lin_vel"]] = [1.0, 0.0, 0.0]  # 1 m/s along the body's x
    off = E.EnvConfig()
    on = dataclasses.replace(off, reward=dataclasses.replace(off.reward, overspeed=3.0))
    diff = E.reward_from_obs(obs, jnp.asarray(obs), on) - E.reward_from_obs(
        obs, jnp.asarray(obs), off
    )
    expected = -3.0 * ((np.cos(yaw) - v_d) / v_d) ** 2
    assert float(diff) == pytest.approx(expected, abs=1e-5)


def test_heading_term_closed_form_and_weight():
    """Our heading term is -(wrapped yaw)^2 (rad^2), weight 1 by default (tuned; 0 gives
    the paper's six terms); reward_from_obs (the MPC baselines' reward) includes it with the
    env's weight."""
    yaw = jnp.asarray([0.0, 0.3, -0.3, 2 * np.pi + 0.1, np.pi - 0.05])
    expected = -np.array([0.0, 0.09, 0.09, 0.01, (np.pi - 0.05) ** 2])
    np.testing.assert_allclose(np.asarray(jax.vmap(E.reward_heading)(yaw)), expected, atol=1e-5)
    assert E.EnvConfig().reward.heading == 1.0
    obs = np.zeros(E.OBS_SIZE, np.float32)
    obs[E.OBS_SLICES["rpy"]] = [0.0, 0.0, 0.3]
    on = E.EnvConfig()
    off = dataclasses.replace(on, reward=dataclasses.replace(on.reward, heading=0.0))
    diff = E.reward_from_obs(obs, jnp.asarray(obs), on) - E.reward_from_obs(
        obs, jnp.asarray(obs), off
    )
    assert float(diff) == pytest.approx(-1.0 * 0.09, abs=1e-6)


def test_heading_abs_term_closed_form_and_weight():
    """Our heading_abs term is -|wrapped yaw| (rad), weight 0.5 by default (tuned); its slope
    keeps its size near yaw 0, where the quadratic term's fades; reward_from_obs (the MPC
    baselines' reward) includes it with the env's weight."""
    yaw = jnp.asarray([0.0, 0.3, -0.3, 2 * np.pi + 0.1, -np.pi + 0.05])
    expected = -np.array([0.0, 0.3, 0.3, 0.1, np.pi - 0.05])
    got = np.asarray(jax.vmap(E.reward_heading_abs)(yaw))
    np.testing.assert_allclose(got, expected, atol=1e-5)
    slope = jax.grad(E.reward_heading_abs)
    assert float(slope(0.01)) == pytest.approx(-1.0) and float(slope(-0.01)) == pytest.approx(1.0)
    assert E.EnvConfig().reward.heading_abs == 0.5
    assert "heading_abs" in E.OBS_REWARD_TERMS
    obs = np.zeros(E.OBS_SIZE, np.float32)
    obs[E.OBS_SLICES["rpy"]] = [0.0, 0.0, -0.2]
    on = E.EnvConfig()
    off = dataclasses.replace(on, reward=dataclasses.replace(on.reward, heading_abs=0.0))
    diff = E.reward_from_obs(obs, jnp.asarray(obs), on) - E.reward_from_obs(
        obs, jnp.asarray(obs), off
    )
    assert float(diff) == pytest.approx(-0.5 * 0.2, abs=1e-6)


def test_pose_term_closed_form_and_in_the_obs_reward():
    """Our pose term is -sum_j (q_j - J_init_j)^2 (rad^2), weight 0.3 by default; it reads the
    observed joint angles, so reward_from_obs (the MPC baselines' reward) has it too."""
    assert E.EnvConfig().reward.pose == 0.3
    assert "pose" in E.OBS_REWARD_TERMS
    q = jnp.asarray(robot.J_INIT, jnp.float32).at[1].add(0.6).at[11].add(-0.3)
    assert float(E.reward_pose(q)) == pytest.approx(-(0.36 + 0.09), abs=1e-6)
    assert float(E.reward_pose(jnp.asarray(robot.J_INIT, jnp.float32))) == 0.0
    obs = np.zeros(E.OBS_SIZE, np.float32)
    obs[E.OBS_SLICES["joint_pos"]] = np.asarray(q)
    off = dataclasses.replace(E.EnvConfig(), reward=dataclasses.replace(E.RewardConfig(), pose=0))
    on = dataclasses.replace(off, reward=dataclasses.replace(off.reward, pose=2.0))
    diff = E.reward_from_obs(obs, jnp.asarray(obs), on) - E.reward_from_obs(
        obs, jnp.asarray(obs), off
    )
    assert float(diff) == pytest.approx(-2.0 * 0.45, abs=1e-5)


def test_quat_mul_matches_mujoco():
    """quat_mul is MuJoCo's mju_mulQuat (the Hamilton product, w first)."""
    rng = np.random.default_rng(5)
    for _ in range(5):
        a, b = rng.normal(size=4), rng.normal(size=4)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        want = np.zeros(4)
        mujoco.mju_mulQuat(want, a, b)
        got = E.quat_mul(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)


def test_init_yaw_noise_turns_the_start_about_z_and_sweeps_start_straight(env, vreset):
    """With init_yaw_noise the reset turns the standing robot about the world z axis by a
    uniform yaw in [-a, a]: plain MuJoCo's kinematics of that qpos give the observed yaw, no
    roll or pitch and the recorded feet; the joints are those of the reset without it (same
    key). An evaluated source's env starts facing +x again; bad values are refused."""
    noisy = E.FaultQuadEnv(dataclasses.replace(CFG, init_yaw_noise=0.4))
    keys = jax.random.split(jax.random.PRNGKey(11), N_ENVS)
    fault = _faults(["none", "HL_hip", "FR_knee"])
    task = jnp.arange(N_ENVS, dtype=jnp.int32)
    turned = jax.jit(jax.vmap(noisy.reset))(keys, fault, task)
    straight = vreset(keys, fault, task)
    np.testing.assert_array_equal(
        np.asarray(turned.data.qpos[:, 7:]), np.asarray(straight.data.qpos[:, 7:])
    )
    yaw = np.asarray(turned.info["yaw"])
    assert np.all(np.abs(yaw) <= 0.4) and len(set(np.round(yaw, 4))) == N_ENVS
    assert np.all(np.abs(yaw) > 1e-3)
    m = robot.load_model()
    d = mujoco.MjData(m)
    sites = [m.site(f"{leg}_foot_site").id for leg in robot.LEG_NAMES]
    for i in range(N_ENVS):
        d.qpos[:] = np.asarray(turned.data.qpos[i])
        mujoco.mj_kinematics(m, d)
        rot = d.xmat[1].reshape(3, 3)  # the torso, body 1
        assert np.arctan2(rot[1, 0], rot[0, 0]) == pytest.approx(yaw[i], abs=1e-5)
        np.testing.assert_allclose(rot[2], [0.0, 0.0, 1.0], atol=1e-5)  # upright
        np.testing.assert_allclose(
            np.asarray(turned.obs[i, E.OBS_SLICES["rpy"]]), [0.0, 0.0, yaw[i]], atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(turned.info["foot_pos"][i]), d.site_xpos[sites], atol=2e-6
        )
    from faultquad.eval.sources import reference_source

    cfg = reference_source(noisy.config).env_config
    assert cfg.init_yaw_noise == 0.0
    assert cfg.reward == noisy.config.reward and cfg.gait == noisy.config.gait
    for bad in (-0.1, 4.0):
        with pytest.raises(ValueError, match=r"EnvConfig.init_yaw_noise must be in \[0, pi\]"):
            dataclasses.replace(CFG, init_yaw_noise=bad)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("field", "column", "bound", "unit"),
    [("yaw_torque_max", 5, 3.0, "torque >= 0 N·m"), ("lateral_force_max", 1, 15.0, "force >= 0 N")],
)
def test_training_pushes_are_world_frame_wrenches_on_the_torso_as_mujoco_applies_them(
    env, field, column, bound, unit
):
    """With yaw_torque_max (lateral_force_max) each reset puts a torque about the world z axis
    (a force along the world y axis at the CoM) drawn in [-max, max] on the torso
    (xfrc_applied, held for the episode): in plain MuJoCo it is the generalised force that
    mj_applyFT computes for that wrench at the torso's CoM, and MJX's rollout under it matches
    MuJoCo C's. Evaluation configs drop it; bad values are refused."""
    pushed = E.FaultQuadEnv(dataclasses.replace(CFG, **{field: bound}))
    keys = jax.random.split(jax.random.PRNGKey(5), N_ENVS)
    fault = _faults(["none", "HL_hip", "none"])
    state = jax.jit(jax.vmap(pushed.reset))(keys, fault, jnp.arange(N_ENVS, dtype=jnp.int32))
    xfrc = np.asarray(state.data.xfrc_applied)
    torso = pushed.mj_model.body("torso").id
    push = xfrc[:, torso, column]
    assert np.all(np.abs(push) <= bound) and np.all(np.abs(push) > 1e-3)
    assert len(set(np.round(push, 4))) == N_ENVS
    others = xfrc.copy()
    others[:, torso, column] = 0.0
    assert not np.any(others)
    # the joints and pose are those of the reset without it (same key)
    plain = jax.jit(jax.vmap(env.reset))(keys, fault, jnp.arange(N_ENVS, dtype=jnp.int32))
    np.testing.assert_array_equal(np.asarray(state.data.qpos), np.asarray(plain.data.qpos))

    m = robot.load_model()
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.data.qpos[0], np.float64)
    mujoco.mj_forward(m, d)
    free = d.qfrc_smooth.copy()
    want = np.zeros(m.nv)
    wrench = np.asarray(xfrc[0, torso], np.float64)
    mujoco.mj_applyFT(m, d, wrench[:3], wrench[3:], d.xipos[torso].copy(), torso, want)
    d.xfrc_applied[:] = xfrc[0]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_smooth - free, want, atol=1e-9)
    assert abs(want[column]) > 1e-3  # the free joint's world-frame dof of the push

    targets = np.tile(robot.J_INIT, (10, 1))
    step = jax.jit(jax.vmap(pushed.step))
    traj = []
    for q_target in targets:
        state = step(state, _batch(q_target))
        traj.append(np.asarray(state.data.qvel))
    c_traj = _c_rollout(
        pushed,
        np.asarray(plain.data.qpos[0], np.float64),
        targets,
        np.zeros(robot.NUM_JOINTS, bool),
        np.asarray(fault.lock_angle[0], np.float64),
        xfrc_applied=xfrc[0],
    )
    for t, (qvel_j, (_, qvel_c)) in enumerate(zip(traj, c_traj, strict=True)):
        np.testing.assert_allclose(qvel_j[0], qvel_c, atol=5e-2, err_msg=f"qvel step {t}")
    np.testing.assert_array_equal(np.asarray(state.data.xfrc_applied), xfrc)  # held

    from faultquad.eval.sources import reference_source

    cfg = reference_source(pushed.config).env_config
    assert getattr(cfg, field) == 0.0 and cfg.init_yaw_noise == 0.0
    assert cfg.reward == pushed.config.reward
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=f"EnvConfig.{field} must be a finite {unit}"):
            dataclasses.replace(CFG, **{field: bad})


def test_push_scale_scales_the_drawn_pushes_and_nothing_else():
    """A trainer's ramp: ``reset(..., push_scale=s)`` puts s times the torque and the lateral
    force that the same key draws at full scale, the rest of the episode unchanged (the torque
    drawn is the one a config without the force draws); ``VecEnv`` passes one scale to the envs
    it resets (``step``) or starts (``reset``)."""
    pushed = E.FaultQuadEnv(dataclasses.replace(CFG, yaw_torque_max=3.0, lateral_force_max=15.0))
    fault = _faults(["none", "HL_hip", "none"])
    keys = jax.random.split(jax.random.PRNGKey(7), N_ENVS)
    ids = jnp.arange(N_ENVS, dtype=jnp.int32)
    reset = jax.jit(jax.vmap(pushed.reset, in_axes=(0, 0, 0, None, None)), static_argnums=3)
    torso = pushed.mj_model.body("torso").id
    full = reset(keys, fault, ids, True, 1.0)
    wrench = np.asarray(full.data.xfrc_applied[:, torso])
    assert np.all(np.abs(wrench[:, [1, 5]]) > 1e-3)
    assert np.all(np.abs(wrench[:, 1]) <= 15.0) and not np.any(wrench[:, [0, 2, 3, 4]])
    torque_only = E.FaultQuadEnv(dataclasses.replace(CFG, yaw_torque_max=3.0))
    alone = jax.jit(jax.vmap(torque_only.reset))(keys, fault, ids)
    np.testing.assert_array_equal(np.asarray(alone.data.xfrc_applied[:, torso, 5]), wrench[:, 5])
    for scale in (0.0, 0.25):
        part = reset(keys, fault, ids, True, jnp.float32(scale))
        np.testing.assert_allclose(
            np.asarray(part.data.xfrc_applied[:, torso]), scale * wrench, rtol=1e-6
        )
        np.testing.assert_array_equal(np.asarray(part.data.qpos), np.asarray(full.data.qpos))
        np.testing.assert_array_equal(np.asarray(part.obs), np.asarray(full.obs))

    vec = E.VecEnv(pushed, faults.parse_fault_set("train"), N_ENVS)
    state = jax.jit(vec.reset)(jax.random.PRNGKey(1), jnp.float32(0.0))
    assert not np.any(np.asarray(state.data.xfrc_applied))
    ended = state.replace(info={**state.info, "step": jnp.full((N_ENVS,), 10_000, jnp.int32)})
    step = jax.jit(vec.step)
    action = jnp.zeros((N_ENVS, pushed.action_size))
    half = np.asarray(step(ended, action, jnp.float32(0.5)).data.xfrc_applied[:, torso, 5])
    whole = np.asarray(step(ended, action, jnp.float32(1.0)).data.xfrc_applied[:, torso, 5])
    assert np.all(np.abs(whole) > 1e-3)  # every env's episode ended and was reset
    np.testing.assert_allclose(half, 0.5 * whole, rtol=1e-6)
