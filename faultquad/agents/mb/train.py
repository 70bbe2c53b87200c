"""``python -m faultquad.train --method grbal|rebal``: the GrBAL / ReBAL trainer (Nagabandi et al.
2019).

Entry points: :class:`MBTrainConfig` (exactly what the CLI accepts), :class:`MBTrainer` (the
jitted collection and model fit), :func:`train`, :func:`env_reward_fn` (the MPC's reward) and,
for evaluation, :func:`load_mb_controller`. The iteration, its data set, the action space and
the evaluation hook: docs/architecture.md ("Model-based baselines").
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from faultquad.agents.mb.controller import _push_all, fit_iteration, grbal_act, rebal_act
from faultquad.agents.mb.dynamics import Normalizer, Transitions, compute_normalizer
from faultquad.agents.mb.grbal import GrBALConfig, GrBALState, history_init, init_grbal_state
from faultquad.agents.mb.mpc import MPCConfig, RewardFn
from faultquad.agents.mb.rebal import (
    ReBALConfig,
    ReBALState,
    init_rebal_state,
    rebal_reset_where,
    rebal_update_state,
)
from faultquad.envs import actions, faults
from faultquad.envs import env as fq_env
from faultquad.training import loop
from faultquad.training.checkpoints import restore_run_checkpoint
from faultquad.training.config import config_to_dict, stored_method
from faultquad.training.metrics_log import seed_mean_metrics
from faultquad.training.rundir import RunDir
from faultquad.training.seeding import seed_everything

Array = jax.Array
Method = Literal["grbal", "rebal"]
METHODS: tuple[str, ...] = ("grbal", "rebal")
OBS_DIM = fq_env.OBS_SIZE
ACT_DIM = fq_env.ACTION_SIZE
_FORWARD_VEL = fq_env.OBS_SLICES["base_lin_vel"].start  # base-frame x velocity


def _default_env() -> fq_env.EnvConfig:
    return fq_env.EnvConfig(action=actions.ActionConfig(mode="absolute"))


@dataclass(frozen=True)
class MBTrainConfig:
    """Everything that determines a GrBAL / ReBAL run (the CLI accepts exactly these fields)."""

    method: Method = field(default="grbal", metadata={"help": "grbal or rebal"})
    seed: int = field(default=0, metadata={"help": "the one seed that determines the run"})
    num_seeds: int = field(
        default=1, metadata={"help": "models trained side by side in one program (vmapped)"}
    )
    num_envs: int = field(default=64, metadata={"help": "parallel environments per seed"})
    train_locks: str = field(
        default="train", metadata={"help": "fault spec of the training tasks (faults.py syntax)"}
    )
    iterations: int = field(default=30, metadata={"help": "collect + refit iterations"})
    steps_per_iteration: int = field(
        default=100,
        metadata={"help": "control steps per env collected per iteration (= trajectory length T)"},
    )
    random_iterations: int = field(
        default=1, metadata={"help": "first iterations collect with uniform random actions"}
    )
    dataset_iterations: int = field(
        default=10,
        metadata={"help": "ring data set capacity in iterations (num_envs trajectories of T each)"},
    )
    checkpoint_every: int = field(default=5, metadata={"help": "iterations between checkpoints"})
    keep_checkpoints: int = field(default=2, metadata={"help": "checkpoints kept on disk"})
    run_root: str = field(default="runs", metadata={"help": "directory holding run directories"})
    name: str = field(default="", metadata={"help": "run name (default: <method>-s<seed>-<time>)"})
    tensorboard: bool = field(default=True, metadata={"help": "also write TensorBoard events"})
    time_limit_s: float = field(
        default=0.0,
        metadata={"help": "checkpoint and stop once this wall time (s) has passed; 0: no limit"},
    )
    env: fq_env.EnvConfig = field(default_factory=_default_env)
    grbal: GrBALConfig = field(default_factory=GrBALConfig)
    rebal: ReBALConfig = field(default_factory=ReBALConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"MBTrainConfig.method must be one of {METHODS}, got {self.method!r}")
        positive = (
            "num_seeds", "num_envs", "iterations", "steps_per_iteration", "dataset_iterations",
            "checkpoint_every", "keep_checkpoints",
        )  # fmt: skip
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"MBTrainConfig.{name} must be an int >= 1, got {v!r}")
        if self.random_iterations < 0:
            raise ValueError(
                f"MBTrainConfig.random_iterations must be >= 0, got {self.random_iterations}"
            )
        if not self.time_limit_s >= 0:
            raise ValueError(f"MBTrainConfig.time_limit_s must be >= 0, got {self.time_limit_s}")
        if self.method == "grbal" and self.grbal.segment_length > self.steps_per_iteration:
            raise ValueError(
                f"MBTrainConfig.steps_per_iteration={self.steps_per_iteration} must be >= "
                f"grbal.past_m + grbal.future_k = {self.grbal.segment_length} (training segments "
                "never cross trajectory rows)"
            )
        if self.method == "rebal" and self.rebal.seq_len > self.steps_per_iteration:
            raise ValueError(
                f"MBTrainConfig.steps_per_iteration={self.steps_per_iteration} must be >= "
                f"rebal.seq_len = {self.rebal.seq_len} (training segments never cross rows)"
            )
        faults.parse_fault_set(self.train_locks)  # raises FaultSpecError naming the spec

    @property
    def fault_set(self) -> faults.FaultSet:
        return faults.parse_fault_set(self.train_locks)

    @property
    def model_config(self) -> GrBALConfig | ReBALConfig:
        return self.grbal if self.method == "grbal" else self.rebal

    @property
    def capacity(self) -> int:
        """Rows of the ring data set."""
        return self.num_envs * self.dataset_iterations


# --------------------------------------------------------------------------- reward, policy


def env_reward_fn(env_cfg: fq_env.EnvConfig) -> RewardFn:
    """``reward_fn(s, a, s_next) -> r`` for MPC: :func:`faultquad.envs.env.reward_from_obs`.

    Any leading axes broadcast (``(C, S), (C, A), (C, S) -> (C,)``); ``a`` is unused.
    """

    def reward_fn(s: Array, a: Array, s_next: Array) -> Array:
        del a
        s, s_next = jnp.broadcast_arrays(s, s_next)
        lead = s_next.shape[:-1]
        flat = jax.vmap(lambda x, y: fq_env.reward_from_obs(x, y, env_cfg))(
            s.reshape(-1, s.shape[-1]), s_next.reshape(-1, s_next.shape[-1])
        )
        return flat.reshape(lead)

    return reward_fn


@struct.dataclass
class MBParams:
    """What a controller needs from a trained run: model params and the normaliser."""

    model: dict
    norm: Normalizer


class MBController(NamedTuple):
    """Static, pure, batched controller functions (docs/architecture.md, "Model-based baselines").

    * ``init(num_envs) -> mem``
    * ``act(params, mem, obs (N, S), rng) -> (action (N, A), mem)``
    * ``update(params, mem, obs, action, next_obs, done (N,), valid (N,) | None) -> mem``
    """

    method: str
    init: Callable[[int], Any]
    act: Callable[..., tuple[Array, Any]]
    update: Callable[..., Any]
    stream: bool  # memory depends on params (ReBAL stream mode): re-init after a refit


def make_mb_controller(
    method: str,
    grbal: GrBALConfig,
    rebal: ReBALConfig,
    mpc: MPCConfig,
    env_cfg: fq_env.EnvConfig,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    reward_fn: RewardFn | None = None,
) -> MBController:
    """The controller of ``method`` with params as arguments (one compiled program per run)."""
    reward_fn = env_reward_fn(env_cfg) if reward_fn is None else reward_fn

    def push(params, mem, obs, action, next_obs, done, valid=None):
        del params
        return _push_all(mem, obs, action, next_obs, done, valid)

    if method == "grbal":

        def init(num_envs: int) -> Transitions:
            return history_init(grbal.past_m, obs_dim, act_dim, (num_envs,))

        def act(params: MBParams, mem: Any, obs: Array, rng: Array) -> tuple[Array, Any]:
            a = grbal_act(params.model, params.norm, mem, obs, rng, grbal, mpc, reward_fn)
            return a, mem

        return MBController("grbal", init, act, push, False)

    if method != "rebal":
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    stream = rebal.online_mode == "stream"

    if stream:

        def init(num_envs: int) -> Any:
            z = jnp.zeros((num_envs, rebal.lstm_size), jnp.float32)
            return (z, z)

        def update(params, mem, obs, action, next_obs, done, valid=None):
            tr = Transitions.make(obs, action, next_obs, valid)
            return rebal_reset_where(rebal_update_state(params.model, params.norm, mem, tr), done)

    else:

        def init(num_envs: int) -> Any:
            return history_init(rebal.context_len, obs_dim, act_dim, (num_envs,))

        update = push

    def act(params: MBParams, mem: Any, obs: Array, rng: Array) -> tuple[Array, Any]:
        a = rebal_act(params.model, params.norm, mem, obs, rng, rebal, mpc, reward_fn)
        return a, mem

    return MBController("rebal", init, act, update, stream)


def controller_for(config: MBTrainConfig) -> MBController:
    return make_mb_controller(config.method, config.grbal, config.rebal, config.mpc, config.env)


# --------------------------------------------------------------------------- training state


@struct.dataclass
class MBState:
    """The whole training state (checkpointed as one pytree)."""

    env_state: fq_env.State
    model: GrBALState | ReBALState
    dataset: Transitions  # (capacity, T, ...) with episode numbers
    memory: Any  # controller memory (N, ...)
    rng: Array
    episode_return: Array  # (N,) running env return of the current episodes
    iteration: Array  # int32, completed iterations
    env_steps: Array  # int32, summed over envs


def episode_numbers(done: Array) -> Array:
    """``(T, N)`` done flags -> episode number of each step within its column (resets before)."""
    done = jnp.asarray(done, jnp.int32)
    return jnp.cumsum(done, axis=0) - done


def _core(config: MBTrainConfig) -> MBTrainConfig:
    """The fields that change compiled programs (run bookkeeping blanked out)."""
    return dataclasses.replace(
        config, iterations=1, checkpoint_every=1, keep_checkpoints=1, run_root="", name="",
        tensorboard=False, time_limit_s=0.0,
    )  # fmt: skip


@dataclass(frozen=True, eq=False)
class MBTrainer:
    """Static pieces of a run and its jitted functions (cached per compiled configuration)."""

    config: MBTrainConfig
    env: fq_env.FaultQuadEnv
    vec: fq_env.VecEnv
    controller: MBController

    @staticmethod
    def build(config: MBTrainConfig) -> MBTrainer:
        return _build_trainer(_core(config))

    # -- init ------------------------------------------------------------------------------
    def init_state(self, rng: Array) -> MBState:
        cfg = self.config
        k_env, k_model, k_run = jax.random.split(rng, 3)
        norm = Normalizer.identity(OBS_DIM, ACT_DIM)  # replaced by the first data's statistics
        if cfg.method == "grbal":
            model = init_grbal_state(k_model, norm, cfg.grbal, OBS_DIM, ACT_DIM)
        else:
            model = init_rebal_state(k_model, norm, cfg.rebal, OBS_DIM, ACT_DIM)
        T = cfg.steps_per_iteration
        z = functools.partial(jnp.zeros, dtype=jnp.float32)
        dataset = Transitions(
            z((cfg.capacity, T, OBS_DIM)),
            z((cfg.capacity, T, ACT_DIM)),
            z((cfg.capacity, T, OBS_DIM)),
            z((cfg.capacity, T)),
            jnp.zeros((cfg.capacity, T), jnp.int32),
        )
        return MBState(
            env_state=self.vec.reset(k_env),
            model=model,
            dataset=dataset,
            memory=self.controller.init(cfg.num_envs),
            rng=k_run,
            episode_return=jnp.zeros(cfg.num_envs),
            iteration=jnp.int32(0),
            env_steps=jnp.int32(0),
        )

    # -- seeds ---------------------------------------------------------------------------
    # One seed: the state and the metrics have no seed axis. ``num_seeds`` > 1: every leaf of
    # the state has a leading seed axis, the initial state is computed seed by seed and the
    # functions after it are vmapped over the seeds.
    @property
    def num_seeds(self) -> int:
        return self.config.num_seeds

    def _over_seeds(self, fn: Callable, in_axes: Any = 0) -> Callable:
        return fn if self.num_seeds == 1 else jax.vmap(fn, in_axes=in_axes)

    def seed_keys(self, key: Array) -> Array:
        """The run's key (one seed) or its ``num_seeds`` keys split from it."""
        return key if self.num_seeds == 1 else jax.random.split(key, self.num_seeds)

    def one_seed(self, tree: Any, seed_index: int = 0) -> Any:
        """Seed ``seed_index``'s slice of a state (or of any tree with the state's seed axis)."""
        if not 0 <= seed_index < self.num_seeds:
            raise ValueError(f"seed_index {seed_index} outside [0, {self.num_seeds})")
        return tree if self.num_seeds == 1 else jax.tree.map(lambda x: x[seed_index], tree)

    def init(self, seed: int) -> MBState:
        return self._init_jit(self.seed_keys(seed_everything(seed)))

    def _init_over_seeds(self, keys: Array) -> MBState:
        """The initial state of one seed, or of ``num_seeds`` seeds one after another.

        ``lax.map``, not ``vmap``: ReBAL's LSTM initialises its recurrent kernels orthogonally
        (a QR each), and XLA's CPU runtime can deadlock on several batched QRs run at once
        (docs/training.md, "A 2-seed ReBAL run hung on the CPU"). Each seed's state is the
        one-seed trainer's from that seed's key either way."""
        return self.init_state(keys) if self.num_seeds == 1 else jax.lax.map(self.init_state, keys)

    @functools.cached_property
    def _init_jit(self):
        return jax.jit(self._init_over_seeds)

    def abstract_state(self) -> MBState:
        return jax.eval_shape(self._init_over_seeds, self.seed_keys(jax.random.key(0)))

    # -- collect ---------------------------------------------------------------------------
    def collect_fn(self, st: MBState, random_actions: Array) -> tuple[MBState, dict]:
        """``steps_per_iteration`` steps of every env; the trajectories go into the ring."""
        cfg, ctl = self.config, self.controller
        N, T = cfg.num_envs, cfg.steps_per_iteration
        params = MBParams(st.model.params, st.model.norm)
        rng, k_steps = jax.random.split(st.rng)
        memory = ctl.init(N) if ctl.stream else st.memory
        lo, hi = cfg.mpc.action_low, cfg.mpc.action_high
        mpc_reward = env_reward_fn(cfg.env)

        def step(carry, key):
            env_state, mem, ep_ret = carry
            k_act, k_rand = jax.random.split(key)
            obs = env_state.obs
            action = jax.lax.cond(
                random_actions,
                lambda: jax.random.uniform(k_rand, (N, ACT_DIM), minval=lo, maxval=hi),
                lambda: ctl.act(params, mem, obs, k_act)[0],
            )
            nxt = self.vec.step(env_state, action)
            next_obs = nxt.info["next_obs"]
            valid = 1.0 - nxt.info["nan_reset"]
            done = nxt.done
            mem = ctl.update(params, mem, obs, action, next_obs, done, valid)
            ep_ret = ep_ret + nxt.reward
            ended = done > 0
            out = {
                "obs": obs,
                "act": action,
                "next_obs": next_obs,
                "valid": valid,
                "done": done,
                "stats": {
                    "episodes": jnp.sum(ended),
                    "return_sum": jnp.sum(jnp.where(ended, ep_ret, 0.0)),
                    "falls": jnp.sum(nxt.info["terminated"]),
                    "nan_resets": jnp.sum(nxt.info["nan_reset"]),
                    "reward": jnp.mean(nxt.reward),
                    "mpc_reward": jnp.mean(valid * mpc_reward(obs, action, next_obs)),
                    "forward_velocity": jnp.mean(next_obs[:, _FORWARD_VEL]),
                },
            }
            return (nxt, mem, jnp.where(ended, 0.0, ep_ret)), out

        (env_state, memory, ep_ret), out = jax.lax.scan(
            step, (st.env_state, memory, st.episode_return), jax.random.split(k_steps, T)
        )
        rows = Transitions(
            *(jnp.swapaxes(out[k], 0, 1) for k in ("obs", "act", "next_obs", "valid")),
            jnp.swapaxes(episode_numbers(out["done"]), 0, 1),
        )
        slot = (st.iteration % cfg.dataset_iterations) * N
        dataset = jax.tree.map(
            lambda buf, new: jax.lax.dynamic_update_slice_in_dim(buf, new, slot, axis=0),
            st.dataset,
            rows,
        )
        s = out["stats"]
        episodes = jnp.sum(s["episodes"])
        metrics = {
            "episode_return": jnp.where(
                episodes > 0, jnp.sum(s["return_sum"]) / jnp.maximum(episodes, 1), jnp.nan
            ),
            "episodes": episodes,
            "fall_rate": jnp.sum(s["falls"]) / jnp.maximum(episodes, 1),
            "nan_resets": jnp.sum(s["nan_resets"]),
            "step_reward": jnp.mean(s["reward"]),
            "step_mpc_reward": jnp.mean(s["mpc_reward"]),
            "forward_velocity": jnp.mean(s["forward_velocity"]),
            "dataset_valid": jnp.sum(dataset.valid),
        }
        new = st.replace(
            env_state=env_state,
            dataset=dataset,
            memory=memory,
            rng=rng,
            episode_return=ep_ret,
            env_steps=st.env_steps + N * T,
        )
        return new, metrics

    # -- fit -------------------------------------------------------------------------------
    def fit_fn(self, st: MBState) -> tuple[MBState, dict]:
        """Refit the model on the ring; the very first fit takes the data's normaliser."""
        model = st.model
        first = st.iteration == 0
        fresh = compute_normalizer(st.dataset)
        norm = jax.tree.map(lambda a, b: jnp.where(first, a, b), fresh, model.norm)
        cfg = self.config.model_config
        model, metrics = fit_iteration(model.replace(norm=norm), st.dataset, cfg)
        metrics = {f"model/{k}": v for k, v in metrics.items()}
        return st.replace(model=model, iteration=st.iteration + 1), metrics

    @functools.cached_property
    def collect(self):
        return jax.jit(self._over_seeds(self.collect_fn, in_axes=(0, None)))

    @functools.cached_property
    def fit(self):
        return jax.jit(self._over_seeds(self.fit_fn))

    @functools.cached_property
    def act_jit(self):
        return jax.jit(self.controller.act)

    def planning_args(self, st: MBState) -> tuple[MBParams, Any, Array, Array]:
        """``act_jit``'s arguments on seed 0 of the current state (all its envs)."""
        params, memory, obs = self.one_seed(  # only these: not the whole state's copy
            (MBParams(st.model.params, st.model.norm), st.memory, st.env_state.obs)
        )
        key = jax.random.key(0)  # not from the run's rng: timing does not change the run
        return params, memory, obs, key

    def time_planning(self, st: MBState, repeats: int = 3) -> float:
        """Best wall time (ms) of one batched ``act`` (all envs of one seed) on the state."""
        args = self.planning_args(st)
        jax.block_until_ready(self.act_jit(*args))
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(self.act_jit(*args))
            best = min(best, time.perf_counter() - t0)
        return 1e3 * best


