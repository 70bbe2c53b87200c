"""Tests for the run infrastructure of faultquad.training (config, rundir, metrics_log,
checkpoints, seeding, atomic_files): config CLI, run dir, metrics, checkpoints, kill-safety,
seeding."""

from __future__ import annotations

import csv
import gzip
import json
import logging
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.training.atomic_files import atomic_write_json
from faultquad.training.checkpoints import (
    _ABANDONED_READS,
    MANIFEST_NAME,
    CheckpointCorruptError,
    CheckpointError,
    CheckpointMismatchError,
    CheckpointStore,
    CheckpointWarning,
    is_reward_metric,
    latest_valid_checkpoint,
    restore_checkpoint,
)
from faultquad.training.config import (
    ConfigError,
    config_from_dict,
    config_to_argv,
    config_to_dict,
    parse_args_and_config,
    parse_config,
)
from faultquad.training.metrics_log import (
    PER_SEED_METRICS,
    MetricsLogger,
    ProgressTracker,
    format_progress,
    read_metrics,
    seed_mean_metrics,
)
from faultquad.training.rundir import LOCK_NAME, RunDir, RunLock, RunLockedError
from faultquad.training.seeding import host_rng, seed_everything

# ---------------------------------------------------------------------------------------------
# Config <-> CLI
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgentCfg:
    batch_size: int = field(default=256, metadata={"help": "minibatch size"})
    lr: float = field(default=3e-4, metadata={"help": "learning rate"})
    hidden: tuple[int, ...] = field(default=(300, 300, 300), metadata={"help": "layer widths"})
    activation: Literal["relu", "tanh"] = field(default="relu", metadata={"help": "nonlinearity"})
    layer_norm: bool = field(default=False, metadata={"help": "use LayerNorm"})
    target_entropy: float | None = field(default=None, metadata={"help": "None: -act_dim"})


@dataclass(frozen=True)
class Cfg:
    num_envs: int = field(default=64, metadata={"help": "parallel envs"})
    env_name: str = field(default="flat", metadata={"help": "terrain"})
    scales: tuple[float, float] = field(default=(1.0, 2.5), metadata={"help": "two scales"})
    mode: Literal["residual", "absolute", "joint"] = field(default="residual")
    max_steps: int | None = field(default=None, metadata={"help": "cap; none = unlimited"})
    deterministic: bool = field(default=True, metadata={"help": "100% reproducible"})
    agent: AgentCfg = field(default_factory=lambda: AgentCfg(batch_size=128))

    def __post_init__(self) -> None:
        if self.num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {self.num_envs}")


NON_DEFAULT = Cfg(
    num_envs=8,
    env_name="rough terrain",
    scales=(0.5, -3.0),
    mode="joint",
    max_steps=1000,
    deterministic=False,
    agent=AgentCfg(
        batch_size=32,
        lr=1e-3,
        hidden=(64, 32),
        activation="tanh",
        layer_norm=True,
        target_entropy=-6.0,
    ),
)


def _err(capsys: pytest.CaptureFixture[str], argv: list[str], **kw: object) -> str:
    with pytest.raises(SystemExit) as ei:
        parse_config(Cfg, argv, **kw)
    assert ei.value.code == 2
    return capsys.readouterr().err


def test_defaults_and_nested_default_factory() -> None:
    cfg = parse_config(Cfg, [])
    assert cfg == Cfg()
    assert cfg.agent.batch_size == 128  # parent's default instance, not AgentCfg()


def test_cli_round_trip_every_type() -> None:
    argv = config_to_argv(NON_DEFAULT)
    assert "--agent.batch-size=32" in argv and "--no-deterministic" in argv
    assert parse_config(Cfg, argv) == NON_DEFAULT
    explicit = [
        "--num-envs",
        "8",
        "--env-name",
        "rough terrain",
        "--scales",
        "0.5,-3",
        "--mode",
        "joint",
        "--max-steps",
        "1000",
        "--no-deterministic",
        "--agent.batch-size",
        "32",
        "--agent.lr",
        "1e-3",
        "--agent.hidden",
        "64,32",
        "--agent.activation",
        "tanh",
        "--agent.layer-norm",
        "--agent.target-entropy",
        "-6",
    ]
    cfg = parse_config(Cfg, explicit)
    assert cfg == NON_DEFAULT
    assert isinstance(cfg.scales, tuple) and isinstance(cfg.agent.hidden[0], int)
    assert parse_config(Cfg, ["--max-steps", "none", "--agent.hidden", ""]).agent.hidden == ()


