"""The PEARL/SAC trainer (Ref+MetaRL and its ablations) behind ``python -m faultquad.train``.

Entry points: :class:`TrainConfig` (exactly what the CLI accepts), :class:`Trainer` (the jitted
iteration, vmapped over seeds) and :func:`train`; the CLI's ``main`` is :mod:`faultquad.train`.
The iteration, the collection modes and the multi-device layout are described in
docs/architecture.md ("Training").
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import PartitionSpec as P

from faultquad.agents.pearl import losses
from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.replay import (
    ReplayBuffer,
    Transition,
    Window,
    empty_transitions,
    replay_init,
    replay_insert,
    replay_sample,
    sample_recent_context,
    sample_window_context,
    transition_to_context,
    windows_init,
)
from faultquad.common import fields
from faultquad.envs import actions, faults, layout
from faultquad.envs import env as fq_env
from faultquad.training import distributed, loop
from faultquad.training.checkpoints import restore_run_checkpoint
from faultquad.training.config import config_from_dict, config_to_dict
from faultquad.training.metrics_log import seed_mean_metrics
from faultquad.training.seeding import check_seed

Method = Literal["ref_metarl", "ref_sac", "noref_sac", "noref_metarl"]
Collection = Literal["explore", "episode", "iteration"]
COLLECTIONS: tuple[str, ...] = ("explore", "episode", "iteration")
METHODS: tuple[str, ...] = ("ref_metarl", "ref_sac", "noref_sac", "noref_metarl")


# Tuned for this env (per-step rewards of order 0.5): a larger reward scale than PEARL's 5 keeps
# the critic loss from being swamped by the KL term (which otherwise collapses q(z|c) onto the
# prior), and a learnt entropy weight (SAC's automatic temperature, target -12 nats) lets the
# 12-d residual's exploration noise shrink instead of toppling the robot. For the CPU-sized
# default run (~1,000 gradient steps of actor updates) also a small initial exploration noise
# and a strong pull of the residual's mean towards zero, i.e. towards the generator
# (docs/training.md, "The CPU default run"); experiments/configs/gpu_ref_metarl.toml sets
# PEARL's values back for the GPU runs.
DEFAULT_AGENT = losses.AgentConfig(
    reward_scale=20.0, alpha=0.1, learn_alpha=True, initial_log_std=-1.5, policy_mean_reg=10.0
)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (the CLI accepts exactly these fields)."""

    method: Method = field(
        default="ref_metarl", metadata={"help": "method preset: " + ", ".join(METHODS)}
    )
    seed: int = field(default=0, metadata={"help": "the one seed that determines the run"})
    num_seeds: int = field(
        default=1, metadata={"help": "seeds trained side by side in one program (vmapped)"}
    )
    num_envs: int = field(default=128, metadata={"help": "parallel environments per seed"})
    train_locks: str = field(
        default="train", metadata={"help": "fault spec of the training tasks (faults.py syntax)"}
    )
    lock_angle_spread: float = field(
        default=0.0,
        metadata={
            "help": "training only: each episode's lock angles moved by U(-spread, spread) rad "
            "around the fault's (clipped to the joint range); 0: the fault's angles"
        },
    )
    yaw_torque_ramp: tuple[int, int] = field(
        default=(0, 0),
        metadata={
            "help": "training only: START,END iterations over which the bounds of the "
            "episodes' pushes (env.yaw_torque_max, env.lateral_force_max) grow linearly from 0 "
            "to full (0 before START); 0,0: full from the first iteration"
        },
    )
    policy_mean_reg_release: tuple[int, int] = field(
        default=(0, 0),
        metadata={
            "help": "START,END iterations over which the actor's policy-mean regulariser falls "
            "log-linearly from agent.policy_mean_reg to policy_mean_reg_final (the first "
            "before START, the second from END; a step at START when START == END); 0,0: "
            "agent.policy_mean_reg throughout"
        },
    )
    policy_mean_reg_final: float = field(
        default=1e-3,
        metadata={
            "help": "policy_mean_reg_release: the regulariser's weight from END on (> 0; "
            "PEARL's 1e-3)"
        },
    )
    iterations: int = field(default=80, metadata={"help": "training iterations"})
    env_steps_per_iteration: int = field(
        default=25, metadata={"help": "control steps per env collected per iteration"}
    )
    grad_steps_per_iteration: int = field(
        default=25, metadata={"help": "gradient steps per iteration (sets update-to-data ratio)"}
    )
    warmup_iterations: int = field(
        default=2,
        metadata={"help": "first iterations collect with uniform random actions, no updates"},
    )
    critic_warmup_iterations: int = field(
        default=40,
        metadata={
            "help": "iterations after the warm-up in which the critic, value and encoder learn "
            "but the actor and entropy weight stay fixed (critic burn-in of residual RL)"
        },
    )
    replay_capacity: int = field(default=50_000, metadata={"help": "transitions kept per task"})
    collection: Collection = field(
        default="explore",
        metadata={
            "help": "how z is chosen while collecting and where the encoder's context comes from: "
            "explore (each episode: prior z for explore_steps, then the posterior of the env's "
            "own first explore_steps transitions, held; contexts = those windows), episode (z "
            "drawn at reset from the prior or the task posterior, held; contexts from the "
            "task's recent transitions), iteration (z redrawn every iteration; recent contexts)",
            fields.STORED_DEFAULT: "iteration",  # runs stored before the other modes existed
        },
    )
    explore_steps: int = field(
        default=50,
        metadata={
            "help": "collection=explore: control steps of every episode collected with a prior "
            "z, whose transitions form the encoder's context (the test exploration length)"
        },
    )
    context_windows: int = field(
        default=64,
        metadata={"help": "collection=explore: newest context windows kept per task"},
    )
    context_window: int = field(
        default=0,
        metadata={
            "help": "collection=episode|iteration: S_c draws contexts from each task's newest N "
            "transitions (0: one iteration's worth)"
        },
    )
    collect_prior_fraction: float = field(
        default=0.5,
        metadata={
            "help": "collection=episode|iteration: fraction of envs collecting with z from the "
            "prior"
        },
    )
    meta_batch: int = field(
        default=0, metadata={"help": "tasks per gradient step (0: all training tasks)"}
    )
    checkpoint_every: int = field(default=10, metadata={"help": "iterations between checkpoints"})
    keep_checkpoints: int = field(default=2, metadata={"help": "checkpoints kept on disk"})
    run_root: str = field(default="runs", metadata={"help": "directory holding run directories"})
    name: str = field(default="", metadata={"help": "run name (default: <method>-s<seed>-<time>)"})
    tensorboard: bool = field(default=True, metadata={"help": "also write TensorBoard events"})
    num_devices: int = field(
        default=1,
        metadata={
            "help": "devices the run is sharded over (1-D mesh; 0: all devices); num_envs, "
            "replay_capacity and agent.batch_size must be multiples of it"
        },
    )
    time_limit_s: float = field(
        default=0.0,
        metadata={"help": "checkpoint and stop once this wall time (s) has passed; 0: no limit"},
    )
    env: fq_env.EnvConfig = field(default_factory=fq_env.EnvConfig)
    agent: losses.AgentConfig = field(default_factory=lambda: DEFAULT_AGENT)

    def __post_init__(self) -> None:
        positive = (
            "num_seeds", "num_envs", "iterations", "env_steps_per_iteration", "checkpoint_every",
            "keep_checkpoints", "replay_capacity",
        )  # fmt: skip
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "grad_steps_per_iteration",
            "warmup_iterations",
            "critic_warmup_iterations",
            "context_window",
            "meta_batch",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.lock_angle_spread >= 0.0:
            raise ValueError(
                f"TrainConfig.lock_angle_spread must be >= 0 rad, got {self.lock_angle_spread}"
            )
        start, end = self.yaw_torque_ramp
        if not 0 <= start <= end:
            raise ValueError(
                f"TrainConfig.yaw_torque_ramp=({start}, {end}) must be START,END iterations with "
                "0 <= START <= END"
            )
        if end > 0 and self.env.yaw_torque_max == 0 and self.env.lateral_force_max == 0:
            raise ValueError(
                f"TrainConfig.yaw_torque_ramp=({start}, {end}) ramps pushes that are off: set "
                "env.yaw_torque_max > 0 (N·m) or env.lateral_force_max > 0 (N), or leave the "
                "ramp at 0,0"
            )
        start, end = self.policy_mean_reg_release
        if not 0 <= start <= end:
            raise ValueError(
                f"TrainConfig.policy_mean_reg_release=({start}, {end}) must be START,END "
                "iterations with 0 <= START <= END"
            )
        if not self.policy_mean_reg_final > 0:
            raise ValueError(
                f"TrainConfig.policy_mean_reg_final must be > 0, got {self.policy_mean_reg_final}"
            )
        if end > 0 and not self.agent.policy_mean_reg > 0:
            raise ValueError(
                f"TrainConfig.policy_mean_reg_release=({start}, {end}) interpolates "
                f"log-linearly from agent.policy_mean_reg={self.agent.policy_mean_reg} to "
                f"policy_mean_reg_final={self.policy_mean_reg_final}: both must be > 0"
            )
        if self.collection not in COLLECTIONS:
            raise ValueError(
                f"TrainConfig.collection={self.collection!r}; allowed: {', '.join(COLLECTIONS)}"
            )
        episode_steps = round(self.env.episode_length_s / self.env.ctrl_dt)
        if not 1 <= self.explore_steps < episode_steps:
            raise ValueError(
                f"TrainConfig.explore_steps={self.explore_steps} must lie in [1, "
                f"{episode_steps}) (the episode's control steps)"
            )
        if self.context_windows < 1:
            raise ValueError(
                f"TrainConfig.context_windows must be >= 1, got {self.context_windows}"
            )
        try:
            check_seed(self.seed)
        except ValueError as e:
            raise ValueError(f"TrainConfig.{e}") from None
        if not self.time_limit_s >= 0:
            raise ValueError(f"TrainConfig.time_limit_s must be >= 0, got {self.time_limit_s}")
        if self.num_devices < 0:
            raise ValueError(f"TrainConfig.num_devices must be >= 0, got {self.num_devices}")
        if self.num_devices > 0:
            self.check_divisible(self.num_devices)
        if not 0.0 <= self.collect_prior_fraction <= 1.0:
            raise ValueError(
                "TrainConfig.collect_prior_fraction must lie in [0, 1], got "
                f"{self.collect_prior_fraction}"
            )
        fault_set = faults.parse_fault_set(self.train_locks)  # raises FaultSpecError with help
        if self.meta_batch > fault_set.size:
            raise ValueError(
                f"TrainConfig.meta_batch={self.meta_batch} exceeds the {fault_set.size} "
                "training tasks"
            )

    @property
    def fault_set(self) -> faults.FaultSet:
        return faults.parse_fault_set(self.train_locks)

    @property
    def tasks_per_grad_step(self) -> int:
        """Tasks each gradient step draws its batch from: ``meta_batch``, 0 meaning every
        training task."""
        return self.meta_batch or self.fault_set.size

    def check_divisible(self, num_devices: int) -> None:
        """ValueError unless the sharded sizes are multiples of ``num_devices``."""
        for what, value in (
            ("TrainConfig.num_envs", self.num_envs),
            ("TrainConfig.replay_capacity", self.replay_capacity),
            ("TrainConfig.context_windows", self.context_windows),
            ("TrainConfig.agent.batch_size", self.agent.batch_size),
        ):
            distributed.check_divisible(what, value, num_devices)


