"""Tests of the GrBAL / ReBAL training loop (faultquad.baselines.train_mb) at tiny sizes.

The env step is the slow compile on CPU: the end-to-end runs share compiled programs through
the trainer cache (keyed by the configuration fields that change programs), so the grbal run,
its resume and the evaluation hook compile the loop once.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad import env as fq_env
from faultquad.baselines import Transitions, sample_segments
from faultquad.baselines import train_mb as tmb

TINY = [
    "--num-envs", "4", "--steps-per-iteration", "5", "--dataset-iterations", "2",
    "--checkpoint-every", "1", "--no-tensorboard", "--quiet",
    "--mpc.num-candidates", "16", "--mpc.horizon", "3",
    "--grbal.hidden", "16,16", "--grbal.past-m", "2", "--grbal.future-k", "2",
    "--grbal.meta-batch-size", "4", "--grbal.steps-per-iteration", "2",
    "--rebal.lstm-size", "16", "--rebal.head-hidden", "16", "--rebal.seq-len", "4",
    "--rebal.context-len", "2", "--rebal.batch-size", "4", "--rebal.steps-per-iteration", "2",
]  # fmt: skip


def _run(root, method: str, name: str, iterations: int, *extra: str):
    argv = ["--method", method, "--run-root", str(root), "--name", name]
    argv += ["--iterations", str(iterations), *TINY, *extra]
    assert tmb.main(argv) == 0
    return root / name


def _records(run_dir):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def _restore(run_dir, step: int):
    config = runs_config(run_dir)
    trainer = tmb.MBTrainer.build(config)
    from faultquad import runs

    store = runs.CheckpointStore(run_dir / "checkpoints", create=False)
    state, _ = store.restore(step, trainer.abstract_state())
    return state


def runs_config(run_dir) -> tmb.MBTrainConfig:
    from faultquad import runs

    return runs.RunDir(run_dir.parent, run_dir.name, resume=True).load_config(tmb.MBTrainConfig)


# ------------------------------------------------------------------------------- fast tests
def test_env_reward_wrapper_equals_reward_from_obs():
    cfg = fq_env.EnvConfig()
    fn = tmb.env_reward_fn(cfg)
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    s = jax.random.normal(k1, (2, 6, fq_env.OBS_SIZE))
    s1 = jax.random.normal(k2, (2, 6, fq_env.OBS_SIZE))
    a = jax.random.uniform(k3, (2, 6, fq_env.ACTION_SIZE), minval=-1, maxval=1)
    r = np.asarray(jax.jit(fn)(s, a, s1))
    assert r.shape == (2, 6)
    one = jax.jit(lambda x, y: fq_env.reward_from_obs(x, y, cfg))
    ref = np.array([[float(one(s[i, j], s1[i, j])) for j in range(6)] for i in range(2)])
    np.testing.assert_allclose(r, ref, rtol=1e-6, atol=1e-6)
    # unbatched, and the MPC's broadcast of one current state against many candidates
    np.testing.assert_allclose(fn(s[0, 0], a[0, 0], s1[0, 0]), ref[0, 0], rtol=1e-6)
    np.testing.assert_allclose(fn(s[0, 0], a[0], s1[0]), ref[0], rtol=1e-6, atol=1e-6)


def test_episode_numbers_count_resets_before_each_step():
    done = jnp.array([[0, 1], [1, 0], [0, 0], [1, 1], [0, 0]], jnp.float32)  # (T=5, N=2)
    ep = np.asarray(tmb.episode_numbers(done))
    np.testing.assert_array_equal(ep[:, 0], [0, 0, 1, 1, 2])
    np.testing.assert_array_equal(ep[:, 1], [0, 1, 1, 1, 2])


def test_segments_never_mix_episodes_and_skip_empty_rows():
    num_traj, T, L = 6, 12, 5
    t = jnp.broadcast_to(jnp.arange(T, dtype=jnp.float32)[None, :, None], (num_traj, T, 1))
    episode = jnp.broadcast_to((jnp.arange(T) >= 7)[None].astype(jnp.int32), (num_traj, T))
    valid = jnp.ones((num_traj, T)).at[3:].set(0.0)  # rows 3.. unfilled (ring not full yet)
    row = jnp.broadcast_to(jnp.arange(num_traj, dtype=jnp.float32)[:, None, None], t.shape)
    data = Transitions.make(t, row, t + 1, valid, episode)
    seg = sample_segments(jax.random.key(1), data, 256, L)
    assert np.all(np.asarray(seg.act[..., 0]) < 3)  # only filled rows drawn
    v, ep, tt = np.asarray(seg.valid), np.asarray(seg.episode), np.asarray(seg.obs[..., 0])
    assert np.all(v[:, 0] == 1)
    np.testing.assert_array_equal(v, (ep == ep[:, :1]).astype(np.float32))
    assert np.any(v == 0) and np.any(v.sum(1) == L)  # some segments cut at the reset at t=7
    assert np.all(tt[v == 0] >= 7)


def test_bad_config_values_name_the_field(capsys):
    with pytest.raises(ValueError, match="num_envs"):
        tmb.MBTrainConfig(num_envs=0)
    with pytest.raises(ValueError, match="steps_per_iteration"):
        tmb.MBTrainConfig(steps_per_iteration=10)  # < grbal.past_m + future_k = 32
    with pytest.raises(ValueError, match="steps_per_iteration"):
        tmb.MBTrainConfig(method="rebal", steps_per_iteration=20)  # < rebal.seq_len = 32
    cases = [
        (["--num-envs", "0"], "num_envs"),
        (["--method", "pets"], "method"),
        (["--grbal.past-m", "0"], "past_m"),
        (["--rebal.online-mode", "bogus"], "online_mode"),
        (["--mpc.horizon", "-1"], "horizon"),
        (["--random-iterations", "-1"], "random_iterations"),
        (["--train-locks", "XX_knee"], "XX_knee"),
        (["--steps-per-iteration", "8"], "steps_per_iteration"),
    ]
    for argv, field in cases:
        with pytest.raises(SystemExit) as e:
            tmb.main(argv)
        assert e.value.code == 2
        assert field in capsys.readouterr().err, argv


def test_default_action_mode_is_absolute():
    cfg = tmb.MBTrainConfig()
    assert cfg.env.action.mode == "absolute"
    assert tmb.manifest_for(cfg)["action"]["mode"] == "absolute"


def test_resume_refuses_config_flags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        tmb.main(["--resume", str(tmp_path), "--num-envs", "8"])
    assert "only --iterations" in capsys.readouterr().err


def test_dispatch_helpers(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"method": "rebal"}))
    other = tmp_path / "o"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"method": "ref_metarl"}))
    assert tmb.handles(["--method", "grbal", "--num-envs", "4"])
    assert tmb.handles(["--method=rebal"])
    assert tmb.handles(["--resume", str(run)]) and tmb.is_mb_run(run)
    assert not tmb.handles(["--resume", str(other)]) and not tmb.is_mb_run(other)
    assert not tmb.handles(["--method", "ref_sac"]) and not tmb.handles([])
    assert not tmb.is_mb_run(tmp_path / "missing")


def test_episode_hooks_match_batched_controller():
    from types import SimpleNamespace

    from faultquad.baselines import GrBALConfig, MPCConfig, ReBALConfig, init_model_state

    g, r = (
        GrBALConfig(hidden=(16,), past_m=2, future_k=2),
        ReBALConfig(lstm_size=8, seq_len=4, context_len=2),
    )
    mpc = MPCConfig(num_candidates=8, horizon=2)
    ctl = tmb.make_mb_controller("grbal", g, r, mpc, fq_env.EnvConfig())
    data = Transitions.make(jnp.ones((2, 4, 37)), jnp.zeros((2, 4, 12)), jnp.ones((2, 4, 37)))
    model = init_model_state(jax.random.key(0), data, g)
    params = tmb.MBParams(model.params, model.norm)
    act, observe, carry = tmb.episode_hooks(ctl, params)
    obs = 0.1 * jax.random.normal(jax.random.key(1), (2, 37))
    state = SimpleNamespace(obs=obs[0])
    stepped = SimpleNamespace(obs=obs[1], info={"next_obs": obs[1]})
    a = act(carry, state, jax.random.key(2))
    a_ref, _ = ctl.act(params, ctl.init(1), obs[:1], jax.random.key(2))
    np.testing.assert_array_equal(a, a_ref[0])
    carry, _ = observe(carry, state, a, stepped, jnp.bool_(True))
    np.testing.assert_array_equal(carry.valid, [[0.0, 1.0]])
    np.testing.assert_array_equal(carry.next_obs[0, -1], obs[1])


# ------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def grbal_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("mb_runs")
    return _run(root, "grbal", "grbal-a", 2)


def _check_run_dir(run_dir, method: str):
    assert (run_dir / "config.json").is_file()
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["method"] == method and manifest["action"]["mode"] == "absolute"
    recs = _records(run_dir)
    assert [r["step"] for r in recs] == [1, 2]
    loss = "model/meta_loss" if method == "grbal" else "model/loss"
    for r in recs:
        assert np.isfinite(r[loss]) and r["env_steps_per_s"] > 0
        assert "episode_return" in r and "fall_rate" in r
    assert recs[0]["random_actions"] == 1.0 and "plan_ms_per_step" not in recs[0]
    assert recs[1]["random_actions"] == 0.0 and recs[1]["plan_ms_per_step"] > 0
    assert recs[1]["env_steps"] == 2 * 4 * 5
    steps = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [1, 2]


@pytest.mark.slow
def test_cli_grbal_end_to_end(grbal_run):
    _check_run_dir(grbal_run, "grbal")
    state = _restore(grbal_run, 2)
    assert int(state.iteration) == 2 and int(state.model.step) == 2 * 2
    assert float(state.dataset.valid.sum()) == 2 * 4 * 5  # ring of 2 iterations, full


@pytest.mark.slow
def test_cli_rebal_end_to_end(tmp_path):
    run_dir = _run(tmp_path, "rebal", "rebal-a", 2)
    _check_run_dir(run_dir, "rebal")
    _check_eval_hook(run_dir, "rebal")


@pytest.mark.slow
def test_resume_matches_uninterrupted_run(grbal_run, tmp_path):
    root = grbal_run.parent
    part = _run(root, "grbal", "grbal-b", 1)
    assert tmb.main(["--resume", str(part), "--iterations", "2", "--quiet"]) == 0
    a, b = _restore(grbal_run, 2), _restore(part, 2)
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert len(la) == len(lb)
    for (path, x), (_, y) in zip(la, lb, strict=True):
        if jnp.issubdtype(jnp.asarray(x).dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=str(path))
    ra, rb = _records(grbal_run), _records(part)
    assert [r["step"] for r in rb] == [1, 2]
    for key in ("model/meta_loss", "model/pre_adapt_loss", "step_reward", "dataset_valid"):
        assert ra[1][key] == rb[1][key], key
    _check_eval_hook(grbal_run, "grbal")


def _check_eval_hook(run_dir, method: str):
    """load_mb_controller + act/update inside a jitted lax.scan over control steps."""
    controller, params, manifest = tmb.load_mb_controller(run_dir)
    assert controller.method == method and manifest["checkpoint_iteration"] == 2
    N, steps = 3, 4
    obs_seq = 0.1 * jax.random.normal(jax.random.key(5), (steps + 1, N, fq_env.OBS_SIZE))

    @jax.jit
    def rollout(params, rng):
        def body(mem, t):
            obs, nxt = obs_seq[t], obs_seq[t + 1]
            action, mem = controller.act(params, mem, obs, jax.random.fold_in(rng, t))
            done = jnp.zeros(N).at[0].set(t == 1)
            mem = controller.update(params, mem, obs, action, nxt, done, jnp.ones(N))
            return mem, action

        return jax.lax.scan(body, controller.init(N), jnp.arange(steps))

    mem, acts = rollout(params, jax.random.key(0))
    assert acts.shape == (steps, N, fq_env.ACTION_SIZE)
    assert np.all(np.abs(np.asarray(acts)) <= 1.0) and np.all(np.isfinite(np.asarray(acts)))
    if isinstance(mem, Transitions):  # env 0 was done at t=1: its history holds 2 transitions
        np.testing.assert_array_equal(np.asarray(mem.valid.sum(-1)), [2, 2, 2])
    # the same functions through the module-level names
    a2, _ = tmb.mb_act(controller, params, controller.init(N), obs_seq[0], jax.random.key(1))
    assert a2.shape == (N, fq_env.ACTION_SIZE)
