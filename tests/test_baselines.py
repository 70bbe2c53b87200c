"""Tests of the GrBAL / ReBAL baselines: dynamics, MAML inner/outer steps, MPC, LSTM model."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.agents.mb import (
    GrBALConfig,
    MPCConfig,
    Normalizer,
    ReBALConfig,
    Transitions,
    adapt_online,
    compute_normalizer,
    dynamics_loss,
    fit_iteration,
    history_clear,
    history_init,
    history_push,
    init_dynamics,
    init_model_state,
    inner_adapt,
    meta_loss,
    plan,
    plan_batched,
    predict_next,
    rebal_read_history,
    rebal_reset_state,
    rebal_update_state,
    rollout,
    sample_segments,
    score_sequences,
    sequence_losses,
)
from faultquad.agents.mb import train as tmb
from faultquad.agents.mb.grbal import batch_meta_loss
from faultquad.envs import env as fq_env


# ------------------------------------------------------------------------------------ helpers
def scalar_gain_tasks(rng, num_traj: int, T: int, dim: int = 1, kmax: float = 1.0):
    """s' = s + k a with one k ~ U(-kmax, kmax) per trajectory (task)."""
    k1, k2, k3 = jax.random.split(rng, 3)
    k = jax.random.uniform(k1, (num_traj, 1, 1), minval=-kmax, maxval=kmax)
    s = jax.random.uniform(k2, (num_traj, T, dim), minval=-1, maxval=1)
    a = jax.random.uniform(k3, (num_traj, T, dim), minval=-1, maxval=1)
    return Transitions.make(s, a, s + k * a), k


def matrix_tasks(rng, num_traj: int, T: int):
    """2-D s' = s + B a with a per-task 2x2 matrix B (not identifiable from one transition)."""
    k1, k2, k3 = jax.random.split(rng, 3)
    B = jax.random.uniform(k1, (num_traj, 1, 2, 2), minval=-1, maxval=1)
    s = jax.random.uniform(k2, (num_traj, T, 2), minval=-1, maxval=1)
    a = jax.random.uniform(k3, (num_traj, T, 2), minval=-1, maxval=1)
    return Transitions.make(s, a, s + jnp.einsum("ntij,ntj->nti", B, a))


def random_norm(rng, S: int, A: int, dtype=jnp.float32) -> Normalizer:
    ks = jax.random.split(rng, 6)
    m = lambda k, n: jax.random.normal(k, (n,), dtype) * 0.3  # noqa: E731
    sd = lambda k, n: jax.random.uniform(k, (n,), dtype, 0.5, 2.0)  # noqa: E731
    return Normalizer(
        m(ks[0], S), sd(ks[1], S), m(ks[2], A), sd(ks[3], A), m(ks[4], S), sd(ks[5], S)
    )


def to64(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), tree)


# ---------------------------------------------------------------------------------- dynamics
def test_normalizer_matches_numpy_with_mask():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(3, 5, 4)).astype(np.float32)
    a = rng.normal(size=(3, 5, 2)).astype(np.float32)
    sn = s + rng.normal(size=s.shape).astype(np.float32)
    valid = (rng.uniform(size=(3, 5)) > 0.3).astype(np.float32)
    s[:, :, 3] = 7.0  # constant dim: std floored, normalises to 0
    sn[:, :, 3] = 7.0
    norm = compute_normalizer(Transitions.make(s, a, sn, valid))
    m = valid.astype(bool)
    np.testing.assert_allclose(norm.obs_mean, s[m].mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.obs_std[:3], s[m].std(0)[:3], rtol=1e-4)
    np.testing.assert_allclose(norm.act_std, a[m].std(0), rtol=1e-4)
    np.testing.assert_allclose(norm.delta_mean, (sn - s)[m].mean(0), rtol=1e-4, atol=1e-5)
    assert float(norm.obs_std[3]) > 0 and np.all(np.isfinite(norm.delta_std))


def test_rollout_matches_repeated_predict():
    S, A, N, H = 3, 2, 4, 5
    params = init_dynamics(jax.random.key(0), S, A, (8,))
    norm = random_norm(jax.random.key(1), S, A)
    s0 = jax.random.normal(jax.random.key(2), (N, S))
    acts = jax.random.uniform(jax.random.key(3), (N, H, A), minval=-1, maxval=1)
    states = jax.jit(rollout)(params, norm, s0, acts)
    assert states.shape == (N, H, S)
    s, step = s0, jax.jit(predict_next)
    for t in range(H):
        s = step(params, norm, s, acts[:, t])
        np.testing.assert_allclose(states[:, t], s, rtol=1e-5, atol=1e-5)


