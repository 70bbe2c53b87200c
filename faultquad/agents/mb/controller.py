"""Glue between the GrBAL / ReBAL models, MPC and the training loop (env-agnostic).

:func:`grbal_act` / :func:`rebal_act` adapt + plan for ``N`` envs at once; :func:`array_hooks`
runs the controller (:func:`faultquad.agents.mb.train.make_mb_controller`) on one unbatched env;
:func:`init_model_state` and :func:`fit_iteration` serve training. Design: docs/architecture.md
("Model-based baselines", "Controller").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from faultquad.agents.mb.dynamics import Normalizer, Transitions, compute_normalizer, predict_next
from faultquad.agents.mb.grbal import (
    GrBALConfig,
    GrBALState,
    adapt_online,
    grbal_fit_iteration,
    history_clear,
    history_push,
    init_grbal_state,
)
from faultquad.agents.mb.mpc import MPCConfig, RewardFn, plan
from faultquad.agents.mb.rebal import (
    ReBALConfig,
    ReBALState,
    init_rebal_state,
    rebal_fit_iteration,
    rebal_predict,
    rebal_read_history,
    rebal_step,
)

Array = jax.Array


def _push_all(
    hist: Transitions,
    obs: Array,
    action: Array,
    next_obs: Array,
    done: Array,
    valid: Array | None = None,
) -> Transitions:
    """Record the real transitions ``(N, ...)`` in each env's FIFO (``next_obs`` pre-reset; ``valid
    = 0`` skips one), then clear the histories of envs with ``done = 1``."""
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
    reward_fn: RewardFn,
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


# ------------------------------------------------------------------------------------ ReBAL
def rebal_act(
    params: dict,
    norm: Normalizer,
    memory: Any,
    obs: Array,
    rng: Array,
    cfg: ReBALConfig,
    mpc_cfg: MPCConfig,
    reward_fn: RewardFn,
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


# ------------------------------------------------------------------------------- one env
def array_hooks(
    controller: Any,
) -> tuple[Callable[[], Any], Callable[..., Array], Callable[..., Any]]:
    """``(init, act, observe)`` of a controller (``faultquad.agents.mb.train.MBController``)
    for one unbatched env, its params (``MBParams``) as arguments: ``init() -> carry`` the
    empty memory; ``act(params, carry, obs, key) -> action (A,)``; ``observe(params, carry,
    obs, action, next_obs, valid) -> carry`` records the transition (skipped where ``valid``
    is False). The evaluation agent :func:`faultquad.eval.agents.mb_agent` and
    ``faultquad.play``'s ``MPCController`` run on them."""

    def init() -> Any:
        return controller.init(1)

    def act(params: Any, carry: Any, obs: Array, key: Array) -> Array:
        return controller.act(params, carry, obs[None], key)[0][0]

    def observe(
        params: Any, carry: Any, obs: Array, action: Array, next_obs: Array, valid: Array
    ) -> Any:
        v = jnp.asarray(valid, jnp.float32)[None]
        done = jnp.zeros_like(v)  # one episode: nothing to forget
        return controller.update(params, carry, obs[None], action[None], next_obs[None], done, v)

    return init, act, observe


# ------------------------------------------------------------------------------- data / fit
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
    this -> act with the new ``state.params, state.norm``.
    """
    if isinstance(cfg, GrBALConfig) and isinstance(state, GrBALState):
        return grbal_fit_iteration(state, data, cfg)
    if isinstance(cfg, ReBALConfig) and isinstance(state, ReBALState):
        return rebal_fit_iteration(state, data, cfg)
    raise TypeError(f"config {type(cfg).__name__} does not match state {type(state).__name__}")
