"""Tests of the GrBAL / ReBAL training loop (faultquad.agents.mb.train) at tiny sizes, and of
their evaluation (``faultquad.evaluate``) and dynamics-model export (``faultquad.export``).

The env step is the slow compile on CPU: the end-to-end runs share compiled programs through
the trainer cache (keyed by the configuration fields that change programs), so the grbal run,
its resume and the evaluation hook compile the loop once. The tiny grbal and rebal runs are
module fixtures shared by the training and the evaluation tests; one in-process sweep evaluates
both (and the grbal export, which hits the run's compiled sweep), while the same grbal sweep
sharded over 2 forced CPU devices runs in a background subprocess started before it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from experiment_module import load_experiment
from jaxpr_equations import qr_operand_ranks

from faultquad import evaluate, play
from faultquad import train as train_cli
from faultquad.agents.mb import Transitions, sample_segments
from faultquad.agents.mb import train as tmb
from faultquad.agents.pearl.train import TrainConfig
from faultquad.envs import env as fq_env
from faultquad.envs import faults, robot
from faultquad.envs.layout import OBS_SIZE, OBS_SLICES
from faultquad.eval import agents, metrics, sources, sweep
from faultquad.export import export, inference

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
    assert train_cli.main(argv) == 0
    return root / name


def _records(run_dir):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def _restore(run_dir, step: int):
    config = runs_config(run_dir)
    trainer = tmb.MBTrainer.build(config)
    from faultquad.training.checkpoints import CheckpointStore

    store = CheckpointStore(run_dir / "checkpoints", create=False)
    state, _ = store.restore(step, trainer.abstract_state())
    return state


def runs_config(run_dir) -> tmb.MBTrainConfig:
    from faultquad.training.rundir import RunDir

    return RunDir(run_dir.parent, run_dir.name, resume=True).load_config(tmb.MBTrainConfig)


def _assert_states_match(expected, actual, label: str = "", **tolerance: float) -> None:
    """Leaf by leaf, keys as their data: equal, or within ``assert_allclose``'s ``tolerance``."""
    for (path, x), (_, y) in zip(
        jax.tree_util.tree_leaves_with_path(expected),
        jax.tree_util.tree_leaves_with_path(actual),
        strict=True,
    ):
        if jnp.issubdtype(jnp.asarray(x).dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        if tolerance:
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), err_msg=f"{label}{path}",
                                       **tolerance)  # fmt: skip
        else:
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x), err_msg=f"{label}{path}")


def _seed(tree, k: int):
    """Seed ``k``'s slice of a tree with a leading seed axis."""
    return jax.tree.map(lambda x: x[k], tree)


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


def test_env_reward_on_obs_layout():
    """The MPC reward on the 37-d observation layout: moving at the commanded speed beats standing
    still, rolling costs, and one batch of candidates scores in one call."""
    cfg = fq_env.EnvConfig()
    sl = fq_env.OBS_SLICES
    vx, roll = sl["base_lin_vel"].start, sl["rpy"].start
    obs = jnp.zeros((3, fq_env.OBS_SIZE))
    nxt = obs.at[:, sl["foot_contact"]].set(1.0)
    nxt = nxt.at[1, vx].set(cfg.target_velocity)  # at the commanded speed
    nxt = nxt.at[2, vx].set(cfg.target_velocity).at[2, roll].set(0.4)  # rolled
    r = tmb.env_reward_fn(cfg)(obs, jnp.zeros((3, fq_env.ACTION_SIZE)), nxt)
    assert r.shape == (3,)
    assert r[1] > r[0] and r[1] > r[2], r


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
    with pytest.raises(ValueError, match="method"):
        tmb.MBTrainConfig(method="pets")
    cases = [
        (["--num-envs", "0"], "num_envs"),
        (["--grbal.past-m", "0"], "past_m"),
        (["--rebal.online-mode", "bogus"], "online_mode"),
        (["--mpc.horizon", "-1"], "horizon"),
        (["--random-iterations", "-1"], "random_iterations"),
        (["--train-locks", "XX_knee"], "XX_knee"),
        (["--steps-per-iteration", "8"], "steps_per_iteration"),
    ]
    for argv, field in cases:
        with pytest.raises(SystemExit) as e:
            train_cli.main(["--method", "grbal", *argv])
        assert e.value.code == 2
        assert field in capsys.readouterr().err, argv