def test_sample_segments_are_contiguous_rows():
    num_traj, T, L = 5, 20, 7
    t_idx = jnp.broadcast_to(jnp.arange(T, dtype=jnp.float32)[None, :, None], (num_traj, T, 1))
    row = jnp.broadcast_to(jnp.arange(num_traj, dtype=jnp.float32)[:, None, None], t_idx.shape)
    data = Transitions.make(t_idx, row, t_idx + 1)
    seg = sample_segments(jax.random.key(0), data, 64, L)
    assert seg.obs.shape == (64, L, 1) and seg.valid.shape == (64, L)
    np.testing.assert_array_equal(np.diff(seg.obs[..., 0], axis=1), 1.0)  # contiguous
    assert np.all(np.ptp(np.asarray(seg.act[..., 0]), axis=1) == 0)  # one row (task) each
    assert seg.obs.min() >= 0 and seg.obs.max() <= T - 1
    with pytest.raises(ValueError):
        sample_segments(jax.random.key(0), data, 4, T + 1)


# ------------------------------------------------------------------------------------- GrBAL
def test_inner_step_equals_explicit_sgd_for_linear_model():
    """hidden=() is linear: y = x W + b; L = mean_{valid m, d} (y - t)^2 has a closed-form grad."""
    S, A, M, lr = 3, 2, 16, 0.01
    params = init_dynamics(jax.random.key(0), S, A, hidden=())
    norm = random_norm(jax.random.key(1), S, A)
    ks = jax.random.split(jax.random.key(2), 3)
    s = jax.random.normal(ks[0], (M, S))
    a = jax.random.uniform(ks[1], (M, A), minval=-1, maxval=1)
    sn = s + jax.random.normal(ks[2], (M, S))
    valid = np.ones(M, np.float32)
    valid[[2, 5, 11]] = 0.0
    past = Transitions.make(s, a, sn, valid)

    adapted = inner_adapt(params, norm, past, inner_lr=lr)

    W = np.asarray(params["params"]["out"]["kernel"], np.float64)
    b = np.asarray(params["params"]["out"]["bias"], np.float64)
    nm = {k: np.asarray(v, np.float64) for k, v in dataclasses.asdict(norm).items()}
    X = np.concatenate(
        [
            (np.asarray(s) - nm["obs_mean"]) / nm["obs_std"],
            (np.asarray(a) - nm["act_mean"]) / nm["act_std"],
        ],
        axis=1,
    )
    Y = (np.asarray(sn) - np.asarray(s) - nm["delta_mean"]) / nm["delta_std"]
    R = (X @ W + b - Y) * valid[:, None]
    scale = 2.0 / (valid.sum() * S)
    W_ref = W - lr * scale * X.T @ R
    b_ref = b - lr * scale * R.sum(0)
    np.testing.assert_allclose(adapted["params"]["out"]["kernel"], W_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(adapted["params"]["out"]["bias"], b_ref, rtol=1e-5, atol=1e-6)
    assert not np.allclose(W_ref, W)  # the step actually moved the params


def test_inner_step_equals_finite_difference_sgd_for_mlp():
    """Tiny ReLU MLP, float64: θ' = θ - lr * (central finite-difference gradient)."""
    S, A, M, lr, eps = 2, 1, 16, 0.01, 1e-6
    with jax.enable_x64(True):
        params = to64(init_dynamics(jax.random.key(0), S, A, hidden=(5,)))
        norm = to64(random_norm(jax.random.key(1), S, A))
        ks = jax.random.split(jax.random.key(3), 3)
        s = jax.random.normal(ks[0], (M, S), jnp.float64)
        a = jax.random.uniform(ks[1], (M, A), jnp.float64, -1, 1)
        past = to64(Transitions.make(s, a, s + jax.random.normal(ks[2], (M, S), jnp.float64)))
        adapted = inner_adapt(params, norm, past, inner_lr=lr)

        flat, unravel = jax.flatten_util.ravel_pytree(params)
        loss = jax.jit(jax.vmap(lambda f: dynamics_loss(unravel(f), norm, past)))
        E = eps * jnp.eye(flat.shape[0], dtype=jnp.float64)
        g_fd = np.asarray((loss(flat + E) - loss(flat - E)) / (2 * eps))
        ref = np.asarray(flat) - lr * g_fd
        got = np.asarray(jax.flatten_util.ravel_pytree(adapted)[0])
    np.testing.assert_allclose(got, ref, rtol=1e-7, atol=1e-8)
    assert np.abs(g_fd).max() > 1e-3


def test_meta_gradient_is_second_order():
    """jax.grad of the MAML loss matches finite differences *through* the inner step, and
    differs from the first-order approximation."""
    S, A, eps = 2, 1, 1e-5
    cfg = GrBALConfig(hidden=(6,), inner_lr=0.5, past_m=4, future_k=4)
    cfg_fo = dataclasses.replace(cfg, first_order=True)
    with jax.enable_x64(True):
        data, _ = scalar_gain_tasks(jax.random.key(0), 3, 8, dim=S)
        data = to64(Transitions.make(data.obs, data.act[..., :A], data.next_obs))
        params = to64(init_dynamics(jax.random.key(1), S, A, cfg.hidden))
        norm = to64(random_norm(jax.random.key(2), S, A))
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        f = jax.jit(lambda p: batch_meta_loss(unravel(p), norm, data, cfg)[0])
        g = jax.grad(f)(flat)
        g_fo = jax.jit(jax.grad(lambda p: batch_meta_loss(unravel(p), norm, data, cfg_fo)[0]))(flat)
        V = jnp.asarray(np.random.default_rng(0).normal(size=(3, flat.shape[0])))
        fv = jax.jit(jax.vmap(f))
        fd = (fv(flat + eps * V) - fv(flat - eps * V)) / (2 * eps)
        np.testing.assert_allclose(V @ g, fd, rtol=1e-5, atol=1e-8)
        assert float(jnp.linalg.norm(g - g_fo)) > 1e-3 * float(jnp.linalg.norm(g))
        # single-segment meta_loss agrees with the batched version
        one = jax.vmap(meta_loss, in_axes=(None, None, 0, None))(params, norm, data, cfg)
        np.testing.assert_allclose(one.mean(), f(flat), rtol=1e-10)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"inner_lr": 0.0},
        {"past_m": 0},
        {"future_k": -1},
        {"hidden": (0,)},
        {"outer_lr": -1e-3},
        {"meta_batch_size": 0},
        {"max_grad_norm": 0.0},
        {"inner_steps": 1.5},
    ],
)
def test_grbal_config_validation(kwargs):
    with pytest.raises(ValueError):
        GrBALConfig(**kwargs)