@functools.lru_cache(maxsize=8)
def _build_trainer(core: MBTrainConfig) -> MBTrainer:
    env = fq_env.FaultQuadEnv(core.env)
    vec = fq_env.VecEnv(env, core.fault_set, core.num_envs)
    return MBTrainer(core, env, vec, controller_for(core))


# --------------------------------------------------------------------------- run loop


def manifest_for(config: MBTrainConfig) -> dict[str, Any]:
    """What evaluation must know to rebuild the controller and its env."""
    action_cfg = config.env.action
    return {
        "method": config.method,
        "kind": "model_based",
        "num_seeds": config.num_seeds,
        "action": {"mode": action_cfg.mode, "bound": [float(b) for b in action_cfg.bound()]},
        "env": config_to_dict(config.env),
        "train_locks": config.train_locks,
        "mpc": config_to_dict(config.mpc),
        config.method: config_to_dict(config.model_config),
        "controller": "faultquad.agents.mb.train.load_mb_controller",
    }


def validate(config: MBTrainConfig) -> MBTrainer:
    """The trainer of ``config``, built to check every derived constraint (e.g. ``env.ctrl_dt``
    a multiple of the physics dt) before anything is written."""
    return MBTrainer.build(config)


class _Spec:
    """This trainer for :func:`faultquad.training.loop.train`: an iteration collects (uniform
    random actions in the first ``random_iterations``) and refits the model; one process."""

    config_class = MBTrainConfig
    multi_process = False
    init_early = False

    def validate(self, config: MBTrainConfig) -> MBTrainer:
        return validate(config)

    def init(self, config: MBTrainConfig, trainer: MBTrainer) -> MBState:
        return trainer.init(config.seed)

    def abstract_state(self, trainer: MBTrainer) -> MBState:
        return trainer.abstract_state()

    def place(self, trainer: MBTrainer, state: MBState) -> MBState:
        return state

    def manifest(self, config: MBTrainConfig) -> dict[str, Any]:
        return manifest_for(config)

    def compile_ahead(
        self, config: MBTrainConfig, trainer: MBTrainer, state: MBState, start: int
    ) -> tuple[str, Callable[[], object]] | None:
        if start >= config.iterations:
            return None

        def compile_all() -> None:
            trainer.collect.lower(state, jnp.asarray(True)).compile()
            trainer.fit.lower(state).compile()
            if config.iterations > max(start, config.random_iterations):  # time_planning's
                trainer.act_jit.lower(*trainer.planning_args(state)).compile()

        return "collection and model fit", compile_all

    def iteration(self, config: MBTrainConfig, trainer: MBTrainer) -> loop.Step:
        steps_per_it = config.num_seeds * config.num_envs * config.steps_per_iteration

        def step(state: MBState, it: int) -> tuple[MBState, dict[str, float]]:
            random_actions = it < config.random_iterations
            t0 = time.perf_counter()
            state, metrics = trainer.collect(state, jnp.asarray(random_actions))
            jax.block_until_ready(state.env_steps)
            t1 = time.perf_counter()
            state, fit_metrics = trainer.fit(state)
            jax.block_until_ready(state.iteration)
            t2 = time.perf_counter()
            host = seed_mean_metrics(metrics)
            host.update(seed_mean_metrics(fit_metrics))
            host.update(
                iteration=it + 1,
                env_steps=int(np.asarray(state.env_steps).sum()),
                random_actions=float(random_actions),
                env_steps_per_s=steps_per_it / (t1 - t0),
                collect_ms_per_step=1e3 * (t1 - t0) / config.steps_per_iteration,
                collect_s=t1 - t0,
                fit_s=t2 - t1,
            )
            return state, host

        return step

    def late_metrics(
        self, config: MBTrainConfig, trainer: MBTrainer, state: MBState, it: int
    ) -> dict[str, float]:
        """The planning time of the policy (after the random-action iterations)."""
        if it < config.random_iterations:
            return {}
        return {"plan_ms_per_step": trainer.time_planning(state)}

    def progress_keys(self, config: MBTrainConfig) -> tuple[str, ...]:
        loss_key = "model/meta_loss" if config.method == "grbal" else "model/loss"
        return ("episode_return", "fall_rate", loss_key)