def test_default_action_mode_is_absolute():
    cfg = tmb.MBTrainConfig()
    assert cfg.env.action.mode == "absolute"
    assert tmb.manifest_for(cfg)["action"]["mode"] == "absolute"


def test_resume_refuses_config_flags(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train_cli.main(["--method", "grbal", "--resume", str(tmp_path), "--num-envs", "8"])
    assert "only --iterations" in capsys.readouterr().err


def test_method_resolution(tmp_path, capsys):
    """The CLI's method: --method, else the --resume run's, else the --config file's, else
    ref_metarl; the method picks the trainer (and its preset, its parser)."""
    resolve = train_cli.resolve_method
    mb, pearl = tmp_path / "mb", tmp_path / "pearl"
    for run, method in ((mb, "rebal"), (pearl, "noref_sac")):
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"method": method}))
    (tmp_path / "g.toml").write_text('method = "grbal"\nnum_envs = 8\n')
    assert resolve(["--method", "grbal", "--num-envs", "4"]) == "grbal"
    assert resolve(["--method=rebal"]) == "rebal"
    assert resolve(["--resume", str(mb)]) == "rebal" and tmb.is_mb_run(mb)
    assert resolve(["--resume", str(pearl), "--iterations", "3"]) == "noref_sac"
    assert not tmb.is_mb_run(pearl) and not tmb.is_mb_run(tmp_path / "missing")
    assert resolve(["--resume", str(tmp_path / "missing")]) == "ref_metarl"
    assert resolve(["--config", str(tmp_path / "g.toml"), "--num-envs", "4"]) == "grbal"
    assert resolve([f"--config={tmp_path / 'g.toml'}"]) == "grbal"
    assert resolve(["--config", str(tmp_path / "g.toml"), "--method", "ref_sac"]) == "ref_sac"
    assert resolve([]) == "ref_metarl"
    assert {m.name: m.config_class for m in train_cli.METHODS.values()} == {
        **dict.fromkeys(("ref_metarl", "ref_sac", "noref_sac", "noref_metarl"), TrainConfig),
        **dict.fromkeys(("grbal", "rebal"), tmb.MBTrainConfig),
    }
    missing = tmp_path / "missing.toml"
    for call in (resolve, train_cli.main):
        with pytest.raises(SystemExit) as e:
            call(["--config", str(missing)])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"error: --config {missing}: config file '{missing}': cannot read it" in err
    # --resume of a run with another model-based method than --method names
    with pytest.raises(SystemExit) as e:
        train_cli.main(["--resume", str(mb), "--method", "grbal"])
    assert e.value.code == 2
    assert "--method grbal differs from the run's method rebal" in capsys.readouterr().err