def test_grbal_defaults():
    cfg = GrBALConfig()
    assert cfg.hidden == (512, 512) and cfg.inner_lr == 0.01 and cfg.inner_steps == 1
    assert (cfg.past_m, cfg.future_k, cfg.outer_lr) == (16, 16, 1e-3) and not cfg.first_order


def test_history_fifo_and_empty_history_gives_prior():
    h = history_init(3, 1, 1)
    for i in range(1, 5):
        h = history_push(h, jnp.array([float(i)]), jnp.array([0.0]), jnp.array([i + 1.0]))
    np.testing.assert_array_equal(h.obs[:, 0], [2.0, 3.0, 4.0])  # oldest first, newest last
    np.testing.assert_array_equal(h.valid, [1, 1, 1])
    h = history_clear(h, jnp.array(1.0))
    np.testing.assert_array_equal(h.valid, [0, 0, 0])
    params = init_dynamics(jax.random.key(0), 1, 1, (4,))
    cfg = GrBALConfig(hidden=(4,), past_m=3)
    adapted = adapt_online(params, Normalizer.identity(1, 1), h, cfg)
    jax.tree.map(np.testing.assert_array_equal, adapted, params)


@pytest.fixture(scope="module")
def grbal_trained():
    """Meta-train a small GrBAL prior (default inner lr 0.01, one step) on s' = s + k a."""
    cfg = GrBALConfig(hidden=(32, 32), meta_batch_size=32, steps_per_iteration=300)
    data, _ = scalar_gain_tasks(jax.random.key(0), 128, 48)
    state = init_model_state(jax.random.key(1), data, cfg)
    state, metrics = fit_iteration(state, data, cfg)
    return cfg, state, metrics