SPEC = _Spec()


def train(
    config: MBTrainConfig | None,
    resume: str | None = None,
    quiet: bool = False,
    iterations: int | None = None,
) -> Path:
    """Run a new training (``config``) or continue one (``resume`` = its run directory): the
    loop of :func:`faultquad.training.loop.train` with this trainer."""
    return loop.train(SPEC, config, resume=resume, quiet=quiet, iterations=iterations)


# --------------------------------------------------------------------------- evaluation hook


def load_run(
    run_dir: str | Path, step: int | None = None
) -> tuple[MBTrainConfig, MBTrainer, MBState, int]:
    """Config, trainer, state and step of a GrBAL/ReBAL run directory's checkpoint ``step``
    (default: the newest verified one)."""
    path = Path(run_dir)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} is not a faultquad run directory (no config.json)")
    config = RunDir(path.parent, path.name, resume=True).load_config(MBTrainConfig)
    trainer = MBTrainer.build(config)
    step, state = restore_run_checkpoint(path / "checkpoints", trainer.abstract_state(), step)
    return config, trainer, state, step


def _load_params(
    run_dir: str | Path, step: int | None
) -> tuple[MBTrainer, MBParams, dict[str, Any]]:
    """The run's trainer, its ``MBParams`` (with the state's seed axis) and its manifest."""
    config, trainer, state, step = load_run(run_dir, step)
    manifest = manifest_for(config)
    manifest.update(checkpoint_iteration=step, run_dir=str(run_dir))
    return trainer, MBParams(state.model.params, state.model.norm), manifest