def test_dict_round_trip_is_json() -> None:
    d = config_to_dict(NON_DEFAULT)
    assert config_from_dict(Cfg, json.loads(json.dumps(d))) == NON_DEFAULT
    assert d["agent"]["hidden"] == [64, 32]


def test_help_lists_every_field_with_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as ei:
        parse_config(Cfg, ["--help"], presets={"fast": {"num_envs": 4}})
    assert ei.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for flag, default in [
        ("--num-envs", "64"),
        ("--env-name", "flat"),
        ("--scales", "1.0,2.5"),
        ("--mode", "residual"),
        ("--max-steps", "none"),
        ("--deterministic", "true"),
        ("--agent.batch-size", "128"),
        ("--agent.lr", "0.0003"),
        ("--agent.hidden", "300,300,300"),
        ("--agent.activation", "relu"),
        ("--agent.layer-norm", "false"),
        ("--agent.target-entropy", "none"),
    ]:
        assert flag in out
        assert f"(default: {default})" in out, flag
    assert "minibatch size" in out and "100% reproducible" in out
    assert "--config" in out and "--preset" in out and "fast" in out


def test_precedence_preset_file_flags(tmp_path: Path) -> None:
    presets = {"small": {"num_envs": 4, "env_name": "p", "agent.lr": 0.1, "agent": {"hidden": [8]}}}
    toml = tmp_path / "c.toml"
    toml.write_text('env_name = "file"\n[agent]\nlr = 0.2\nbatch_size = 16\n')
    jsn = tmp_path / "c.json"
    jsn.write_text(json.dumps({"env_name": "file", "agent.lr": 0.2, "agent": {"batch_size": 16}}))
    for f in (toml, jsn):
        argv = ["--preset", "small", "--config", str(f), "--agent.batch-size", "2"]
        cfg = parse_config(Cfg, argv, presets)
        assert cfg.num_envs == 4  # preset only
        assert cfg.agent.hidden == (8,)  # preset only
        assert cfg.env_name == "file"  # file beats preset
        assert cfg.agent.lr == 0.2  # file beats preset
        assert cfg.agent.batch_size == 2  # flag beats file
        assert cfg.mode == "residual"  # default


def test_saved_config_reloads_as_config_file(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    atomic_write_json(path, config_to_dict(NON_DEFAULT))
    assert parse_config(Cfg, ["--config", str(path)]) == NON_DEFAULT


@dataclass(frozen=True)
class LaterCfg:
    old: int = field(default=1, metadata={"help": "a field older configs have"})
    later: float = field(default=2.0, metadata={"help": "added later", "stored_default": 0.0})


@dataclass(frozen=True)
class OuterCfg:
    name: str = field(default="x", metadata={"help": "a name"})
    inner: LaterCfg = field(default_factory=LaterCfg)


def test_stored_configs_take_the_stored_default_of_later_fields(tmp_path: Path) -> None:
    # a user's config file (or no file) gets today's default; a stored config lacking the key,
    # even lacking its whole section, means what it meant before the field existed
    assert config_from_dict(OuterCfg, {"inner": {"old": 3}}).inner.later == 2.0
    assert config_from_dict(OuterCfg, {"inner": {"old": 3}}, stored=True).inner == LaterCfg(
        old=3, later=0.0
    )
    assert config_from_dict(OuterCfg, {}, stored=True).inner.later == 0.0
    stated = {"inner": {"later": 5.0}}
    assert config_from_dict(OuterCfg, stated, stored=True).inner.later == 5.0
    assert parse_config(OuterCfg, []).inner.later == 2.0
    # RunDir.load_config reads config.json as stored
    run_dir = RunDir(tmp_path, "old")
    atomic_write_json(run_dir.config_path, {"name": "y", "inner": {"old": 4}})
    loaded = RunDir(tmp_path, "old", resume=True).load_config(OuterCfg)
    assert loaded == OuterCfg(name="y", inner=LaterCfg(old=4, later=0.0))


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["--num-envs", "abc"], ["--num-envs", "int", "'abc'"]),
        (["--num-envs", "0"], ["num_envs must be positive"]),
        (["--mode", "fast"], ["--mode", "'residual'", "'joint'", "'fast'"]),
        (["--scales", "1,2,3"], ["--scales", "exactly 2"]),
        (["--agent.hidden", "3,x"], ["--agent.hidden", "int"]),
        (["--num-env", "3"], ["unrecognized", "--num-env"]),  # no silent abbreviations
        (["--agent.batch_size", "3"], ["unrecognized"]),
    ],
)
def test_bad_flags_name_the_flag(
    capsys: pytest.CaptureFixture[str], argv: list[str], needles: list[str]
) -> None:
    err = _err(capsys, argv)
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize(
    ("content", "needles"),
    [
        ({"agent": {"batchsize": 3}}, ["agent.batchsize", "batch_size", "lr", "hidden"]),
        ({"num_env": 3}, ["'num_env'", "num_envs", "env_name"]),
        ({"num_envs": "64"}, ["num_envs", "'64'", "int", "str"]),
        ({"num_envs": True}, ["num_envs", "True", "int"]),
        ({"num_envs": 3.0}, ["num_envs", "3.0", "int"]),
        ({"agent": {"hidden": [1, "a"]}}, ["agent.hidden[1]", "'a'"]),
        ({"mode": "fast"}, ["mode", "'fast'", "'residual'"]),
        ({"agent": 3}, ["agent", "section"]),
        ({"deterministic": "yes"}, ["deterministic", "bool"]),
    ],
)
def test_bad_config_file_names_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: dict, needles: list[str]
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    err = _err(capsys, ["--config", str(path)])
    assert "bad.json" in err
    for n in needles:
        assert n in err, (n, err)
    with pytest.raises(ConfigError):
        config_from_dict(Cfg, content)