@pytest.mark.slow
def test_grbal_adaptation_beats_prior_on_heldout_tasks(grbal_trained):
    cfg, state, metrics = grbal_trained
    assert metrics["meta_loss"] < metrics["pre_adapt_loss"]
    test, _ = scalar_gain_tasks(jax.random.key(7), 64, cfg.past_m + cfg.future_k)
    past = jax.tree.map(lambda x: x[:, : cfg.past_m], test)
    fut = jax.tree.map(lambda x: x[:, cfg.past_m :], test)
    prior = jax.vmap(dynamics_loss, (None, None, 0))(state.params, state.norm, fut).mean()
    post = jax.vmap(
        lambda p, f: dynamics_loss(adapt_online(state.params, state.norm, p, cfg), state.norm, f)
    )(past, fut).mean()
    assert float(post) < 0.85 * float(prior), (float(post), float(prior))
    # adapting on another task's transitions must not help as much (adaptation is task-specific)
    wrong = jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), past)
    post_wrong = jax.vmap(
        lambda p, f: dynamics_loss(adapt_online(state.params, state.norm, p, cfg), state.norm, f)
    )(wrong, fut).mean()
    assert float(post) < float(post_wrong)


@pytest.mark.slow
def test_grbal_controller_follows_adapted_sign(grbal_trained):
    """Goal s = +0.5 from s = 0: the right action sign depends on the task gain k = ±0.9."""
    cfg, state, _ = grbal_trained
    goal = 0.5
    reward = lambda s, a, s1: -((s1[..., 0] - goal) ** 2)  # noqa: E731
    mpc = MPCConfig(num_candidates=200, horizon=3)
    ctrl = tmb.make_mb_controller(
        "grbal", cfg, ReBALConfig(), mpc, fq_env.EnvConfig(), 1, 1, reward_fn=reward
    )
    params = tmb.MBParams(state.params, state.norm)
    rng = np.random.default_rng(0)
    ks = np.array([0.9, -0.9, 0.9, -0.9])
    mem = ctrl.init(4)
    for _ in range(cfg.past_m):
        s = rng.uniform(-1, 1, (4, 1)).astype(np.float32)
        a = rng.uniform(-1, 1, (4, 1)).astype(np.float32)
        mem = ctrl.update(params, mem, s, a, s + ks[:, None] * a, jnp.zeros(4))
    act, _ = jax.jit(ctrl.act)(params, mem, jnp.zeros((4, 1)), jax.random.key(0))
    assert act.shape == (4, 1)
    assert np.all(np.sign(np.asarray(act[:, 0])) == np.sign(ks)), act


# --------------------------------------------------------------------------------------- MPC
def point_predict(s, a):
    return s + a


def goal_reward(goal):
    return lambda s, a, s1: -jnp.sum((s1 - goal) ** 2, axis=-1)


def test_score_sequences_argmax_is_exact_best_of_fixed_set():
    rng = np.random.default_rng(0)
    C, H, A = 50, 4, 2
    acts = rng.uniform(-1, 1, (C, H, A)).astype(np.float32)
    s0 = np.array([0.3, -0.2], np.float32)
    goal = np.array([1.0, 0.5], np.float32)
    gamma = 0.9
    rets = score_sequences(
        point_predict, goal_reward(goal), jnp.asarray(s0), jnp.asarray(acts), discount=gamma
    )
    ref = np.zeros(C)
    for c in range(C):
        s = s0.astype(np.float64)
        for t in range(H):
            s = s + acts[c, t]
            ref[c] += gamma**t * -np.sum((s - goal) ** 2)
    np.testing.assert_allclose(rets, ref, rtol=1e-5)
    assert int(jnp.argmax(rets)) == int(np.argmax(ref))


def test_score_sequences_nonfinite_is_minus_inf():
    def bad_predict(s, a):
        return jnp.where(a > 0.5, jnp.nan, s + a)

    acts = jnp.array([[[0.9]], [[0.1]]])
    rets = score_sequences(bad_predict, goal_reward(0.0), jnp.zeros(1), acts)
    assert rets[0] == -jnp.inf and jnp.isfinite(rets[1])