def test_help_lists_every_method_and_each_trainers_options(capsys):
    with pytest.raises(SystemExit):
        train_cli.main(["--help"])
    out = capsys.readouterr().out
    assert train_cli.CLI_DESCRIPTION.splitlines()[0] in out
    for name in train_cli.METHODS:
        assert f"\n  {name} " in out, name
    assert "--agent.batch-size" in out and "--grbal.past-m" not in out
    assert "--method {" + ",".join(train_cli.METHODS) + "}" in out  # usage and option list
    with pytest.raises(SystemExit) as e:
        train_cli.main(["--method", "grbl"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'grbl'" in err and all(f"'{m}'" in err for m in train_cli.METHODS)
    with pytest.raises(SystemExit):
        train_cli.main(["--method", "grbal", "--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m faultquad.train --method grbal|rebal")
    assert "--grbal.past-m" in out and "--rebal.online-mode" in out and "--agent." not in out


def test_mb_agent_matches_batched_controller():
    from types import SimpleNamespace

    from faultquad.agents.mb import GrBALConfig, MPCConfig, ReBALConfig, init_model_state

    g, r = (
        GrBALConfig(hidden=(16,), past_m=2, future_k=2),
        ReBALConfig(lstm_size=8, seq_len=4, context_len=2),
    )
    mpc = MPCConfig(num_candidates=8, horizon=2)
    ctl = tmb.make_mb_controller("grbal", g, r, mpc, fq_env.EnvConfig())
    data = Transitions.make(jnp.ones((2, 4, 37)), jnp.zeros((2, 4, 12)), jnp.ones((2, 4, 37)))
    model = init_model_state(jax.random.key(0), data, g)
    params = tmb.MBParams(model.params, model.norm)
    agent = agents.mb_agent(ctl)
    carry, extras = agent.init(params, None, ())
    assert extras == {} and agent.finish(params, carry) == {}
    obs = 0.1 * jax.random.normal(jax.random.key(1), (2, 37))
    state = SimpleNamespace(obs=obs[0])
    stepped = SimpleNamespace(obs=obs[1], info={"next_obs": obs[1]})
    a = agent.act(params, carry, state, jax.random.key(2))
    a_ref, _ = ctl.act(params, ctl.init(1), obs[:1], jax.random.key(2))
    np.testing.assert_array_equal(a, a_ref[0])
    carry = agent.observe(params, carry, state, a, stepped, jnp.bool_(True))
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
def test_vmapped_seeds_are_lone_runs_from_their_keys(grbal_run, tmp_path, capsys):
    """--num-seeds 2: each seed's state after 2 iterations is the one-seed trainer's (the
    grbal_run's compiled programs) run from that seed's split key; both seeds load as the
    trained seeds of one source, the export takes the one named by --seed-index, and a run
    resumed after its first iteration ends bitwise where the uninterrupted one did."""
    run = _run(tmp_path, "grbal", "grbal-s2", 2, "--num-seeds", "2")
    config = runs_config(run)
    two = _restore(run, 2)
    lone = tmb.MBTrainer.build(dataclasses.replace(config, num_seeds=1))
    keys = jax.random.split(jax.random.key(config.seed), 2)
    for k in range(2):
        st = lone._init_jit(keys[k])
        for it in range(2):
            st, _ = lone.collect(st, jnp.asarray(it < config.random_iterations))
            st, _ = lone.fit(st)
        # vmapped and lone programs differ in the contact solver's last digits
        _assert_states_match(st, _seed(two, k), f"seed {k} ", rtol=1e-3, atol=1e-4)
    w = [np.asarray(two.model.params["params"]["hidden_0"]["kernel"][k]) for k in range(2)]
    assert not np.allclose(w[0], w[1])  # independent seeds
    rec = _records(run)[-1]
    assert rec["env_steps"] == 2 * 2 * 4 * 5 and "episode_return/seed1" in rec
    src = sources.load_source(str(run))
    assert src.num_trained_seeds == 2 and src.info["num_seeds_trained"] == 2
    np.testing.assert_array_equal(
        np.asarray(src.params.model["params"]["hidden_0"]["kernel"]), np.stack(w)
    )
    out = tmp_path / "export_seed1"
    assert export.main([str(run), str(out), "--seed-index", "1"]) == 0
    manifest, back = export.load_mb_model(out)
    assert manifest["seed_index"] == 1 and "num_seeds" not in manifest
    np.testing.assert_array_equal(np.asarray(back.model["params"]["hidden_0"]["kernel"]), w[1])
    assert export.main([str(run), str(tmp_path / "x"), "--seed-index", "2"]) == 2
    assert "seed_index 2 outside [0, 2)" in capsys.readouterr().err
    part = _run(tmp_path, "grbal", "grbal-s2-part", 1, "--num-seeds", "2")  # killed, resumed
    assert train_cli.main(["--resume", str(part), "--iterations", "2", "--quiet"]) == 0
    _assert_states_match(two, _restore(part, 2))


@pytest.fixture(scope="module")
def rebal_run(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("mb_runs_rebal"), "rebal", "rebal-a", 2)


@pytest.mark.slow
def test_cli_rebal_end_to_end(rebal_run):
    _check_run_dir(rebal_run, "rebal")
    _check_eval_hook(rebal_run, "rebal")


@pytest.mark.slow
def test_rebal_seeds_initialise_one_after_another(rebal_run):
    """--num-seeds 2 ReBAL: no QR of the LSTM's orthogonal init is batched over the seeds
    (several batched QRs at once deadlocked XLA's 2-thread CPU pool), and each seed's initial
    state is the one-seed trainer's from that seed's split key (its model bitwise)."""
    config = dataclasses.replace(runs_config(rebal_run), num_seeds=2)
    two = tmb.MBTrainer.build(config)
    keys = two.seed_keys(jax.random.key(config.seed))
    ranks = qr_operand_ranks(jax.make_jaxpr(two._init_jit)(keys).jaxpr)
    assert len(ranks) >= 4  # the cell's four recurrent kernels at least
    assert set(ranks) == {2}, "a QR batched over seeds"
    state = two.init(config.seed)
    lone = tmb.MBTrainer.build(dataclasses.replace(config, num_seeds=1))
    for k in range(2):
        one, seed_k = lone._init_jit(keys[k]), _seed(state, k)
        # the env's reset positions differ in the last digit between the two programs
        _assert_states_match(one, seed_k, f"seed {k} ", rtol=1e-6, atol=1e-7)
        _assert_states_match(one.model.params, seed_k.model.params, f"seed {k} model ")
    kernel = state.model.params["params"]["cell"]["hi"]["kernel"]
    assert not np.allclose(kernel[0], kernel[1])  # independent seeds


@pytest.mark.slow
def test_resume_matches_uninterrupted_run(grbal_run, tmp_path):
    root = grbal_run.parent
    part = _run(root, "grbal", "grbal-b", 1)
    assert train_cli.main(["--resume", str(part), "--iterations", "2", "--quiet"]) == 0
    _assert_states_match(_restore(grbal_run, 2), _restore(part, 2))
    ra, rb = _records(grbal_run), _records(part)
    assert [r["step"] for r in rb] == [1, 2]
    for key in ("model/meta_loss", "model/pre_adapt_loss", "step_reward", "dataset_valid"):
        assert ra[1][key] == rb[1][key], key
    _check_eval_hook(grbal_run, "grbal")


@pytest.mark.slow
def test_time_limit_checkpoints_and_stops(grbal_run):
    """--time-limit-s stops after the first iteration past it and checkpoints that iteration
    (same compiled programs as grbal_run: the limit is not part of the trainer's key)."""
    run = _run(grbal_run.parent, "grbal", "grbal-t", 5, "--time-limit-s", "1e-6")
    assert [r["step"] for r in _records(run)] == [1]
    steps = sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [1]
    assert runs_config(run).time_limit_s == 1e-6
    with pytest.raises(ValueError, match="time_limit_s"):
        tmb.MBTrainConfig(time_limit_s=-1.0)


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


# ------------------------------------------------------------------ evaluation and export
EVAL_LOCKS = "none,HR_knee,FL_hip"  # 3 lock x episode items: padded to 4 on 2 devices
EVAL = ["--locks", EVAL_LOCKS, "--seeds", "2", "--episodes", "1", "--episode-length", "0.1"]
EVAL += ["--quiet"]
CRITERIA = ("x_distance", "cos_theta", "yaw", "fall_rate", "distance_ratio")


@pytest.fixture(scope="module")
def mb_export(grbal_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("mb_export") / "grbal"
    assert export.main([str(grbal_run), str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def sharded_proc(grbal_run, tmp_path_factory):
    """``python -m faultquad.evaluate GRBAL --devices 2`` on 2 forced CPU devices, started in
    the background (it compiles while this process trains rebal and runs its own sweep)."""
    out = tmp_path_factory.mktemp("mb_sharded")
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip()}
    env["JAX_PLATFORMS"] = "cpu"
    cmd = [sys.executable, "-m", "faultquad.evaluate", str(grbal_run), *EVAL]
    cmd += ["--devices", "2", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    yield proc, out
    if proc.poll() is None:
        proc.kill()
        proc.communicate()


@pytest.fixture(scope="module")
def mb_sweep(sharded_proc, grbal_run, rebal_run, mb_export, tmp_path_factory):
    out = tmp_path_factory.mktemp("mb_sweep")
    argv = [str(grbal_run), str(rebal_run), str(mb_export), "--names", "grbal,rebal,grbal_export"]
    argv += [*EVAL, "--reward-curves", "--out", str(out)]
    assert evaluate.main(argv) == 0
    return out


@pytest.mark.slow
def test_mb_sources_keys_and_options(grbal_run, rebal_run, mb_export, capsys):
    """Loading (no sweep, no compile): kinds, cache keys, planner override, option errors."""
    g, r, x = (sources.load_source(str(p)) for p in (grbal_run, rebal_run, mb_export))
    assert (g.kind, r.kind, x.kind) == ("mb", "mb", "mb_export")
    assert (g.name, r.name, x.name) == ("grbal", "rebal", "grbal")
    assert g.env_config.action.mode == "absolute" and g.num_trained_seeds == 1
    assert g.info["checkpoint_iteration"] == 2 and x.info["checkpoint_iteration"] == 2
    assert (g.info["mpc_num_candidates"], g.info["mpc_horizon"]) == (16, 3)
    assert g.info["mpc_cem_iterations"] == 0 and r.info["context_len"] == 2
    # a run and its export share one compiled sweep; methods and planner sizes do not
    proto = agents.Protocol()
    assert g.agent.program_key(proto) == x.agent.program_key(proto) != r.agent.program_key(proto)
    small = sources.with_mpc(g, num_candidates=8)
    assert small.agent.mpc.num_candidates == 8 and small.info["mpc_num_candidates"] == 8
    assert small.agent.program_key(proto) != g.agent.program_key(proto)
    assert small.agent.controller is not g.agent.controller
    assert r.agent.adaptation(proto)["kind"] == "online model adaptation"
    out = str(grbal_run.parent / "never")
    assert evaluate.main(["reference", "--mpc-candidates", "8", "--out", out]) == 2
    assert "only to GrBAL/ReBAL" in capsys.readouterr().err
    assert evaluate.main([str(grbal_run), "--mpc-horizon", "0", "--out", out]) == 2
    assert "horizon" in capsys.readouterr().err


@pytest.mark.slow
def test_mb_sweep_outputs(mb_sweep):
    res = json.loads((mb_sweep / "results.json").read_text())
    meta = res.pop("_meta")
    assert sorted(res) == ["grbal", "grbal_export", "rebal"]
    for method, cells in res.items():
        assert sorted(cells) == ["FL_hip", "HR_knee", "none"], method
        for cell in cells.values():
            assert set(cell) == set(CRITERIA)
            assert all(np.isfinite(c["mean"]) and c["n_seeds"] == 2 for c in cell.values())
            assert 0.0 <= cell["fall_rate"]["mean"] <= 1.0
    info = meta["methods"]
    kinds = [info[m]["source"] for m in ("grbal", "rebal", "grbal_export")]
    assert kinds == ["mb", "mb", "mb_export"]
    for m in ("grbal", "rebal"):
        assert info[m]["adaptation"]["kind"] == "online model adaptation"
        assert info[m]["adaptation"]["exploration"].startswith("none")
        assert info[m]["seed_axis"] == "evaluation rng seeds (one model)"
        assert info[m]["checkpoint_iteration"] == 2 and info[m]["mpc_num_candidates"] == 16
        assert info[m]["mpc_horizon"] == 3 and info[m]["mpc_cem_iterations"] == 0
    assert "M=2" in info["grbal"]["adaptation"]["how"]
    table = (mb_sweep / "table.md").read_text()
    assert table.count("| grbal |") == 5 and table.count("| rebal |") == 5
    assert "online model adaptation" in table and "exploration rollout" not in table
    csv = (mb_sweep / "results.csv").read_text().splitlines()
    assert len(csv) == 1 + 3 * 3 * 5 and any(ln.startswith("rebal,HR_knee,") for ln in csv)
    for name in ("fig2_trajectories.png", "fig3_rewards.png"):
        assert (mb_sweep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    with np.load(mb_sweep / "episodes.npz") as ep:
        for lock in ("none", "HR_knee"):
            for c in CRITERIA:
                run, exp = ep[f"grbal/{lock}/{c}"], ep[f"grbal_export/{lock}/{c}"]
                assert run.shape == (2, 1) and np.all(np.isfinite(ep[f"rebal/{lock}/{c}"]))
                np.testing.assert_array_equal(exp, run)  # the export is the run's model
        # the seed axis is evaluation rng streams: the MPC's candidates differ per seed
        assert any(ep[f"grbal/{lock}/{c}"][0, 0] != ep[f"grbal/{lock}/{c}"][1, 0]
                   for lock in ("none", "HR_knee") for c in ("yaw", "cos_theta"))  # fmt: skip


@pytest.mark.slow
def test_mb_sweep_equals_direct_run_episode(grbal_run, mb_sweep):
    """One (lock, seed, episode) of the sweep, recomputed by run_episode + the MB agent."""
    controller, params, _ = tmb.load_mb_controller(grbal_run)
    env_cfg = dataclasses.replace(runs_config(grbal_run).env, episode_length_s=0.1)
    env = fq_env.FaultQuadEnv(env_cfg)
    agent = agents.mb_agent(controller)
    carry0, _ = agent.init(params, None, ())

    def act(carry, state, key):
        return agent.act(params, carry, state, key)

    def observe(carry, state, action, stepped, valid):
        return agent.observe(params, carry, state, action, stepped, valid), None

    lock, li, s, e = "HR_knee", 1, 1, 0
    fault = jax.tree.map(lambda x: x[li], faults.parse_fault_set(EVAL_LOCKS).faults)
    # episode_keys: fold_in(fold_in(PRNGKey(--seed), s), e); split in 5: [3] reset, [4] steps
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(0), s), e)
    np.testing.assert_array_equal(key, sweep.episode_keys(0, 2, 1)[s, e])
    k = jax.random.split(key, 5)

    @jax.jit
    def episode(fault, k_reset, k_steps):
        s0 = env.reset(k_reset, fault)
        return agents.run_episode(env, s0, env.episode_steps, act, observe, carry0, k_steps)

    rec, mem = episode(fault, k[3], k[4])
    assert rec["xy"].shape == (6, 2) and float(jnp.sum(mem.valid)) == 2  # history M=2 full
    duration = env.episode_steps * env_cfg.ctrl_dt
    crit = metrics.episode_metrics(
        rec["xy"], rec["yaw"], rec["fallen"], v_d=env_cfg.target_velocity, duration=duration
    )
    with np.load(mb_sweep / "episodes.npz") as ep:
        for c in CRITERIA:
            np.testing.assert_allclose(ep[f"grbal/{lock}/{c}"][s, e], crit[c], atol=1e-5, err_msg=c)


@pytest.mark.slow
def test_mb_export_round_trip(grbal_run, mb_export, capsys):
    _, params, _ = tmb.load_mb_controller(grbal_run)
    m = json.loads((mb_export / "manifest.json").read_text())
    assert m["format"] == inference.MB_FORMAT_NAME and m["format_version"] == 1
    assert m["method"] == "grbal" and m["checkpoint_iteration"] == 2 and m["package_version"]
    assert m["action"]["mode"] == "absolute" and len(m["action"]["bound"]) == 12
    assert m["env"]["action"]["mode"] == "absolute" and m["run_dir"] == str(grbal_run)
    assert (m["mpc"]["num_candidates"], m["mpc"]["horizon"]) == (16, 3)
    assert m["grbal"]["past_m"] == 2 and m["grbal"]["hidden"] == [16, 16]
    layers = m["model"]["layers"]
    assert [(ly["in"], ly["out"]) for ly in layers] == [(37 + 12, 16), (16, 16), (16, 37)]
    assert [ly["activation"] for ly in layers] == ["relu", "relu", "linear"]
    assert m["normalizer"]["fields"] == list(export.NORMALIZER_FIELDS)
    flat = export.flatten_params(params.model)
    with np.load(mb_export / "params.npz") as z:
        assert sorted(z.files) == sorted(
            [f"model/{k}" for k in flat] + [f"norm/{f}" for f in export.NORMALIZER_FIELDS]
        )
        for k, v in flat.items():
            np.testing.assert_array_equal(z[f"model/{k}"], np.asarray(v), err_msg=k)
            assert m["model"]["arrays"][k] == list(v.shape)
        for f in export.NORMALIZER_FIELDS:
            np.testing.assert_array_equal(z[f"norm/{f}"], np.asarray(getattr(params.norm, f)))
    manifest, back = export.load_mb_model(mb_export)
    assert manifest == m
    la, lb = jax.tree_util.tree_leaves_with_path(params), jax.tree_util.tree_leaves_with_path(back)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (p, a), (_, b) in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(p))
    # not a policy: numpy inference refuses it, naming what it is and what to do instead
    with pytest.raises(inference.ExportFormatError, match="dynamics-model export.*not a policy"):
        inference.Policy.load(mb_export)
    with pytest.raises(inference.ExportFormatError, match="faultquad.evaluate"):
        inference.Policy.load(mb_export / "manifest.json")
    # CLI errors: one model only; an existing export is not overwritten without --overwrite
    assert export.main([str(grbal_run), str(mb_export.parent / "x"), "--seed-index", "1"]) == 2
    assert "seed_index 1 outside [0, 1)" in capsys.readouterr().err
    assert export.main([str(grbal_run), str(mb_export)]) == 2
    assert "not empty" in capsys.readouterr().err
    # --step: the model of an older checkpoint; one the run does not keep is refused by name
    older = mb_export.parent / "at1"
    assert export.main([str(grbal_run), str(older), "--step", "1"]) == 0
    assert json.loads((older / "manifest.json").read_text())["checkpoint_iteration"] == 1
    assert export.main([str(grbal_run), str(mb_export.parent / "at5"), "--step", "5"]) == 2
    assert "it holds: 1, 2" in capsys.readouterr().err


def test_export_reward_copy_changes_what_the_planner_scores(mb_export, tmp_path, capsys):
    """experiments/export_reward.py: the copy's MPC reward is the new weights' (a moving
    observation scores differently), its model is the original's, bad input writes nothing."""
    script = load_experiment("export_reward")
    out = tmp_path / "capped"
    script.main([str(mb_export), str(out), "--set", "velocity_tracking=0",
                 "--set", "forward_velocity=1"])  # fmt: skip
    old, new = sources.load_source(str(mb_export)), sources.load_source(str(out))
    assert (new.env_config.reward.velocity_tracking, new.env_config.reward.forward_velocity) == (
        0.0, 1.0)  # fmt: skip
    assert (
        dataclasses.replace(
            new.env_config.reward,
            velocity_tracking=old.env_config.reward.velocity_tracking,
            forward_velocity=old.env_config.reward.forward_velocity,
        )
        == old.env_config.reward
    )
    for a, b in zip(jax.tree.leaves(old.params), jax.tree.leaves(new.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    s_next = jnp.zeros(OBS_SIZE).at[OBS_SLICES["base_lin_vel"].start].set(0.1)
    r_old = tmb.env_reward_fn(old.env_config)(s_next, None, s_next)
    r_new = tmb.env_reward_fn(new.env_config)(s_next, None, s_next)
    # 0.1 m/s of v_d 0.5: tracking form exp(-0.4^2/0.25^2), capped form 0.1/0.5
    np.testing.assert_allclose(float(r_new - r_old), 0.2 - np.exp(-(0.4**2) / 0.25**2), atol=1e-5)
    m = json.loads((out / "manifest.json").read_text())
    assert m["reward_override"]["after"] == {"velocity_tracking": 0.0, "forward_velocity": 1.0}
    assert m["reward_override"]["before"] == {"velocity_tracking": 1.0, "forward_velocity": 0.0}
    with pytest.raises(SystemExit, match="exists"):  # never over an existing path
        script.main([str(mb_export), str(out), "--set", "pose=0"])
    with pytest.raises(SystemExit):
        script.main([str(mb_export), str(tmp_path / "b"), "--set", "speed=1"])
    assert "TERM one of velocity_tracking" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no manifest.json"):
        script.main([str(tmp_path), str(tmp_path / "c"), "--set", "pose=0"])
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


@pytest.mark.slow
def test_mb_rebal_export_manifest(rebal_run, tmp_path):
    out = export.export_mb_model(tmp_path / "r", *tmb.load_mb_controller(rebal_run)[1:])
    m = json.loads((out / "manifest.json").read_text())
    assert m["method"] == "rebal" and m["model"]["type"] == "lstm_reader+mlp_head"
    assert m["model"]["lstm"]["size"] == 16 and m["rebal"]["context_len"] == 2
    head = m["model"]["head"]["layers"]
    assert [(ly["in"], ly["out"]) for ly in head] == [(16 + 37 + 12, 16), (16, 37)]
    assert m["model"]["arrays"]["params/cell/hi/kernel"] == [16, 16]
    src = sources.load_source(str(out))
    assert src.kind == "mb_export" and src.name == "rebal"


@pytest.mark.slow
def test_mb_sharded_sweep_equals_unsharded(sharded_proc, mb_sweep):
    proc, out = sharded_proc
    stdout, stderr = proc.communicate(timeout=900)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    meta = json.loads((out / "results.json").read_text())["_meta"]
    assert meta["methods"]["grbal"]["source"] == "mb"
    with np.load(out / "episodes.npz") as sh, np.load(mb_sweep / "episodes.npz") as one:
        keys = sorted(sh.files)
        assert keys == sorted(k for k in one.files if k.startswith("grbal/"))
        for k in keys:  # the same episodes; float rounding of differently batched programs
            np.testing.assert_allclose(sh[k], one[k], rtol=0, atol=1e-5, err_msg=k)


@pytest.mark.slow
def test_mb_export_plays_in_mujoco_through_its_mpc(mb_export, capsys):
    """python -m faultquad.play on a GrBAL export: online adaptation + MPC in MuJoCo C, the
    same steps as the MJX sweep's episode hooks take (the actions stay in [-1, 1] and the
    targets in the joint ranges); exploration options are refused."""
    res, crit = play.play(mb_export, lock="HR_knee", seconds=0.3)
    assert res.steps_run == 15 and np.all(np.isfinite(res.xy))
    assert set(crit) >= {"x_distance", "cos_theta", "yaw", "fall_rate"}
    ctl, _ = play.load(mb_export)
    ctl.reset()
    obs = np.zeros(OBS_SIZE, np.float32)
    obs[OBS_SLICES["joint_pos"]] = robot.J_INIT
    q = ctl.step(obs, np.full(4, 30.0))
    lo, hi = np.asarray(robot.JOINT_RANGE).T
    assert q.shape == (12,) and np.all(q >= lo - 1e-6) and np.all(q <= hi + 1e-6)
    assert play.main([str(mb_export), "--protocol", "online"]) == 2
    assert "adapts online by design" in capsys.readouterr().err