def test_bad_config_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.yaml").write_text("a: 1")
    assert ".json or .toml" in _err(capsys, ["--config", str(tmp_path / "x.yaml")])
    (tmp_path / "x.toml").write_text("num_envs = = 3")
    assert "not valid TOML" in _err(capsys, ["--config", str(tmp_path / "x.toml")])
    assert "cannot read" in _err(capsys, ["--config", str(tmp_path / "missing.json")])


def test_bad_preset_is_a_programming_error() -> None:
    with pytest.raises(ConfigError, match="preset 'p'.*num_envz"):
        parse_config(Cfg, [], {"p": {"num_envz": 1}})


def test_extra_parser_arguments_come_back(tmp_path: Path) -> None:
    import argparse

    parser = argparse.ArgumentParser(allow_abbrev=False)
    parser.add_argument("--resume", action="store_true")
    cfg, ns = parse_args_and_config(Cfg, ["--resume", "--num-envs", "2"], parser=parser)
    assert ns.resume and cfg.num_envs == 2
    assert not any(k.startswith("cfg:") for k in vars(ns))


def test_unsupported_field_type_rejected_at_build() -> None:
    @dataclass(frozen=True)
    class Bad:
        xs: list[int] = field(default_factory=list)

    with pytest.raises(TypeError, match="xs"):
        parse_config(Bad, [])


# ---------------------------------------------------------------------------------------------
# Run directory, metrics, progress
# ---------------------------------------------------------------------------------------------


def test_run_dir_refuses_clobber_and_resume_rules(tmp_path: Path) -> None:
    rd = RunDir(tmp_path, "exp1")
    rd.write_config(NON_DEFAULT)
    assert json.loads(rd.config_path.read_text()) == config_to_dict(NON_DEFAULT)
    with pytest.raises(FileExistsError, match="exp1.*--resume"):
        RunDir(tmp_path, "exp1")
    assert rd.config_path.read_text()  # untouched
    again = RunDir(tmp_path, "exp1", resume=True)
    assert again.load_config(Cfg) == NON_DEFAULT
    again.write_config(NON_DEFAULT)  # same config: fine
    with pytest.raises(ConfigError, match="num_envs: 8 -> 9"):
        again.write_config(Cfg(num_envs=9, agent=NON_DEFAULT.agent))
    with pytest.raises(FileNotFoundError, match="cannot resume"):
        RunDir(tmp_path, "never-started", resume=True)
    for bad in ("../x", "a/b", ".hidden", ""):
        with pytest.raises(ValueError, match="invalid run name"):
            RunDir(tmp_path, bad)
    (tmp_path / "empty").mkdir()
    RunDir(tmp_path, "empty")  # an existing empty dir is fine
    assert not list(tmp_path.glob("**/.*tmp*"))


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_metrics_jsonl_csv_tensorboard(tmp_path: Path) -> None:
    with MetricsLogger(tmp_path) as log:
        log.log(1, {"loss": 0.5, "ret": np.float32(2.0)})
        log.log(2, {"loss": jnp.asarray(0.25), "ret": 3})
        log.log(3, {"loss": 0.125, "ret": 4.0, "alpha": 0.1})  # new key
        with pytest.raises(TypeError, match="'bad'"):
            log.log(4, {"bad": np.ones(3)})
    recs = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3]
    assert recs[1]["loss"] == 0.25 and recs[2]["alpha"] == 0.1
    rows = _read_csv(tmp_path / "metrics.csv")
    assert list(rows[0]) == ["step", "time", "loss", "ret", "alpha"]
    assert [r["alpha"] for r in rows] == ["", "", "0.1"]
    assert [float(r["loss"]) for r in rows] == [0.5, 0.25, 0.125]

    ev = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert len(ev) == 1
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader

    scalars = [
        (e.step, v.tag, v.simple_value)
        for e in LegacyEventFileLoader(str(ev[0])).Load()
        for v in e.summary.value
    ]
    assert (3, "alpha", pytest.approx(0.1)) in scalars and (1, "loss", 0.5) in scalars