@pytest.mark.parametrize("s0, goal, lo, hi", [(0.0, 0.7, 0.45, 0.95), (2.0, 0.0, -1.0, -0.8)])
def test_random_shooting_first_action_point_mass(s0, goal, lo, hi):
    cfg = MPCConfig(num_candidates=1000, horizon=3)
    a, info = jax.jit(lambda k: plan(k, jnp.array([s0]), point_predict, goal_reward(goal), cfg, 1))(
        jax.random.key(0)
    )
    assert a.shape == (1,) and lo <= float(a[0]) <= hi, float(a[0])
    assert -1.0 <= float(a[0]) <= 1.0 and info["plan"].shape == (3, 1)


def test_plan_is_deterministic_and_batched_matches_single():
    cfg = MPCConfig(num_candidates=64, horizon=4, cem_iterations=2, num_elites=8)
    s0 = jnp.array([[0.0, 0.0], [1.0, -1.0], [0.5, 0.2]])
    r = goal_reward(jnp.array([0.3, 0.3]))
    batched = jax.jit(lambda k: plan_batched(k, s0, point_predict, r, cfg, 2)[0])
    single = jax.jit(lambda k, s: plan(k, s, point_predict, r, cfg, 2)[0])
    a1, a2 = batched(jax.random.key(3)), batched(jax.random.key(3))
    np.testing.assert_array_equal(a1, a2)
    keys = jax.random.split(jax.random.key(3), 3)
    for i in range(3):
        np.testing.assert_allclose(a1[i], single(keys[i], s0[i]), rtol=1e-6)
    a3 = batched(jax.random.key(4))
    assert not np.allclose(a1, a3)


def test_cem_improves_on_random_shooting_at_equal_budget():
    """6-D point, horizon 5 (30-D search): CEM 4 x 250 beats random shooting 1000."""
    A, goal = 6, jnp.full((6,), 0.8)
    r = goal_reward(goal)
    rs = MPCConfig(num_candidates=1000, horizon=5)
    cem = MPCConfig(num_candidates=250, horizon=5, cem_iterations=3, num_elites=25)
    run = lambda c: jax.jit(  # noqa: E731
        jax.vmap(lambda k: plan(k, jnp.zeros(A), point_predict, r, c, A)[1]["best_return"])
    )
    keys = jax.random.split(jax.random.key(0), 8)
    ret_rs, ret_cem = run(rs)(keys), run(cem)(keys)
    assert float(ret_cem.mean()) > float(ret_rs.mean()) + 0.5, (ret_cem, ret_rs)
    assert float((ret_cem > ret_rs).mean()) >= 0.75


@pytest.mark.parametrize(
    "kwargs",
    [
        {"num_candidates": 0},
        {"horizon": 0},
        {"cem_iterations": -1},
        {"cem_alpha": 1.0},
        {"num_elites": 10, "num_candidates": 5, "cem_iterations": 1},
        {"action_low": 1.0},
    ],
)
def test_mpc_config_validation(kwargs):
    with pytest.raises(ValueError):
        MPCConfig(**kwargs)


# ------------------------------------------------------------------------------------- ReBAL
def test_rebal_config_validation():
    with pytest.raises(ValueError):
        ReBALConfig(context_len=32, seq_len=32)
    with pytest.raises(ValueError):
        ReBALConfig(online_mode="bogus")
    with pytest.raises(ValueError):
        ReBALConfig(lstm_size=0)
    assert ReBALConfig().lstm_size == 256


def test_rebal_window_read_equals_streaming_and_masks():
    cfg = ReBALConfig(lstm_size=8, head_hidden=(8,), seq_len=8, context_len=4)
    data = matrix_tasks(jax.random.key(0), 1, 4)
    state = init_model_state(jax.random.key(1), data, cfg)
    p, n = state.params, state.norm
    hist = jax.tree.map(lambda x: x[0], data)
    update = jax.jit(rebal_update_state)
    read = jax.jit(rebal_read_history)
    carry = rebal_reset_state(p)
    for t in range(4):
        carry = update(p, n, carry, jax.tree.map(lambda x, t=t: x[t], hist))
    c2 = read(p, n, hist)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), carry, c2)
    masked = hist.replace(valid=jnp.array([0.0, 1.0, 1.0, 1.0]))
    c3 = read(p, n, masked)
    c4 = read(p, n, jax.tree.map(lambda x: x[1:], hist))
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), c3, c4)
    assert not np.allclose(c2[1], c3[1])