def _preset(mode: str, latent: int, locks: str, method: str) -> dict[str, Any]:
    return {
        "method": method,
        "train_locks": locks,
        "env": {"action": {"mode": mode}},
        "agent": {"latent_size": latent},
    }


PRESETS: dict[str, dict[str, Any]] = {
    "ref_metarl": _preset("residual", 5, "train", "ref_metarl"),
    "ref_sac": _preset("residual", 0, "all8", "ref_sac"),
    "noref_sac": _preset("absolute", 0, "all8", "noref_sac"),
    "noref_metarl": _preset("absolute", 5, "train", "noref_metarl"),
}


# --------------------------------------------------------------------------- observations

# Fixed affine normalisation of the observation for the networks: (obs - offset) * scale, per
# part of the layout (envs/layout.py); the offset centres the joint angles on the standing pose.
OBS_SCALE_BY_PART = {
    "base_lin_vel": 2.0, "rpy": 1.0, "base_ang_vel": 0.5,
    "joint_pos": 1.0, "joint_vel": 0.1, "foot_contact": 1.0,
}  # fmt: skip
OBS_OFFSET = np.zeros(layout.OBS_SIZE, np.float32)
OBS_OFFSET[layout.OBS_SLICES["joint_pos"]] = actions.robot.J_INIT
OBS_SCALE = np.zeros(layout.OBS_SIZE, np.float32)
for _part, _scale in OBS_SCALE_BY_PART.items():
    OBS_SCALE[layout.OBS_SLICES[_part]] = _scale