def test_metrics_resume_truncates_and_repairs(tmp_path: Path) -> None:
    with MetricsLogger(tmp_path, tensorboard=False) as log:
        for s in range(1, 6):
            log.log(s, {"x": float(s)})
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"step": 6, "x"')  # torn write from a kill
    with (
        pytest.warns(RuntimeWarning, match="incomplete last line"),
        MetricsLogger(tmp_path, tensorboard=False, truncate_after=3) as log,
    ):
        log.log(4, {"x": 40.0})
    recs = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["x"]) for r in recs] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]
    assert [r["x"] for r in _read_csv(tmp_path / "metrics.csv")] == ["1.0", "2.0", "3.0", "40.0"]


def test_read_metrics_reads_plain_and_gzipped_logs_and_skips_a_torn_last_line(
    tmp_path: Path,
) -> None:
    with MetricsLogger(tmp_path / "run", tensorboard=False) as log:
        for s in range(1, 4):
            log.log(s, {"x": float(s)})
    plain = tmp_path / "run" / "metrics.jsonl"
    assert [r["x"] for r in read_metrics(tmp_path / "run")] == [1.0, 2.0, 3.0]
    stored = tmp_path / "stored"
    stored.mkdir()
    (stored / "metrics.jsonl.gz").write_bytes(gzip.compress(plain.read_bytes()))
    assert read_metrics(stored) == read_metrics(plain) == read_metrics(stored / "metrics.jsonl.gz")
    with open(plain, "a") as fh:
        fh.write('{"step": 4, "x"')  # a live run's record half written
    assert [r["step"] for r in read_metrics(plain)] == [1, 2, 3]
    plain.write_text('{"step": 1}\n{"step": 2\n{"step": 3}\n')
    with pytest.raises(ValueError, match="line 2 is not valid JSON"):
        read_metrics(plain)
    with pytest.raises(FileNotFoundError, match="metrics.jsonl.gz"):
        read_metrics(tmp_path)


def test_seed_mean_metrics_means_and_per_seed_keys() -> None:
    """Each metric's NaN-ignoring mean over the seeds; the per-seed metrics also per seed, the
    others (and a metric with more axes than the seeds') not; one seed adds no per-seed keys."""
    assert {"episode_return", "fall_rate", "alpha"} <= set(PER_SEED_METRICS)
    out = seed_mean_metrics({
        "episode_return": np.array([1.0, 3.0]), "fall_rate": np.array([0.5, np.nan]),
        "alpha": np.array([0.1, 0.3]), "loss/critic": np.array([2.0, 4.0]),
        "policy/action_abs": np.ones((2, 3)),
    })  # fmt: skip
    assert out["episode_return"] == 2.0 and out["fall_rate"] == 0.5
    assert out["alpha"] == pytest.approx(0.2) and out["loss/critic"] == 3.0
    assert (out["episode_return/seed0"], out["episode_return/seed1"]) == (1.0, 3.0)
    assert out["fall_rate/seed0"] == 0.5 and np.isnan(out["fall_rate/seed1"])
    assert (out["alpha/seed0"], out["alpha/seed1"]) == (0.1, 0.3)
    assert "loss/critic/seed0" not in out and "policy/action_abs/seed0" not in out
    one = seed_mean_metrics({"episode_return": np.array(5.0), "alpha": np.array(0.1)})
    assert one == {"episode_return": 5.0, "alpha": pytest.approx(0.1)}


def test_tensorboard_drops_the_events_after_a_resumed_checkpoint(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with MetricsLogger(tmp_path) as log:
        for s in range(1, 6):
            log.log(s, {"x": float(s)})
    time.sleep(1.1)  # event files are ordered by their names' second-resolution time
    with MetricsLogger(tmp_path, truncate_after=3) as log:
        assert log.last_record is not None and log.last_record["step"] == 3
        log.log(4, {"x": 40.0})
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("x")] == [(1, 1), (2, 2), (3, 3), (4, 40)]