def load_mb_models(
    run_dir: str | Path, step: int | None = None
) -> tuple[MBController, MBParams, dict[str, Any]]:
    """``(controller, params, manifest)`` of every trained seed of a GrBAL/ReBAL run at
    checkpoint ``step`` (default: the newest): each leaf of ``params`` has a leading axis of
    ``manifest["num_seeds"]`` (also for one seed)."""
    trainer, params, manifest = _load_params(run_dir, step)
    if trainer.num_seeds == 1:
        params = jax.tree.map(lambda x: jnp.asarray(x)[None], params)
    return trainer.controller, params, manifest


def load_mb_controller(
    run_dir: str | Path, step: int | None = None, seed_index: int = 0
) -> tuple[MBController, MBParams, dict[str, Any]]:
    """``(controller, params, manifest)`` of one trained seed of a GrBAL/ReBAL run at
    checkpoint ``step`` (default: the newest; its use: the evaluation hook of
    docs/architecture.md, "Model-based baselines", and the dynamics-model export)."""
    trainer, params, manifest = _load_params(run_dir, step)
    params = trainer.one_seed(params, seed_index)  # ValueError outside [0, num_seeds)
    manifest.update(seed_index=seed_index)
    return trainer.controller, params, manifest


def is_mb_run(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a GrBAL/ReBAL run (its ``config.json`` method)."""
    return stored_method(run_dir) in METHODS
