"""Trainer: determinism, resume == uninterrupted, checkpoint integrity, CLI, NaN filtering.

All tests share one tiny config, so the compiled iteration functions are built once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxpr_equations import qr_operand_ranks
from tiny_configs import TINY_AGENT, tiny_train_config

from faultquad import train as train_cli
from faultquad.agents.pearl import train
from faultquad.training.checkpoints import CheckpointError, CheckpointStore
from faultquad.training.config import config_from_dict, config_to_dict, parse_args_and_config
from faultquad.training.metrics_log import MetricsLogger


def tiny(tmp_path, **kw) -> train.TrainConfig:
    return tiny_train_config(tmp_path, **kw)


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb, strict=True)
    )


@pytest.fixture(scope="module")
def trainer(tmp_path_factory):
    return train.Trainer.build(tiny(tmp_path_factory.mktemp("runs")))


def _run(trainer, iterations: int):
    state = trainer.init()
    for it in range(iterations):
        fn = trainer.iteration_fn(warmup=it < trainer.config.warmup_iterations)
        state, _ = fn(state)
    return state


@pytest.mark.slow
def test_no_program_holds_a_qr(trainer):
    """The 2-seed programs (init, warm-up and learning iterations) hold no QR: vmapped over
    seeds and envs one would be a batched QR, which can deadlock XLA's CPU thread pool
    (docs/training.md, "A 2-seed ReBAL run hung on the CPU")."""
    two = train.Trainer.build(dataclasses.replace(trainer.config, num_seeds=2))
    assert two.config.grad_steps_per_iteration > 0  # the learning iteration holds the update
    keys = two._seed_keys()
    init, state = jax.make_jaxpr(two._init_fn(), return_shape=True)(keys)
    programs = {"init": init}
    for warmup in (True, False):
        fn = two.iteration_fn_on(None, warmup)
        programs[f"iteration, warmup={warmup}"] = jax.make_jaxpr(fn)(state)
    assert {name: qr_operand_ranks(p.jaxpr) for name, p in programs.items()} == dict.fromkeys(
        programs, []
    )


@pytest.mark.slow
def test_same_seed_same_result_and_seeds_differ(trainer):
    a = _run(trainer, 2)
    b = _run(trainer, 2)
    assert _leaves_equal(a, b)
    other = train.Trainer.build(dataclasses.replace(trainer.config, seed=1))
    assert other.iteration_fn(False) is not None
    c = other.init()
    assert not _leaves_equal(a.agent.params.actor, c.agent.params.actor)


@pytest.mark.slow
def test_resume_continues_like_an_uninterrupted_run(trainer, tmp_path, capsys):
    cfg = tiny(tmp_path, name="killed", iterations=2)
    path = train.train(cfg, quiet=True)
    # A killed run resumes from its last checkpoint and continues to 3 iterations.
    train.train(None, resume=str(path), quiet=False, iterations=3)
    assert "resumed from step 2 (of 3)" in capsys.readouterr().out
    _, _, resumed, step = train.load_run(path)
    assert step == 3
    straight = _run(trainer, 3)
    assert _leaves_equal(resumed, straight)
    recs = [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3]
    assert recs[1]["wall_s"] <= recs[2]["wall_s"]  # the wall clock goes on across the resume
    assert json.loads((path / "config.json").read_text())["iterations"] == 3


@pytest.mark.slow
def test_ctrl_c_checkpoints_exits_130_and_resumes_bit_identically(
    trainer, tmp_path, capsys, monkeypatch
):
    cfg = tiny(tmp_path, name="sigint", iterations=5, checkpoint_every=10)
    cfg_file = tmp_path / "cfg.json"
    cfg_file.write_text(json.dumps(config_to_dict(cfg)))
    log = MetricsLogger.log

    def log_then_ctrl_c(self, step, metrics):
        rec = log(self, step, metrics)
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)  # a real SIGINT, as from the terminal
        return rec

    monkeypatch.setattr(MetricsLogger, "log", log_then_ctrl_c)
    assert train_cli.main(["--config", str(cfg_file), "--quiet"]) == 130
    path = tmp_path / "sigint"
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"interrupted: checkpoint at step 2 written in '{path}'; continue with --resume {path}"
    )
    monkeypatch.setattr(MetricsLogger, "log", log)
    assert train_cli.main(["--resume", str(path), "--iterations", "3", "--quiet"]) == 0
    _, _, resumed, step = train.load_run(path)
    assert step == 3 and _leaves_equal(resumed, _run(trainer, 3))


@pytest.mark.slow
def test_corrupt_checkpoint_is_refused_and_previous_used(tmp_path):
    path = train.train(tiny(tmp_path, name="c", iterations=2), quiet=True)
    store = CheckpointStore(path / "checkpoints", create=False)
    assert store.steps() == [1, 2]
    # Flip bytes in the newest checkpoint's largest data file.
    files = [f for f in (path / "checkpoints" / "2").rglob("*") if f.is_file()]
    target = max(files, key=lambda f: f.stat().st_size)
    data = bytearray(target.read_bytes())
    for i in range(0, len(data), max(1, len(data) // 50)):
        data[i] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        store.verify(2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, _, _, step = train.load_run(path)
    assert step == 1
    assert any("2" in str(w.message) for w in caught)


def test_run_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        train.load_run(tmp_path)


def test_cli_help_lists_every_field(capsys):
    with pytest.raises(SystemExit) as exc:
        train_cli.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for flag in (
        "--method", "--num-envs", "--seed", "--num-seeds", "--train-locks",
        "--grad-steps-per-iteration", "--agent.batch-size", "--agent.latent-size",
        "--env.reward.forward-velocity", "--env.gait.swing-height", "--env.action.mode",
        "--resume", "--config",
    ):  # fmt: skip
        assert flag in out, flag
    assert "(default: 128)" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--num-envs", "0"], "num_envs must be >= 1"),
        (["--num-envs", "many"], "--num-envs: expected int"),
        (["--train-locks", "HR_kne"], "unknown motor 'HR_kne'"),
        (["--method", "magic"], "ref_metarl"),
        (["--env.action.mode", "torque"], "residual"),
        (["--agent.gamma", "1.5"], "gamma"),
        (["--seed", "4294967296"], "seed must be an int in [0, 2**32)"),
        (["--seed", "-1"], "seed must be an int in [0, 2**32)"),
        (["--time-limit-s", "-5"], "time_limit_s must be >= 0"),
        (["--collection", "sometimes"], "explore"),
        (["--explore-steps", "0"], "explore_steps=0 must lie in [1, 250)"),
    ],
)
def test_cli_bad_values_name_the_field(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        train_cli.main(argv + ["--run-root", str(tmp_path)])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_configs_stored_before_the_heading_and_pose_terms_keep_them_off():
    """The heading, pose and heading_abs weights' defaults are 1.0, 0.3 and 0.5 (tuned); a run
    directory or export written before a term existed (no ``env.reward.<term>``) must still
    load with 0, or its rewards (which the encoder reads) would change under it."""
    from faultquad.agents.mb import train as train_mb
    from faultquad.envs import env as fq_env

    TrainConfig = train.TrainConfig
    for term, default in (("heading", 1.0), ("pose", 0.3), ("heading_abs", 0.5)):
        assert getattr(TrainConfig().env.reward, term) == default
        assert getattr(train_mb.MBTrainConfig().env.reward, term) == default
        for cls in (TrainConfig, train_mb.MBTrainConfig):
            old = config_to_dict(cls())
            del old["env"]["reward"][term]
            assert getattr(config_from_dict(cls, old, stored=True).env.reward, term) == 0.0
            user = config_from_dict(cls, old).env.reward  # a user's file
            assert getattr(user, term) == default
    # an env section stored by the first design: capped terms (1) and (3), no later terms
    env_section = config_to_dict(TrainConfig().env)
    for late in ("heading", "velocity_tracking", "foot_forward", "pose", "heading_abs"):
        del env_section["reward"][late]
    env_section["reward"].update(forward_velocity=1.0, foot_direction=0.1)
    loaded = config_from_dict(fq_env.EnvConfig, env_section, stored=True).reward
    assert (loaded.heading, loaded.velocity_tracking, loaded.foot_forward) == (0.0, 0.0, 0.0)
    assert loaded.pose == loaded.heading_abs == 0.0
    assert (loaded.forward_velocity, loaded.foot_direction) == (1.0, 0.1)
    today = fq_env.EnvConfig().reward  # the tracking forms replace the capped ones
    assert (today.velocity_tracking, today.forward_velocity) == (1.0, 0.0)
    assert (today.foot_forward, today.foot_direction) == (0.1, 0.0)


def test_yaw_torque_ramp_schedule_and_its_checks(tmp_path):
    """``yaw_torque_ramp`` START,END: the torque bound's fraction is 0 before START, linear to
    1 at END, 1 after (a step at START when START == END); 0,0 is full scale without a traced
    value (the program of a run without a ramp); bad ramps are refused by name."""
    from faultquad.envs.env import EnvConfig

    torque = EnvConfig(yaw_torque_max=4.0)
    scale = train.Trainer(
        config=tiny(tmp_path, env=torque, yaw_torque_ramp=(2, 6)), env=None, vec=None,
        networks=None,
    ).yaw_torque_scale  # fmt: skip
    got = [float(scale(jnp.int32(i))) for i in (0, 1, 2, 3, 4, 6, 9)]
    assert got == [0.0, 0.0, 0.0, 0.25, 0.5, 1.0, 1.0]
    step = train.Trainer(
        config=tiny(tmp_path, env=torque, yaw_torque_ramp=(3, 3)), env=None, vec=None,
        networks=None,
    ).yaw_torque_scale  # fmt: skip
    assert [float(step(jnp.int32(i))) for i in (2, 3, 4)] == [0.0, 1.0, 1.0]
    off = train.Trainer(config=tiny(tmp_path, env=torque), env=None, vec=None, networks=None)
    assert off.yaw_torque_scale(jnp.int32(0)) == 1.0
    with pytest.raises(ValueError, match=r"yaw_torque_ramp=\(5, 2\) must be START,END"):
        tiny(tmp_path, env=torque, yaw_torque_ramp=(5, 2))
    with pytest.raises(ValueError, match="ramps pushes that are off"):
        tiny(tmp_path, yaw_torque_ramp=(0, 10))
    force_only = tiny(tmp_path, env=EnvConfig(lateral_force_max=10.0), yaw_torque_ramp=(0, 10))
    assert force_only.yaw_torque_ramp == (0, 10)


def test_policy_mean_reg_release_schedule_and_its_checks(tmp_path):
    """``policy_mean_reg_release`` START,END: the weight is ``agent.policy_mean_reg`` up to
    START, log-linear to ``policy_mean_reg_final`` at END (the geometric mean halfway), the
    final value after; a step when START == END; 0,0 gives no traced value; a release that
    cannot be log-linear, or runs backwards, is refused by name."""
    strong = dataclasses.replace(TINY_AGENT, policy_mean_reg=10.0)

    def schedule(**kw):
        cfg = tiny(tmp_path, agent=strong, **kw)
        return train.Trainer(config=cfg, env=None, vec=None, networks=None).policy_mean_reg

    lam = schedule(policy_mean_reg_release=(2, 6), policy_mean_reg_final=1e-3)
    got = [float(lam(jnp.int32(i))) for i in (0, 2, 4, 6, 9)]
    assert got == pytest.approx([10.0, 10.0, 0.1, 1e-3, 1e-3], rel=1e-5)
    step = schedule(policy_mean_reg_release=(3, 3), policy_mean_reg_final=0.5)
    assert [float(step(jnp.int32(i))) for i in (2, 3, 4)] == pytest.approx([10.0, 0.5, 0.5])
    assert schedule()(jnp.int32(5)) is None
    with pytest.raises(ValueError, match=r"policy_mean_reg_release=\(5, 2\) must be START,END"):
        tiny(tmp_path, policy_mean_reg_release=(5, 2))
    with pytest.raises(ValueError, match="policy_mean_reg_final must be > 0, got 0.0"):
        tiny(tmp_path, policy_mean_reg_final=0.0)
    off = dataclasses.replace(strong, policy_mean_reg=0.0)
    with pytest.raises(ValueError, match="agent.policy_mean_reg=0.0 to"):
        tiny(tmp_path, agent=off, policy_mean_reg_release=(0, 4))


@pytest.mark.slow
def test_policy_mean_reg_release_reaches_the_gradient_steps(tmp_path):
    """A run with a release logs the weight its gradient steps used in every iteration that
    updates (none in the warm-up), and its actor ends apart from the same run's without the
    release (same seed; the two differ from iteration END on)."""
    strong = dataclasses.replace(TINY_AGENT, policy_mean_reg=10.0)

    def run(**extra):
        trainer = train.Trainer.build(tiny(tmp_path, agent=strong, iterations=4, **extra))
        state, logged = trainer.init(), []
        for it in range(4):
            warmup = it < trainer.config.warmup_iterations
            state, metrics = trainer.iteration_fn(warmup=warmup)(state)
            logged.append(metrics.get("agent/policy_mean_reg"))
        return state, logged

    released, logged = run(policy_mean_reg_release=(2, 3), policy_mean_reg_final=1e-3)
    assert logged[0] is None  # the one warm-up iteration makes no update
    assert [float(v[0]) for v in logged[1:]] == pytest.approx([10.0, 10.0, 1e-3], rel=1e-5)
    constant, logged_constant = run()
    assert all(v is None for v in logged_constant)
    assert not _leaves_equal(released.agent.params.actor, constant.agent.params.actor)


@pytest.mark.slow
def test_yaw_torque_ramp_reaches_the_training_episodes(tmp_path):
    """A run with a ramp starts its envs without torque, logs the scale of every iteration and
    puts the scaled torque on the episodes that start once it is on."""
    from faultquad.envs.env import EnvConfig

    cfg = tiny(
        tmp_path, env=EnvConfig(yaw_torque_max=4.0, episode_length_s=0.1), explore_steps=2,
        yaw_torque_ramp=(1, 3), iterations=5,
    )  # fmt: skip
    trainer = train.Trainer.build(cfg)
    torso = trainer.env.mj_model.body("torso").id
    state = trainer.init()
    assert not np.any(np.asarray(state.env_state.data.xfrc_applied))
    logged = []
    for it in range(cfg.iterations):
        state, metrics = trainer.iteration_fn(warmup=it < cfg.warmup_iterations)(state)
        logged.append(float(metrics["env/yaw_torque_scale"][0]))
        tau = np.abs(np.asarray(state.env_state.data.xfrc_applied[..., torso, 5]))
        assert np.all(tau <= 4.0 * logged[-1] + 1e-6)
        if it <= 1:
            assert not np.any(tau)  # before START every episode starts without torque
    assert np.all(tau > 0)  # 5-step episodes: every env has restarted since
    assert logged == [0.0, 0.0, 0.5, 1.0, 1.0]


def test_presets_set_the_method_defaults():
    cfg = config_from_dict(train.TrainConfig, train.PRESETS["noref_sac"])
    assert cfg.env.action.mode == "absolute" and cfg.agent.latent_size == 0
    assert cfg.train_locks == "all8"
    cfg = config_from_dict(train.TrainConfig, train.PRESETS["ref_metarl"])
    assert cfg.env.action.mode == "residual" and cfg.agent.latent_size == 5
    assert cfg.train_locks == "train"


@pytest.mark.slow
def test_nan_transitions_never_reach_the_replay(trainer):
    state = trainer.init()
    qvel = state.env_state.data.qvel.at[0, 1, 7].set(jnp.nan)  # seed 0, env 1
    state = state.replace(
        env_state=state.env_state.replace(data=state.env_state.data.replace(qvel=qvel))
    )
    state, metrics = trainer.iteration_fn(warmup=True)(state)
    assert float(metrics["nan_resets"][0]) == 1.0
    replay = state.replay
    for leaf in jax.tree.leaves(replay.data):
        assert np.all(np.isfinite(np.asarray(leaf)))
    cfg = trainer.config
    assert int(replay.size.sum()) == cfg.num_envs * cfg.env_steps_per_iteration - 1


def test_cpu_defaults_and_the_gpu_config_that_sets_pearls_values_back():
    """The CPU-sized defaults pull the residual towards the generator (critic burn-in, small
    initial noise, strong mean regulariser) and train without the yaw torque; the GPU config
    runs PEARL's values and the ±4 N·m yaw torque ramped in over iterations 150-400 (explicit
    flags turn it off: the arms before it), and a stored agent section without
    ``initial_log_std`` loads with 0 (its init then)."""
    from pathlib import Path

    cpu = train.TrainConfig()
    assert (cpu.iterations, cpu.critic_warmup_iterations) == (80, 40)
    assert (cpu.agent.initial_log_std, cpu.agent.policy_mean_reg) == (-1.5, 10.0)
    assert (cpu.env.yaw_torque_max, cpu.yaw_torque_ramp) == (0.0, (0, 0))
    toml = Path(__file__).resolve().parents[1] / "experiments/configs/gpu_ref_metarl.toml"
    gpu, _ = parse_args_and_config(
        train.TrainConfig, ["--config", str(toml), "--preset", "ref_metarl"], train.PRESETS
    )
    assert gpu.critic_warmup_iterations == 0
    assert (gpu.agent.initial_log_std, gpu.agent.policy_mean_reg) == (0.0, 1e-3)
    assert (gpu.agent.reward_scale, gpu.agent.alpha, gpu.agent.learn_alpha) == (20.0, 0.1, True)
    assert (gpu.env.yaw_torque_max, gpu.yaw_torque_ramp) == (4.0, (150, 400))
    assert gpu.env.for_evaluation().yaw_torque_max == 0.0
    off, _ = parse_args_and_config(
        train.TrainConfig,
        ["--config", str(toml), "--env.yaw-torque-max", "0", "--yaw-torque-ramp", "0,0"],
    )
    assert (off.env.yaw_torque_max, off.yaw_torque_ramp) == (0.0, (0, 0))
    old = config_to_dict(cpu)
    del old["agent"]["initial_log_std"]
    assert config_from_dict(train.TrainConfig, old, stored=True).agent.initial_log_std == 0.0


def test_observation_normalisation_follows_the_layout():
    """The networks' input scaling, part by part of the 37-d observation: velocities ×2, angular
    rates ×0.5, joint speeds ×0.1, joint angles centred on the standing pose."""
    from faultquad.envs import robot

    expected_scale = np.concatenate(
        [np.full(3, 2.0), np.ones(3), np.full(3, 0.5), np.ones(12), np.full(12, 0.1), np.ones(4)]
    )
    expected_offset = np.concatenate([np.zeros(9), robot.J_INIT, np.zeros(16)])
    np.testing.assert_array_equal(train.OBS_SCALE, expected_scale.astype(np.float32))
    np.testing.assert_array_equal(train.OBS_OFFSET, expected_offset.astype(np.float32))
    assert train.OBS_SCALE.dtype == train.OBS_OFFSET.dtype == np.float32


def test_every_config_field_has_help_text():
    """Every leaf option of the training CLIs has a --help line (nested configs are groups)."""
    from faultquad.agents.mb.train import MBTrainConfig
    from faultquad.agents.pearl.losses import AgentConfig
    from faultquad.envs.env import EnvConfig, RewardConfig

    for cls in (train.TrainConfig, MBTrainConfig, AgentConfig, EnvConfig, RewardConfig):
        instance = cls()
        for f in dataclasses.fields(cls):
            if not dataclasses.is_dataclass(getattr(instance, f.name)):
                assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help text"