def test_progress_line() -> None:
    line = format_progress(
        12_000, 1_000_000, steps_per_s=3456.0, elapsed_s=62,
        metrics={"ret": 12.345, "q_loss": 0.0123},
    )  # fmt: skip
    assert line.startswith("step 12,000/1,000,000 (1.2%)")
    assert "3456 it/s" in line and "ret 12.35" in line and "q_loss 0.0123" in line
    assert "sps" not in line  # iterations/s and env steps/s are named apart
    assert "elapsed 00:01:02" in line and "eta 00:04:46" in line
    tr = ProgressTracker(100, start_step=50)
    time.sleep(0.01)
    assert "eta" in tr.line(60, {"ret": 1.0})


def test_progress_eta_comes_from_the_limit_that_ends_the_run() -> None:
    """Under a wall-clock limit the ETA is the time left, not the iteration cap's (a 5-minute
    run with iterations=100000 showed 'eta 08:00:41')."""
    tr = ProgressTracker(100_000, start_step=0, time_left_s=300.0)
    time.sleep(0.02)
    eta = tr.line(1).rsplit("eta ", 1)[1]  # the cap would take 100,000 x 0.02 s
    assert eta in ("00:04:59", "00:05:00")
    few = ProgressTracker(20, start_step=0, time_left_s=3_600.0)  # the cap ends it first
    time.sleep(0.02)
    h, m, _ = few.line(10).rsplit("eta ", 1)[1].split(":")
    assert (h, m) == ("00", "00")


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------


class OptState(NamedTuple):
    count: jax.Array
    mu: dict


def _state(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((7, 5)).astype(np.float32)
    w[0, 0], w[0, 1], w[0, 2] = np.nan, -0.0, np.inf
    return {
        "params": {"w": jnp.asarray(w), "b": jnp.zeros(5, jnp.bfloat16)},
        "opt": OptState(jnp.int32(2**31 - 1), {"w": jnp.asarray(w * 2)}),
        "buffer": {
            "obs": jnp.asarray(rng.integers(-(2**31), 2**31 - 1, (11, 3), dtype=np.int32)),
            "size": np.int32(11),
            "empty": np.zeros((0, 4), np.float32),
        },
        "key_data": jax.random.key_data(jax.random.key(seed + 7)),  # uint32[2]
        "key": jax.random.split(jax.random.key(seed), 3),  # typed keys
        "iteration": 3,
        "lr_scale": 0.5,
    }


def _assert_bit_equal(a: object, b: object) -> None:
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        assert type(x) is type(y)
        if isinstance(x, int | float):
            assert x == y
            continue
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            assert str(jax.random.key_impl(x)) == str(jax.random.key_impl(y))
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_checkpoint_round_trip_bit_exact(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path / "ck", max_to_keep=2)
    assert store.restore_latest(_state()) is None
    for step in (10, 20, 30):
        store.save(step, _state(step), {"step": step, "note": "ok"})
    assert store.steps() == [20, 30]  # max_to_keep
    step, tree, extra = store.restore_latest(_state())
    assert step == 30 and extra == {"step": 30, "note": "ok"}
    _assert_bit_equal(tree, _state(30))
    tree20, extra20 = restore_checkpoint(tmp_path / "ck", 20, _state())
    _assert_bit_equal(tree20, _state(20))
    # abstract targets work too
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.Array) else x,
        _state(),
    )
    t2, _ = store.restore(30, abstract)
    _assert_bit_equal(t2["params"]["w"], _state(30)["params"]["w"])
    with pytest.raises(CheckpointError, match="valid checkpoint at step 30"):
        store.save(25, _state(), {})
    assert latest_valid_checkpoint(tmp_path / "ck") == 30


def test_checkpoint_target_mismatch_is_clear(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path, max_to_keep=None)
    store.save(1, _state(), {})
    bad_shape = _state()
    bad_shape["params"]["w"] = jnp.zeros((7, 6), jnp.float32)
    want = r"\['params'\]\['w'\].*\(7, 5\).*\(7, 6\)"
    with pytest.raises(CheckpointMismatchError, match=want):
        store.restore_latest(bad_shape)
    bad_dtype = _state()
    bad_dtype["buffer"]["size"] = np.int64(11)
    with pytest.raises(CheckpointMismatchError, match="size.*int32.*int64"):
        store.restore(1, bad_dtype)
    extra_leaf = {**_state(), "new": jnp.zeros(2)}
    with pytest.raises(CheckpointMismatchError, match=r"missing in checkpoint: \['new'\]"):
        store.restore(1, extra_leaf)
    fewer = _state()
    del fewer["lr_scale"]
    with pytest.raises(CheckpointMismatchError, match="not in target: \\['lr_scale'\\]"):
        store.restore(1, fewer)


