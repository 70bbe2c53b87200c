"""Glue between the GrBAL / ReBAL models, MPC and the env loop (env-agnostic).

A :class:`Controller` bundles three pure, batched (over ``N`` envs) functions:

* ``init(num_envs) -> memory``: empty per-env memory (history FIFO or LSTM carry);
* ``update(memory, obs, action, next_obs, done, valid=None) -> memory``: record the real
  transition ``(obs, action, next_obs)`` (``next_obs`` must be the *pre-reset* observation),
  then forget everything for envs with ``done = 1`` (the next episode may be another task);
  pass ``valid = 0`` for transitions to skip (e.g. when only the reset obs is available);
* ``act(memory, obs, rng) -> action (N, A)``: adapt + MPC for every env.

``make_*_controller`` closes over the parameters (jit recompiles when a new controller is
made); to keep one compiled program across model updates, call :func:`grbal_act` /
:func:`rebal_act` under ``jax.jit`` with ``params``/``norm`` as arguments.

Training: :func:`fit_iteration` refits on a data set of trajectories ``(num_traj, T, ...)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from faultquad.baselines.dynamics import Normalizer, Transitions, compute_normalizer, predict_next
from faultquad.baselines.grbal import (
    GrBALConfig,
    GrBALState,
    adapt_online,
    grbal_fit_iteration,
    history_clear,
    history_init,
    history_push,
    init_grbal_state,
)
from faultquad.baselines.mpc import MPCConfig, RewardFn, default_reward_from_obs, plan
from faultquad.baselines.rebal import (
    ReBALConfig,
    ReBALState,
    init_rebal_state,
    rebal_fit_iteration,
    rebal_predict,
    rebal_read_history,
    rebal_reset_state,
    rebal_reset_where,
    rebal_step,
    rebal_update_state,
)

Array = jax.Array


class Controller(NamedTuple):
    """Batched controller functions (see module docstring)."""

    init: Callable[[int], Any]
    update: Callable[..., Any]
    act: Callable[[Any, Array, Array], Array]


def _push_all(
    hist: Transitions,
    obs: Array,
    action: Array,
    next_obs: Array,
    done: Array,
    valid: Array | None = None,
) -> Transitions:
    v = jnp.ones(obs.shape[:-1]) if valid is None else jnp.asarray(valid, jnp.float32)
    hist = jax.vmap(history_push)(hist, obs, action, next_obs, v)
    return history_clear(hist, done)


# ------------------------------------------------------------------------------------ GrBAL
def grbal_act(
    params: dict,
    norm: Normalizer,
    history: Transitions,
    obs: Array,
    rng: Array,
    cfg: GrBALConfig,
    mpc_cfg: MPCConfig,
    reward_fn: RewardFn = default_reward_from_obs,
) -> Array:
    """Per env: adapt the prior on its history ``(N, M, ...)`` (one SGD step), then MPC.

    ``obs (N, S) -> actions (N, A)``.
    """
    act_dim = history.act.shape[-1]

    def one(hist: Transitions, s: Array, key: Array) -> Array:
        adapted = adapt_online(params, norm, hist, cfg)
        a, _ = plan(
            key, s, lambda x, u: predict_next(adapted, norm, x, u), reward_fn, mpc_cfg, act_dim
        )
        return a

    return jax.vmap(one)(history, obs, jax.random.split(rng, obs.shape[0]))


def make_grbal_controller(
    params: dict,
    norm: Normalizer,
    cfg: GrBALConfig,
    mpc_cfg: MPCConfig | None = None,
    reward_fn: RewardFn = default_reward_from_obs,
) -> Controller:
    """GrBAL controller; memory = FIFO of the last ``cfg.past_m`` transitions per env."""
    mpc_cfg = MPCConfig() if mpc_cfg is None else mpc_cfg
    obs_dim = norm.obs_mean.shape[-1]
    act_dim = norm.act_mean.shape[-1]

    def init(num_envs: int) -> Transitions:
        return history_init(cfg.past_m, obs_dim, act_dim, (num_envs,))

    def act(history: Transitions, obs: Array, rng: Array) -> Array:
        return grbal_act(params, norm, history, obs, rng, cfg, mpc_cfg, reward_fn)

    return Controller(init, _push_all, act)


# ------------------------------------------------------------------------------------ ReBAL
def rebal_act(
    params: dict,
    norm: Normalizer,
    memory: Any,
    obs: Array,
    rng: Array,
    cfg: ReBALConfig,
    mpc_cfg: MPCConfig,
    reward_fn: RewardFn = default_reward_from_obs,
) -> Array:
    """Per env: hidden state from memory (window: re-read history; stream: carry), then MPC."""
    act_dim = norm.act_mean.shape[-1]

    def one(mem: Any, s: Array, key: Array) -> Array:
        carry = rebal_read_history(params, norm, mem) if cfg.online_mode == "window" else mem
        if cfg.propagate_hidden:
            a, _ = plan(
                key,
                s,
                lambda c, x, u: rebal_step(params, norm, c, x, u),
                reward_fn,
                mpc_cfg,
                act_dim,
                model_carry=carry,
            )
        else:
            a, _ = plan(
                key,
                s,
                lambda x, u: rebal_predict(params, norm, carry, x, u),
                reward_fn,
                mpc_cfg,
                act_dim,
            )
        return a

    return jax.vmap(one)(memory, obs, jax.random.split(rng, obs.shape[0]))


def make_rebal_controller(
    params: dict,
    norm: Normalizer,
    cfg: ReBALConfig,
    mpc_cfg: MPCConfig | None = None,
    reward_fn: RewardFn = default_reward_from_obs,
) -> Controller:
    """ReBAL controller; memory = last ``context_len`` transitions (window) or LSTM carry."""
    mpc_cfg = MPCConfig() if mpc_cfg is None else mpc_cfg
    obs_dim = norm.obs_mean.shape[-1]
    act_dim = norm.act_mean.shape[-1]

    if cfg.online_mode == "window":

        def init(num_envs: int) -> Any:
            return history_init(cfg.context_len, obs_dim, act_dim, (num_envs,))

        update = _push_all
    else:

        def init(num_envs: int) -> Any:
            return rebal_reset_state(params, (num_envs,))

        def update(
            carry: Any,
            obs: Array,
            action: Array,
            next_obs: Array,
            done: Array,
            valid: Array | None = None,
        ) -> Any:
            tr = Transitions.make(obs, action, next_obs, valid)
            return rebal_reset_where(rebal_update_state(params, norm, carry, tr), done)

    def act(memory: Any, obs: Array, rng: Array) -> Array:
        return rebal_act(params, norm, memory, obs, rng, cfg, mpc_cfg, reward_fn)

    return Controller(init, update, act)


# ------------------------------------------------------------------------------- data / fit
def trajectories_from_time_major(
    obs: Array, act: Array, next_obs: Array, valid: Array | None = None
) -> Transitions:
    """``(T, N, ...)`` rollout arrays (``lax.scan`` output) -> data set ``(N, T, ...)``."""
    tr = Transitions.make(obs, act, next_obs, valid)
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tr)


def init_model_state(
    rng: Array, data: Transitions, cfg: GrBALConfig | ReBALConfig
) -> GrBALState | ReBALState:
    """Fresh model state (normaliser from ``data``) for the config's algorithm."""
    norm = compute_normalizer(data)
    S, A = data.obs.shape[-1], data.act.shape[-1]
    if isinstance(cfg, GrBALConfig):
        return init_grbal_state(rng, norm, cfg, S, A)
    if isinstance(cfg, ReBALConfig):
        return init_rebal_state(rng, norm, cfg, S, A)
    raise TypeError(f"unknown config type {type(cfg).__name__}")


def fit_iteration(
    state: GrBALState | ReBALState, data: Transitions, cfg: GrBALConfig | ReBALConfig
) -> tuple[GrBALState | ReBALState, dict]:
    """One refit on the aggregated data set ``(num_traj, T, ...)`` (jitted inside).

    The lead's loop: collect with the current controller -> append to the data set -> call
    this -> rebuild the controller from ``state.params, state.norm``.
    """
    if isinstance(cfg, GrBALConfig) and isinstance(state, GrBALState):
        return grbal_fit_iteration(state, data, cfg)
    if isinstance(cfg, ReBALConfig) and isinstance(state, ReBALState):
        return rebal_fit_iteration(state, data, cfg)
    raise TypeError(f"config {type(cfg).__name__} does not match state {type(state).__name__}")