@pytest.mark.slow
def test_rebal_error_falls_as_it_reads_more_transitions():
    """2-D s' = s + B a (B per task): error after reading 16 transitions < after reading 1."""
    cfg = ReBALConfig(
        lstm_size=32,
        head_hidden=(32,),
        seq_len=20,
        context_len=16,
        batch_size=32,
        lr=3e-3,
        steps_per_iteration=400,
    )
    data = matrix_tasks(jax.random.key(0), 256, 40)
    state = init_model_state(jax.random.key(1), data, cfg)
    state, metrics = fit_iteration(state, data, cfg)
    test = matrix_tasks(jax.random.key(9), 128, 20)
    errs, _ = jax.vmap(sequence_losses, (None, None, 0))(state.params, state.norm, test)
    e = np.asarray(errs.mean(0))
    assert e[16] < 0.7 * e[1], e
    assert e[1] < e[0] and metrics["loss_last"] < metrics["loss_pos0"]


@pytest.mark.slow
def test_controllers_smoke_on_obs_layout():
    """train_mb's controllers on the 37-d / 12-d layout with the env's MPC reward: shapes,
    bounds, jit, reset on done, GrBAL and ReBAL window / stream (propagated hidden) modes."""
    S, A, N = fq_env.OBS_SIZE, fq_env.ACTION_SIZE, 3
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, 10, S)).astype(np.float32)
    data = Transitions.make(
        obs,
        rng.uniform(-1, 1, (2, 10, A)).astype(np.float32),
        obs + 0.1 * rng.normal(size=obs.shape).astype(np.float32),
    )
    env_cfg = fq_env.EnvConfig()
    mpc = MPCConfig(num_candidates=16, horizon=3, cem_iterations=1, num_elites=4)
    g_cfg = GrBALConfig(
        hidden=(16,), past_m=4, future_k=4, meta_batch_size=4, steps_per_iteration=2
    )
    r_base = ReBALConfig(
        lstm_size=8, head_hidden=(8,), seq_len=5, context_len=4, batch_size=4, steps_per_iteration=2
    )
    g_state, m = fit_iteration(init_model_state(jax.random.key(0), data, g_cfg), data, g_cfg)
    assert np.isfinite(float(m["meta_loss"]))
    ctrls = [
        (
            tmb.make_mb_controller("grbal", g_cfg, r_base, mpc, env_cfg),
            tmb.MBParams(g_state.params, g_state.norm),
        )
    ]
    for mode, prop in [("window", False), ("stream", True)]:
        r_cfg = dataclasses.replace(r_base, online_mode=mode, propagate_hidden=prop)
        r_state, m = fit_iteration(init_model_state(jax.random.key(0), data, r_cfg), data, r_cfg)
        assert np.isfinite(float(m["loss"]))
        ctrls.append(
            (
                tmb.make_mb_controller("rebal", g_cfg, r_cfg, mpc, env_cfg),
                tmb.MBParams(r_state.params, r_state.norm),
            )
        )
    assert [c.stream for c, _ in ctrls] == [False, False, True]
    x = jnp.asarray(obs[0, :N])
    for ctrl, params in ctrls:
        mem = ctrl.init(N)
        act = jax.jit(ctrl.act)
        a, _ = act(params, mem, x, jax.random.key(1))
        assert a.shape == (N, A) and np.all(np.abs(np.asarray(a)) <= 1.0)
        mem = jax.jit(ctrl.update)(params, mem, x, a, x + 0.1, jnp.array([0.0, 1.0, 0.0]))
        leaves = jax.tree.leaves(mem)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in leaves)
        np.testing.assert_array_equal(
            np.asarray(act(params, mem, x, jax.random.key(1))[0]).shape, (N, A)
        )
    # done=1 clears the GrBAL history of env 1 only
    ctrl, params = ctrls[0]
    g_mem = ctrl.update(params, ctrl.init(N), x, jnp.zeros((N, A)), x, jnp.array([0, 1, 0]))
    np.testing.assert_array_equal(g_mem.valid[:, -1], [1, 0, 1])