def test_a_leaf_the_checkpoint_lacks_restores_as_zeros_only_where_allowed(tmp_path: Path) -> None:
    """A run stored before a reward term existed lacks that term's episode-sum leaf: with
    ``fill_missing`` naming such leaves it restores (the new leaf zero, every other leaf bit for
    bit); any other missing leaf, or no ``fill_missing``, stays a mismatch."""
    store = CheckpointStore(tmp_path, max_to_keep=None)
    store.save(1, _state(1), {})
    newer = {**_state(), "env": {"metrics": {"reward/new_term": jnp.ones(3, jnp.float32)}}}
    assert is_reward_metric("['env']['metrics']['reward/new_term']")
    assert is_reward_metric(".env_state.metrics['reward/heading_abs']")  # the trainers' form
    assert not is_reward_metric("['env']['metrics']['episode_length']")
    tree, _ = store.restore(1, newer, is_reward_metric)
    np.testing.assert_array_equal(tree["env"]["metrics"]["reward/new_term"], np.zeros(3))
    assert tree["env"]["metrics"]["reward/new_term"].dtype == jnp.float32
    _assert_bit_equal({k: v for k, v in tree.items() if k != "env"}, _state(1))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), newer["env"])
    step, tree2, _ = store.restore_latest({**_state(), "env": abstract}, is_reward_metric)
    assert step == 1
    np.testing.assert_array_equal(tree2["env"]["metrics"]["reward/new_term"], np.zeros(3))
    with pytest.raises(CheckpointMismatchError, match=r"missing in checkpoint: \['env'\]"):
        store.restore(1, newer)
    other = {**_state(), "env": {"metrics": {"episode_length": jnp.ones(3)}}}
    with pytest.raises(CheckpointMismatchError, match="missing in checkpoint"):
        store.restore(1, other, is_reward_metric)


def _data_files(step_dir: Path) -> list[Path]:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file()]
    return sorted(files, key=lambda p: p.stat().st_size, reverse=True)


def _flip(p: Path) -> None:
    b = bytearray(p.read_bytes())
    mid = len(b) // 2
    b[mid : mid + 4] = bytes(x ^ 0xFF for x in b[mid : mid + 4])
    p.write_bytes(bytes(b))