def normalize_obs(obs: jax.Array) -> jax.Array:
    """Network input: (obs - OBS_OFFSET) * OBS_SCALE (unit-order magnitudes)."""
    return (obs - OBS_OFFSET) * OBS_SCALE


# --------------------------------------------------------------------------- training state


@struct.dataclass
class EnvLatents:
    """What each env collects with (leading env axis): its latent z, held as the collection mode
    says, and (collection=explore) its episode's exploration window with the running sums of
    the posterior's product of Gaussians (eq. 11) over it."""

    z: jax.Array  # (E, L)
    window: Transition  # (E, W, ...) W = explore_steps (explore mode), else 0
    precision: jax.Array  # (E, L) sum of 1 / var_n over the window so far
    weighted_mu: jax.Array  # (E, L) sum of mu_n / var_n over the window so far


@struct.dataclass
class TrainState:
    """The whole training state of one seed (a leading seed axis when several run)."""

    env_state: fq_env.State
    replay: ReplayBuffer
    windows: ReplayBuffer  # per-task context windows (explore mode; one empty slot otherwise)
    latents: EnvLatents
    agent: losses.TrainingState
    rng: jax.Array
    episode_return: jax.Array  # (num_envs,) running return of the current episodes
    iteration: jax.Array  # int32
    env_steps: jax.Array  # int32, summed over envs


def ramp_fraction(iteration: jax.Array, start: int, end: int) -> jax.Array:
    """0 up to iteration ``start``, linear to 1 at ``end``, 1 after (a step at ``start`` where
    ``start == end``): the progress of a START,END schedule, traced from the iteration."""
    if end == start:
        return (iteration >= start).astype(jnp.float32)
    return jnp.clip((iteration - start) / (end - start), 0.0, 1.0).astype(jnp.float32)