CORRUPTIONS = {
    "flip_data_bytes": lambda d: _flip(_data_files(d)[0]),
    "truncate_data_file": lambda d: os.truncate(p := _data_files(d)[0], p.stat().st_size // 2),
    "delete_data_file": lambda d: _data_files(d)[0].unlink(),
    "delete_orbax_metadata": lambda d: (d / "state" / "_METADATA").unlink(),
    "remove_manifest": lambda d: (d / MANIFEST_NAME).unlink(),
    "truncate_manifest": lambda d: os.truncate(d / MANIFEST_NAME, 50),
    "edit_manifest_checksum": lambda d: (d / MANIFEST_NAME).write_text(
        (d / MANIFEST_NAME).read_text().replace('"sha256": "', '"sha256": "0', 1)
    ),
    "edit_extra": lambda d: next((d / "extra").glob("metadata")).write_text('{"step": 999}'),
}


@pytest.mark.parametrize("how", sorted(CORRUPTIONS))
def test_corrupt_checkpoint_refused_and_falls_back(tmp_path: Path, how: str) -> None:
    store = CheckpointStore(tmp_path, max_to_keep=3)
    big = {"w": jnp.arange(20_000, dtype=jnp.float32), "k": jax.random.key_data(jax.random.key(1))}
    store.save(1, big, {"step": 1})
    store.save(2, jax.tree_util.tree_map(lambda x: x + 1, big), {"step": 2})
    CORRUPTIONS[how](tmp_path / "2")
    with pytest.raises(CheckpointCorruptError, match="step 2"):
        store.verify(2)
    store.verify(1)
    with pytest.raises(CheckpointCorruptError):
        store.restore(2, big)
    with pytest.warns(CheckpointWarning, match="SKIPPED 1.*using step 1.*step 2"):
        step, tree, extra = store.restore_latest(big)
    assert step == 1 and extra == {"step": 1}
    _assert_bit_equal(tree, big)
    # continuing from step 1 and saving step 2 again moves the bad one aside, loudly
    with pytest.warns(CheckpointWarning, match="moved invalid checkpoint step 2"):
        store.save(2, big, {"step": 2})
    assert store.restore_latest(big)[0] == 2
    assert len(list((tmp_path / "quarantine").iterdir())) == 1


def test_all_corrupt_raises_instead_of_starting_fresh(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path)
    store.save(5, {"a": jnp.ones(3)}, {})
    (tmp_path / "5" / MANIFEST_NAME).unlink()
    with pytest.raises(CheckpointCorruptError, match="no checkpoint.*verifies"):
        store.restore_latest({"a": jnp.ones(3)})
    with pytest.warns(CheckpointWarning):
        assert latest_valid_checkpoint(tmp_path) is None


def test_interrupted_save_keeps_previous(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Crash after Orbax finalised but before the manifest; with max_to_keep=1."""
    store = CheckpointStore(tmp_path, max_to_keep=1)
    store.save(1, {"a": jnp.ones(3)}, {"s": 1})

    def boom(*_: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(store, "_write_manifest", boom)
    with pytest.raises(KeyboardInterrupt):
        store.save(2, {"a": jnp.full(3, 2.0)}, {"s": 2})
    assert store.steps() == [1, 2]
    with pytest.warns(CheckpointWarning, match="step 2: no manifest"):
        step, tree, extra = CheckpointStore(tmp_path).restore_latest({"a": jnp.ones(3)})
    assert step == 1 and extra == {"s": 1} and float(tree["a"][0]) == 1.0


def test_truncated_checkpoint_fallback_is_one_warning_not_asyncio_noise(tmp_path: Path) -> None:
    """A damaged data file makes tensorstore call into Orbax's closed event loop once per
    pending read; those unraisable 'Event loop is closed' errors are not printed."""
    code = textwrap.dedent(
        f"""
        import numpy as np
        from faultquad.training.checkpoints import CheckpointStore
        rng = np.random.default_rng(0)
        tree = lambda s: {{f"a{{i}}": rng.random(1000 + i, np.float32) for i in range(300)}}
        store = CheckpointStore({str(tmp_path)!r})
        store.save(1, tree(1))
        store.save(2, tree(2))
        data = max((p for p in store.path.joinpath("2", "state").rglob("*") if p.is_file()),
                   key=lambda p: p.stat().st_size)
        data.write_bytes(data.read_bytes()[: data.stat().st_size // 3])
        print("restored", store.restore_latest(tree(0))[0])
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "restored 1" in r.stdout, r.stderr
    lines = r.stderr.strip().splitlines()  # (-c code: no source line under the warning)
    assert len(lines) == 1, r.stderr
    assert "CheckpointWarning: SKIPPED 1 corrupt/incomplete checkpoint(s)" in lines[0]


def test_abandoned_read_filter_takes_both_asyncio_reports(tmp_path: Path) -> None:
    """Under load asyncio reports an abandoned read of a damaged checkpoint as "Future
    exception was never retrieved" instead of "Task ..."; both are dropped for our stores'
    paths, any other asyncio record passes."""
    CheckpointStore(tmp_path)  # registers its path
    exc = ValueError(f'OUT_OF_RANGE: Error reading "000146/0" at local file "{tmp_path}/2/state/"')
    other = ValueError('OUT_OF_RANGE: Error reading "0" at local file "/elsewhere/2/state/"')

    def record(msg: str, e: Exception) -> logging.LogRecord:
        return logging.LogRecord(
            "asyncio", logging.ERROR, __file__, 1, msg + "\nfuture: <Future finished>", None,
            (type(e), e, None),
        )  # fmt: skip

    flt = _ABANDONED_READS
    assert not flt.filter(record("Future exception was never retrieved", exc))
    assert not flt.filter(record("Task exception was never retrieved", exc))
    assert flt.filter(record("Future exception was never retrieved", other))
    assert flt.filter(record("Unclosed client session", exc))


def test_bad_save_inputs(tmp_path: Path) -> None:
    store = CheckpointStore(tmp_path)
    with pytest.raises(TypeError, match="JSON"):
        store.save(1, {"a": jnp.ones(1)}, {"x": object()})
    with pytest.raises(ValueError, match="non-negative"):
        store.save(-1, {"a": jnp.ones(1)}, {})
    with pytest.raises(TypeError, match=r"\['name'\]"):
        store.save(1, {"name": np.asarray("abc")}, {})
    assert store.steps() == []
    with pytest.raises(ValueError, match="max_to_keep"):
        CheckpointStore(tmp_path, max_to_keep=0)


SAVER = textwrap.dedent(
    """
    import sys, warnings
    import numpy as np, jax, jax.numpy as jnp
    from faultquad.training.checkpoints import CheckpointStore

    def tree(step):
        i = np.arange(300_000, dtype=np.uint32)
        return {
            "w": jnp.asarray((np.arange(100_000, dtype=np.float32) + step) * 0.5),
            "buf": jnp.asarray(i * np.uint32(2654435761) + np.uint32(step)),
            "key": jax.random.fold_in(jax.random.key(0), step),
            "count": jnp.int32(step),
        }

    if __name__ == "__main__":
        warnings.simplefilter("ignore")
        store = CheckpointStore(sys.argv[1], max_to_keep=2)
        r = store.restore_latest(tree(0))
        step = r[0] + 1 if r else 1
        print("start", step, flush=True)
        while True:
            store.save(step, tree(step), {"step": step})
            print("saved", step, flush=True)
            step += 1
    """
)


@pytest.mark.slow
def test_sigkill_at_random_moments_leaves_valid_checkpoint(tmp_path: Path) -> None:
    script = tmp_path / "saver.py"
    script.write_text(SAVER)
    ns: dict = {}
    exec(compile(SAVER.replace('if __name__ == "__main__":', "if False:"), "saver", "exec"), ns)
    ckdir = tmp_path / "ck"
    rng = random.Random()
    seed = rng.randrange(2**32)
    rng.seed(seed)
    last_saved, starts = 0, []
    for trial in range(3):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(ckdir)],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            start = proc.stdout.readline().split()
            assert start and start[0] == "start", start
            starts.append(int(start[1]))
            assert int(start[1]) >= last_saved + 1  # resumed from at least the last confirmed
            line = proc.stdout.readline()  # wait for one completed save
            assert line.startswith("saved"), line
            delay = rng.uniform(0.0, 0.4)
            time.sleep(delay)
            os.kill(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        saved = [int(x.split()[1]) for x in (line + out).splitlines() if x.startswith("saved")]
        last_saved = max(saved)
        store = CheckpointStore(ckdir, max_to_keep=2)
        with __import__("warnings").catch_warnings():
            __import__("warnings").simplefilter("ignore", CheckpointWarning)
            step, tree, extra = store.restore_latest(ns["tree"](0))
        msg = f"seed={seed} trial={trial} delay={delay:.3f} saved={saved} steps={store.steps()}"
        assert step >= last_saved, msg  # the last confirmed save survived the kill
        assert extra == {"step": step}, msg
        _assert_bit_equal(tree, ns["tree"](step))
    assert len(starts) == 3


# ---------------------------------------------------------------------------------------------
# Run lock
# ---------------------------------------------------------------------------------------------

LOCK_HOLDER = (
    "import sys; from faultquad.training.rundir import RunLock; RunLock(sys.argv[1]).acquire(); "
)
LOCK_HOLDER += "print('locked', flush=True); sys.stdin.read()"


def test_run_lock_one_writer_and_a_dead_holder_taken_over(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", LOCK_HOLDER, str(tmp_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        host = __import__("socket").gethostname()
        with pytest.raises(RunLockedError, match=f"in use by process {proc.pid} on host"):
            RunLock(tmp_path).acquire()
        assert host in json.loads((tmp_path / LOCK_NAME).read_text())["host"]
        os.kill(proc.pid, signal.SIGKILL)  # dies holding it: its record stays behind
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with pytest.warns(RuntimeWarning, match=f"left by process {proc.pid} .* no longer runs"):
        lock = RunLock(tmp_path).acquire()
    assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    with pytest.raises(RunLockedError, match=f"process {os.getpid()}"):
        RunLock(tmp_path).acquire()  # one writer, also within a process
    lock.release()
    assert (tmp_path / LOCK_NAME).read_text() == ""
    with RunLock(tmp_path):  # released: free again, without a warning
        pass


# ---------------------------------------------------------------------------------------------
# Seeding
# ---------------------------------------------------------------------------------------------


def test_seed_everything() -> None:
    k1, k2 = seed_everything(3), seed_everything(3)
    assert np.array_equal(jax.random.key_data(k1), jax.random.key_data(k2))
    a = jax.random.normal(k1, (4,))
    assert not np.array_equal(a, jax.random.normal(seed_everything(4), (4,)))
    assert np.array_equal(host_rng(3).random(3), host_rng(3).random(3))
    assert not np.array_equal(host_rng(3).random(3), host_rng(3, 1).random(3))
    for bad in (-1, 2**32, 1.5, True, "1"):
        with pytest.raises(ValueError, match="seed"):
            seed_everything(bad)  # type: ignore[arg-type]