@dataclass(frozen=True)
class Trainer:
    """Static pieces of a run (env, networks, config) and its pure functions."""

    config: TrainConfig
    env: fq_env.FaultQuadEnv
    vec: fq_env.VecEnv
    networks: nets.PearlNetworks

    @classmethod
    def build(cls, config: TrainConfig) -> Trainer:
        """The trainer for ``config``; runs that differ only in bookkeeping (iterations, names,
        checkpointing, logging) share one trainer and so one set of compiled functions."""
        return _build_trainer(_compute_key(config))

    @classmethod
    def _build(cls, config: TrainConfig) -> Trainer:
        env = fq_env.FaultQuadEnv(config.env)
        vec = fq_env.VecEnv(env, config.fault_set, config.num_envs, config.lock_angle_spread)
        networks = losses.make_networks_from_config(
            env.observation_size, env.action_size, config.agent
        )
        return cls(config=config, env=env, vec=vec, networks=networks)

    @property
    def num_tasks(self) -> int:
        return self.vec.fault_set.size

    @property
    def context_window(self) -> int:
        cfg = self.config
        auto = max(1, cfg.num_envs * cfg.env_steps_per_iteration // self.num_tasks)
        return cfg.context_window or auto

    # -- devices -------------------------------------------------------------------------
    @functools.cached_property
    def num_devices(self) -> int:
        """Devices the run is sharded over (``config.num_devices``, 0 resolved to all)."""
        n = distributed.resolve_num_devices(self.config.num_devices)
        self.config.check_divisible(n)
        return n

    @functools.cached_property
    def mesh(self) -> jax.sharding.Mesh | None:
        """The 1-D device mesh; None for one device (the unsharded program)."""
        return distributed.make_mesh(self.num_devices) if self.num_devices > 1 else None

    @functools.cache  # noqa: B019
    def state_specs(self) -> TrainState:
        """PartitionSpecs of the global TrainState (docs/architecture.md,
        "Multi-device and multi-host"): envs on axis 1, replay capacity on axis 2, device-major
        ring pointers on axis 1, everything else replicated."""
        abstract = jax.eval_shape(self._global_init_fn(1), self._seed_keys())
        envs, cap, rep = distributed.sharded_spec(1), distributed.sharded_spec(2), P()
        return TrainState(
            env_state=jax.tree.map(lambda _: envs, abstract.env_state),
            replay=ReplayBuffer(
                data=jax.tree.map(lambda _: cap, abstract.replay.data),
                insert_pos=envs,
                size=envs,
            ),
            windows=ReplayBuffer(
                data=jax.tree.map(lambda _: cap, abstract.windows.data),
                insert_pos=envs,
                size=envs,
            ),
            latents=jax.tree.map(lambda _: envs, abstract.latents),
            agent=jax.tree.map(lambda _: rep, abstract.agent),
            rng=rep,
            episode_return=envs,
            iteration=rep,
            env_steps=rep,
        )

    def state_shardings(self) -> TrainState | None:
        """NamedShardings of the global TrainState on :attr:`mesh` (None: one device)."""
        if self.mesh is None:
            return None
        return distributed.shardings(self.mesh, self.state_specs())

    def place(self, ts: TrainState) -> TrainState:
        """Put a (restored, host) state onto the devices the run shards over."""
        sh = self.state_shardings()
        return ts if sh is None else distributed.place(ts, sh)

    # -- init ----------------------------------------------------------------------------
    @property
    def window_steps(self) -> int:
        """Length of the per-episode context window (0 unless collection=explore)."""
        explore = self.config.collection == "explore" and self.networks.latent_size > 0
        return self.config.explore_steps if explore else 0

    def yaw_torque_scale(self, iteration: jax.Array) -> jax.Array | float:
        """The fraction of ``env.yaw_torque_max`` (and of ``env.lateral_force_max``) that
        episodes starting in ``iteration`` (from 0) draw their pushes from:
        ``config.yaw_torque_ramp``, linear from START to END."""
        start, end = self.config.yaw_torque_ramp
        return 1.0 if end == 0 else ramp_fraction(iteration, start, end)

    def policy_mean_reg(self, iteration: jax.Array) -> jax.Array | None:
        """The actor's policy-mean regulariser weight in ``iteration`` (from 0):
        ``config.policy_mean_reg_release``, log-linear from ``agent.policy_mean_reg`` at START
        to ``policy_mean_reg_final`` at END; None without a release (the config's constant,
        no traced value)."""
        cfg = self.config
        start, end = cfg.policy_mean_reg_release
        if end == 0:
            return None
        frac = ramp_fraction(iteration, start, end)
        first, last = math.log(cfg.agent.policy_mean_reg), math.log(cfg.policy_mean_reg_final)
        return jnp.exp(first + frac * (last - first))

    def init_one(self, rng: jax.Array) -> TrainState:
        """A fresh state of one seed. The envs' first episodes are staggered (each starts at a
        random step count, so the episodes end at different iterations); an env whose count
        would fall inside the exploration window starts at 0 instead."""
        k_env, k_agent, k_run, k_z, k_offset = jax.random.split(rng, 5)
        cfg = self.config
        obs_size, act_size = self.env.observation_size, self.env.action_size
        env_state = self.vec.reset(k_env, self.yaw_torque_scale(jnp.int32(0)))
        offset = jax.random.randint(k_offset, (cfg.num_envs,), 0, self.env.episode_steps)
        offset = jnp.where(offset < self.window_steps, 0, offset).astype(jnp.int32)
        env_state = env_state.replace(info={**env_state.info, "step": offset})
        replay = replay_init(self.num_tasks, cfg.replay_capacity, obs_size, act_size)
        w, latent = self.window_steps, self.networks.latent_size
        latents = EnvLatents(
            z=jax.random.normal(k_z, (cfg.num_envs, latent)),
            window=empty_transitions((cfg.num_envs, w), obs_size, act_size),
            precision=jnp.zeros((cfg.num_envs, latent)),
            weighted_mu=jnp.zeros((cfg.num_envs, latent)),
        )
        return TrainState(
            env_state=env_state,
            replay=replay,
            windows=windows_init(self.num_tasks, cfg.context_windows, w, obs_size, act_size),
            latents=latents,
            agent=losses.init_training_state(self.networks, cfg.agent, k_agent),
            rng=k_run,
            episode_return=jnp.zeros(cfg.num_envs),
            iteration=jnp.int32(0),
            env_steps=jnp.int32(0),
        )

    def _seed_keys(self) -> jax.Array:
        return jax.random.split(jax.random.PRNGKey(self.config.seed), self.config.num_seeds)

    def init(self) -> TrainState:
        """Fresh state for all seeds, determined by ``config.seed`` alone (on several devices:
        the same values, with the per-device replay pointers of the sharded layout)."""
        if self.mesh is None:
            return self._init_fn()(self._seed_keys())
        fn = jax.jit(self._global_init_fn(self.num_devices), out_shardings=self.state_shardings())
        return fn(self._seed_keys())

    @functools.cache  # noqa: B019
    def _init_fn(self):
        return jax.jit(jax.vmap(self.init_one))

    def _global_init_fn(self, num_devices: int):
        """vmap(init_one) with the ring pointers repeated per device: ``(S, D * T)``."""

        def init(keys: jax.Array) -> TrainState:
            ts = jax.vmap(self.init_one)(keys)
            if num_devices == 1:
                return ts
            tile = lambda x: jnp.tile(x, (1, num_devices))  # noqa: E731
            replay, windows = (
                b.replace(insert_pos=tile(b.insert_pos), size=tile(b.size))
                for b in (ts.replay, ts.windows)
            )
            return ts.replace(replay=replay, windows=windows)

        return init

    # -- one iteration -------------------------------------------------------------------
    def _window(self, num_shards: int) -> int:
        """S_c window of one replay shard (the whole window when unsharded)."""
        return self.context_window if num_shards == 1 else max(1, self.context_window // num_shards)

    def task_posteriors(
        self, ts: TrainState, rng: jax.Array, num_shards: int = 1
    ) -> tuple[jax.Array, jax.Array]:
        """(mu, var) per task from S_c (prior where a task has no data yet)."""
        cfg = self.config
        ctx = sample_recent_context(
            ts.replay, rng, jnp.arange(self.num_tasks), cfg.agent.context_size,
            self._window(num_shards), cfg.agent.use_next_obs_in_context,
        )  # fmt: skip
        mask = jnp.broadcast_to((ts.replay.size > 0)[:, None], ctx.shape[:2])
        return nets.infer_posterior(self.networks, ts.agent.params.encoder, ctx, mask)

    def collect(
        self, ts: TrainState, random_actions: bool, axis_name: str | None = None
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        """``env_steps_per_iteration`` steps of every env into the replay.

        The z each env acts with follows ``config.collection`` (docs/architecture.md,
        "Training"); in explore mode an env's exploration window is committed to its task's
        window buffer when it is full or its episode ends, and the env switches to a z drawn
        from the posterior of its own window (encoded transition by transition as they arrive,
        with the parameters of that iteration).

        ``axis_name``: under ``shard_map``, ``ts`` is this device's shard (its envs, its replay
        shard); its randomness is folded with the device index and the metrics are reduced
        over the devices."""
        cfg = self.config
        latent = self.networks.latent_size
        num_envs = ts.episode_return.shape[0]  # this device's envs
        shards = cfg.num_envs // num_envs
        rng, k_ctx, k_task_z, k_prior_z, k_use, k_steps = jax.random.split(ts.rng, 6)
        dkey = functools.partial(distributed.device_key, axis_name=axis_name)
        k_ctx, k_task_z, k_prior_z, k_use, k_steps = map(
            dkey, (k_ctx, k_task_z, k_prior_z, k_use, k_steps)
        )
        mode = cfg.collection if latent > 0 else "none"
        latents = ts.latents
        task_z = None
        if mode in ("episode", "iteration"):
            mu, var = self.task_posteriors(ts, k_ctx, shards)
            task_z = nets.sample_z(k_task_z, mu, var)  # (T, L)
        if mode == "iteration":
            prior_z = jax.random.normal(k_prior_z, (num_envs, latent))
            use_prior = jax.random.uniform(k_use, (num_envs,)) < cfg.collect_prior_fraction
            env_task = ts.env_state.info["task_id"]
            latents = latents.replace(z=jnp.where(use_prior[:, None], prior_z, task_z[env_task]))
        params = ts.agent.params
        w = self.window_steps
        rows = jnp.arange(num_envs)
        push_scale = self.yaw_torque_scale(ts.iteration)

        def next_latents(
            lat: EnvLatents,
            k: jax.Array,
            nxt: fq_env.State,
            row: Transition,
            write: jax.Array,
            windows: ReplayBuffer,
            task_id: jax.Array,
            key,
        ):
            """The envs' latents after a step (and the window buffer in explore mode)."""
            done = nxt.done > 0
            k_prior, k_post, k_use_prior = jax.random.split(key, 3)
            fresh = jax.random.normal(k_prior, (num_envs, latent))
            if mode == "episode":  # a new episode draws its z: prior, or its task's posterior
                draw_prior = jax.random.uniform(k_use_prior, (num_envs,)) < (
                    cfg.collect_prior_fraction
                )
                new_z = jnp.where(draw_prior[:, None], fresh, task_z[nxt.info["task_id"]])
                return lat.replace(z=jnp.where(done[:, None], new_z, lat.z)), windows
            if mode != "explore":
                return lat, windows
            slot = jnp.where(write, k, w)  # out of range: dropped
            window = jax.tree.map(
                lambda x, v: x.at[rows, slot].set(v, mode="drop"), lat.window, row
            )
            ctx = transition_to_context(
                row.obs, row.action, row.reward,
                row.next_obs if cfg.agent.use_next_obs_in_context else None,
            )  # fmt: skip
            mu_n, var_n = self.networks.encoder.apply(params.encoder, ctx)
            on = write[:, None].astype(mu_n.dtype)
            precision = lat.precision + on / var_n
            weighted_mu = lat.weighted_mu + on * mu_n / var_n
            in_window = k < w
            length = k + write.astype(jnp.int32)
            complete = in_window & ((k + 1 == w) | done) & (length > 0)
            windows = replay_insert(
                windows, task_id, Window(transitions=window, length=length), complete
            )
            post_z = nets.sample_z(k_post, *nets.posterior_from_sums(precision, weighted_mu))
            switch = in_window & (k + 1 == w) & ~done
            z = jnp.where(done[:, None], fresh, jnp.where(switch[:, None], post_z, lat.z))
            keep = (~done)[:, None]
            lat = EnvLatents(
                z=z,
                window=window,
                precision=jnp.where(keep, precision, 0.0),
                weighted_mu=jnp.where(keep, weighted_mu, 0.0),
            )
            return lat, windows

        def step(carry, key):
            env_state, replay, windows, lat, ep_return = carry
            k_act, k_lat = jax.random.split(key)
            obs = normalize_obs(env_state.obs)
            task_id = env_state.info["task_id"]
            z = lat.z if latent > 0 else None
            if random_actions:
                action = jax.random.uniform(
                    k_act, (num_envs, self.env.action_size), minval=-1, maxval=1
                )
            else:
                action, _ = nets.policy_sample(self.networks, params.actor, obs, z, k_act)
            nxt = self.vec.step(env_state, action, push_scale)
            valid = nxt.info["nan_reset"] == 0
            transition = Transition(
                obs=obs,
                action=action,
                reward=nxt.reward,
                next_obs=normalize_obs(nxt.info["next_obs"]),
                terminated=nxt.info["terminated"],
            )
            replay = replay_insert(replay, task_id, transition, valid)
            write = valid & (env_state.info["step"] < w)
            lat, windows = next_latents(
                lat, env_state.info["step"], nxt, transition, write, windows, task_id, k_lat
            )
            ep_return = ep_return + nxt.reward
            done = nxt.done > 0
            stats = {
                "episodes": jnp.sum(done),
                "return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)),
                "falls": jnp.sum(nxt.info["terminated"]),
                "nan_resets": jnp.sum(nxt.info["nan_reset"]),
                "reward": jnp.mean(nxt.reward),
                **{k: jnp.mean(v) for k, v in nxt.metrics.items()},
            }
            return (nxt, replay, windows, lat, jnp.where(done, 0.0, ep_return)), stats

        keys = jax.random.split(k_steps, cfg.env_steps_per_iteration)
        carry = (ts.env_state, ts.replay, ts.windows, latents, ts.episode_return)
        (env_state, replay, windows, latents, ep_return), stats = jax.lax.scan(step, carry, keys)
        total = functools.partial(distributed.axis_sum, axis_name=axis_name)
        mean = functools.partial(distributed.axis_mean, axis_name=axis_name)
        episodes = total(jnp.sum(stats["episodes"]))
        return_sum = total(jnp.sum(stats["return_sum"]))
        metrics = {
            "episode_return": jnp.where(
                episodes > 0, return_sum / jnp.maximum(episodes, 1), jnp.nan
            ),
            "episodes": episodes,
            "fall_rate": total(jnp.sum(stats["falls"])) / jnp.maximum(episodes, 1),
            "nan_resets": total(jnp.sum(stats["nan_resets"])),
            "step_reward": mean(jnp.mean(stats["reward"])),
            **{k: mean(jnp.mean(stats[k])) for k in stats if k.startswith("reward/")},
        }
        if cfg.yaw_torque_ramp[1] > 0:  # logged only where a ramp runs
            metrics["env/yaw_torque_scale"] = push_scale
        new = ts.replace(
            env_state=env_state,
            replay=replay,
            windows=windows,
            latents=latents,
            episode_return=ep_return,
            rng=rng,
            env_steps=ts.env_steps + cfg.num_envs * cfg.env_steps_per_iteration,
        )
        return new, metrics

    def update(
        self, ts: TrainState, axis_name: str | None = None
    ) -> tuple[TrainState, dict[str, jax.Array]]:
        """``grad_steps_per_iteration`` gradient steps on batches from the replay.

        ``axis_name``: under ``shard_map`` every device samples ``batch_size / N`` transitions
        per task (and its context) from its replay shard; the tasks of a step are the same on
        every device and the gradients are averaged (``sgd_step(axis_name=...)``)."""
        cfg = self.config
        rng, k_steps = jax.random.split(ts.rng)
        meta_batch = cfg.tasks_per_grad_step
        replay = ts.replay
        shards = cfg.num_envs // ts.episode_return.shape[0]
        batch_size = cfg.agent.batch_size // shards
        window = self._window(shards)
        burn_in_end = cfg.warmup_iterations + cfg.critic_warmup_iterations
        update_actor = ts.iteration >= burn_in_end
        mean_reg = self.policy_mean_reg(ts.iteration)

        def grad_step(agent, key):
            k_tasks, k_batch, k_ctx, k_sgd = jax.random.split(key, 4)
            k_batch, k_ctx, k_sgd = (
                distributed.device_key(k, axis_name) for k in (k_batch, k_ctx, k_sgd)
            )
            if meta_batch == self.num_tasks:
                tasks = jnp.arange(self.num_tasks)
            else:
                tasks = jax.random.choice(k_tasks, self.num_tasks, (meta_batch,), replace=False)
            batch = replay_sample(replay, k_batch, tasks, batch_size)
            context, mask = None, None
            if self.window_steps > 0:
                context, mask = sample_window_context(
                    ts.windows, k_ctx, tasks, cfg.agent.use_next_obs_in_context
                )
            elif self.networks.latent_size > 0:
                context = sample_recent_context(
                    replay, k_ctx, tasks, cfg.agent.context_size, window,
                    cfg.agent.use_next_obs_in_context,
                )  # fmt: skip
            return losses.sgd_step(
                self.networks, cfg.agent, agent, batch, context, k_sgd, context_mask=mask,
                axis_name=axis_name, update_actor=update_actor, policy_mean_reg=mean_reg,
            )  # fmt: skip

        agent, metrics = jax.lax.scan(
            grad_step, ts.agent, jax.random.split(k_steps, cfg.grad_steps_per_iteration)
        )
        metrics = jax.tree.map(jnp.mean, metrics)
        if mean_reg is not None:  # logged only where a release runs
            metrics["agent/policy_mean_reg"] = mean_reg
        return ts.replace(agent=agent, rng=rng), metrics

    @functools.cache  # noqa: B019 - trainers live as long as the process by design
    def iteration_fn(self, warmup: bool):
        """The jitted (over seeds vmapped) training iteration; ``warmup`` collects randomly.
        On several devices: the same iteration under ``shard_map`` over :attr:`mesh`."""
        return self.iteration_fn_on(self.mesh, warmup)

    def iteration_fn_on(self, mesh: jax.sharding.Mesh | None, warmup: bool):
        """:meth:`iteration_fn` on ``mesh`` (None: unsharded); uncached, for tests/benchmarks."""
        axis_name = None if mesh is None else distributed.AXIS

        def one(ts: TrainState):
            ts, metrics = self.collect(ts, random_actions=warmup, axis_name=axis_name)
            if not warmup and self.config.grad_steps_per_iteration > 0:
                ts, update_metrics = self.update(ts, axis_name=axis_name)
                metrics.update(update_metrics)
            return ts.replace(iteration=ts.iteration + 1), metrics

        if mesh is None:
            return jax.jit(jax.vmap(one))
        self.config.check_divisible(mesh.size)
        specs = self.state_specs()
        # check_vma=False: MJX's solver (lax.cond on per-env values) is not written for JAX's
        # replication typing; replication of the P() outputs comes from the pmean-ed
        # gradients and metrics instead (tests/test_sharding.py checks it).
        sharded = jax.shard_map(
            jax.vmap(one), mesh=mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False
        )
        return jax.jit(sharded)


def _compute_key(config: TrainConfig) -> TrainConfig:
    """``config`` without the fields that do not change the compiled computation."""
    return dataclasses.replace(
        config, iterations=1, name="", run_root="", checkpoint_every=1, keep_checkpoints=1,
        tensorboard=False, time_limit_s=0.0,
    )  # fmt: skip


@functools.lru_cache(maxsize=4)
def _build_trainer(key: TrainConfig) -> Trainer:
    return Trainer._build(key)


# --------------------------------------------------------------------------- run loop


def _abstract_state(trainer: Trainer) -> TrainState:
    return jax.eval_shape(trainer.init)


def manifest_for(config: TrainConfig) -> dict[str, Any]:
    """What an export must know to run the policy (see faultquad.export.export)."""
    action_cfg = config.env.action
    return {
        "method": config.method,
        "action": {"mode": action_cfg.mode, "bound": [float(b) for b in action_cfg.bound()]},
        "observation_normalization": {
            "offset": OBS_OFFSET.tolist(),
            "scale": OBS_SCALE.tolist(),
            "formula": "(obs - offset) * scale",
        },
        "generator": config_to_dict(config.env.gait),
        "env": config_to_dict(config.env),
        "train_locks": config.train_locks,
    }


def load_run(
    run_dir: str | Path, step: int | None = None
) -> tuple[TrainConfig, Trainer, TrainState, int]:
    """Config, trainer, state and step of a run directory's checkpoint ``step`` (default: the
    newest verified one)."""
    path = Path(run_dir)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} is not a faultquad run directory (no config.json)")
    data = json.loads((path / "config.json").read_text())
    config = config_from_dict(TrainConfig, data, source=str(path), stored=True)
    trainer = Trainer.build(config)
    step, state = restore_run_checkpoint(path / "checkpoints", _abstract_state(trainer), step)
    return config, trainer, state, step


def load_run_policy(
    run_dir: str | Path, seed_index: int = 0, step: int | None = None
) -> tuple[Any, Any, dict[str, Any]]:
    """(actor params, encoder params or None, manifest) of one seed of a trained run at its
    checkpoint ``step`` (default: the newest verified one)."""
    config, trainer, state, step = load_run(run_dir, step)
    if not 0 <= seed_index < config.num_seeds:
        raise ValueError(f"seed_index {seed_index} outside [0, {config.num_seeds})")
    params = jax.tree.map(lambda x: np.asarray(x[seed_index]), state.agent.params)
    manifest = manifest_for(config)
    manifest.update(checkpoint_iteration=step, seed_index=seed_index, run_dir=str(run_dir))
    encoder = params.encoder if trainer.networks.latent_size > 0 else None
    return params.actor, encoder, manifest


def validate(config: TrainConfig) -> Trainer:
    """The trainer of ``config``, built to check every derived constraint (e.g. ``env.ctrl_dt``
    a multiple of the physics dt, sizes divisible by the devices) before anything is written."""
    trainer = Trainer.build(config)
    trainer.num_devices  # noqa: B018 - resolves the devices and checks the divisibility
    return trainer


class _Spec:
    """This trainer for :func:`faultquad.training.loop.train`: warm-up iterations collect with
    uniform random actions and take no gradient steps; sharded over devices; multi-process."""

    config_class = TrainConfig
    multi_process = True
    init_early = True

    def validate(self, config: TrainConfig) -> Trainer:
        return validate(config)

    def init(self, config: TrainConfig, trainer: Trainer) -> TrainState:
        return trainer.init()

    def abstract_state(self, trainer: Trainer) -> TrainState:
        return _abstract_state(trainer)

    def place(self, trainer: Trainer, state: TrainState) -> TrainState:
        return trainer.place(state)

    def manifest(self, config: TrainConfig) -> dict[str, Any]:
        return manifest_for(config)

    def compile_ahead(
        self, config: TrainConfig, trainer: Trainer, state: TrainState, start: int
    ) -> tuple[str, Callable[[], object]] | None:
        """The iteration functions the remaining iterations use (the jit cache keeps them)."""
        needed = []
        if start < config.warmup_iterations:
            needed.append(trainer.iteration_fn(warmup=True))
        if config.iterations > max(start, config.warmup_iterations):
            needed.append(trainer.iteration_fn(warmup=False))
        if not needed:
            return None
        return "the training iteration", lambda: [fn.lower(state).compile() for fn in needed]

    def iteration(self, config: TrainConfig, trainer: Trainer) -> loop.Step:
        warm_fn = trainer.iteration_fn(warmup=True)
        learn_fn = trainer.iteration_fn(warmup=False)
        steps_per_it = config.num_seeds * config.num_envs * config.env_steps_per_iteration

        def step(state: TrainState, it: int) -> tuple[TrainState, dict[str, float]]:
            t0 = time.time()
            fn = warm_fn if it < config.warmup_iterations else learn_fn
            state, metrics = fn(state)
            jax.block_until_ready(state.iteration)
            dt = time.time() - t0
            host = seed_mean_metrics(metrics)
            grad_steps = 0 if it < config.warmup_iterations else config.grad_steps_per_iteration
            host.update(
                iteration=it + 1,
                env_steps=int(np.asarray(state.env_steps).sum()),
                env_steps_per_s=steps_per_it / dt,
                grad_steps_per_s=config.num_seeds * grad_steps / dt,
                iteration_s=dt,
            )
            return state, host

        return step

    def late_metrics(
        self, config: TrainConfig, trainer: Trainer, state: TrainState, it: int
    ) -> dict[str, float]:
        return {}

    def progress_keys(self, config: TrainConfig) -> tuple[str, ...]:
        return ("episode_return", "fall_rate", "loss/critic", "kl")


SPEC = _Spec()


def train(
    config: TrainConfig | None,
    resume: str | None = None,
    quiet: bool = False,
    iterations: int | None = None,
) -> Path:
    """Run a new training (``config``) or continue one (``resume`` = its run directory): the
    loop of :func:`faultquad.training.loop.train` with this trainer."""
    return loop.train(SPEC, config, resume=resume, quiet=quiet, iterations=iterations)
