"""Sampling-based MPC on a learned model: random shooting with optional CEM refinement.

:func:`plan` (one env) and :func:`plan_batched` (N envs) take the model (``predict_fn``, with an
optional recurrent ``model_carry``) and the reward (``reward_fn(s, a, s_next)``) as parameters;
pure, jittable and deterministic given the rng key. Signatures: docs/architecture.md ("MPC and
its reward").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

Array = jax.Array
RewardFn = Callable[[Array, Array, Array], Array]


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Planner settings. ``cem_iterations = 0`` is pure random shooting (GrBAL/ReBAL paper)."""

    num_candidates: int = 1000  # paper: 1000-2000
    horizon: int = 10  # paper: 10-20 steps
    cem_iterations: int = 0  # extra refinement rounds after the uniform round
    num_elites: int = 50
    cem_alpha: float = 0.1  # smoothing: mean <- alpha * mean + (1 - alpha) * elite_mean
    cem_min_std: float = 0.02  # floor on the sampling std per action dim
    discount: float = 1.0
    action_low: float = -1.0
    action_high: float = 1.0

    def __post_init__(self) -> None:
        for name in ("num_candidates", "horizon", "num_elites"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not isinstance(self.cem_iterations, int) or self.cem_iterations < 0:
            raise ValueError(f"cem_iterations must be an int >= 0, got {self.cem_iterations!r}")
        if self.cem_iterations > 0 and self.num_elites > self.num_candidates:
            raise ValueError("num_elites must be <= num_candidates")
        if not 0.0 <= self.cem_alpha < 1.0:
            raise ValueError(f"cem_alpha must be in [0, 1), got {self.cem_alpha}")
        if not 0.0 < self.discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {self.discount}")
        if not self.action_low < self.action_high:
            raise ValueError("action_low must be < action_high")


def _broadcast_carry(carry: Any, n: int) -> Any:
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), carry)


def score_sequences(
    predict_fn: Callable,
    reward_fn: RewardFn,
    s0: Array,
    actions: Array,
    discount: float = 1.0,
    model_carry: Any = None,
) -> Array:
    """Predicted discounted return of each sequence: ``s0 (S,)``, ``actions (C, H, A) -> (C,)``.

    Non-finite returns (diverged model rollouts) are mapped to ``-inf``.
    """
    C, H = actions.shape[:2]
    s = jnp.broadcast_to(s0, (C, s0.shape[-1]))
    stateful = model_carry is not None
    carry = _broadcast_carry(model_carry, C) if stateful else None

    def step(c: tuple, a: Array) -> tuple[tuple, Array]:
        s, mc, t = c
        if stateful:
            mc, s1 = predict_fn(mc, s, a)
        else:
            s1 = predict_fn(s, a)
        r = reward_fn(s, a, s1) * discount**t
        return (s1, mc, t + 1), r

    _, rs = jax.lax.scan(step, (s, carry, 0), jnp.swapaxes(actions, 0, 1))
    ret = rs.sum(0)
    return jnp.where(jnp.isfinite(ret), ret, -jnp.inf)


def best_of(returns: Array, actions: Array) -> tuple[Array, Array]:
    """``(best_sequence (H, A), best_return)`` by argmax (first index on ties)."""
    i = jnp.argmax(returns)
    return actions[i], returns[i]


def plan(
    rng: Array,
    s0: Array,
    predict_fn: Callable,
    reward_fn: RewardFn,
    cfg: MPCConfig,
    act_dim: int,
    model_carry: Any = None,
) -> tuple[Array, dict]:
    """Plan for one environment; returns ``(first action (A,), info)``.

    Round 0 samples ``num_candidates`` sequences uniformly in ``[low, high]^(H x A)``. Each of
    ``cem_iterations`` further rounds fits a diagonal Gaussian to the top ``num_elites``
    (smoothed by ``cem_alpha``) and resamples (clipped). The returned action is the first
    action of the best sequence found over all rounds. ``info``: ``best_return``, ``plan``.
    """
    C, H, A = cfg.num_candidates, cfg.horizon, act_dim
    lo, hi = cfg.action_low, cfg.action_high
    keys = jax.random.split(rng, cfg.cem_iterations + 1)
    acts = jax.random.uniform(keys[0], (C, H, A), minval=lo, maxval=hi)
    rets = score_sequences(predict_fn, reward_fn, s0, acts, cfg.discount, model_carry)
    best_seq, best_ret = best_of(rets, acts)

    if cfg.cem_iterations > 0:

        def elite_stats(rets: Array, acts: Array) -> tuple[Array, Array]:
            _, idx = jax.lax.top_k(rets, cfg.num_elites)
            el = acts[idx]
            return el.mean(0), el.std(0)

        mean, std = elite_stats(rets, acts)

        def body(c: tuple, key: Array) -> tuple[tuple, None]:
            mean, std, best_seq, best_ret = c
            eps = jax.random.normal(key, (C, H, A))
            acts = jnp.clip(mean + jnp.maximum(std, cfg.cem_min_std) * eps, lo, hi)
            rets = score_sequences(predict_fn, reward_fn, s0, acts, cfg.discount, model_carry)
            seq, ret = best_of(rets, acts)
            better = ret > best_ret
            best_seq = jnp.where(better, seq, best_seq)
            best_ret = jnp.where(better, ret, best_ret)
            m_new, s_new = elite_stats(rets, acts)
            a = cfg.cem_alpha
            return (a * mean + (1 - a) * m_new, a * std + (1 - a) * s_new, best_seq, best_ret), None

        (mean, std, best_seq, best_ret), _ = jax.lax.scan(
            body, (mean, std, best_seq, best_ret), keys[1:]
        )
    return best_seq[0], {"best_return": best_ret, "plan": best_seq}


def plan_batched(
    rng: Array,
    s0: Array,
    predict_fn: Callable,
    reward_fn: RewardFn,
    cfg: MPCConfig,
    act_dim: int,
) -> tuple[Array, dict]:
    """:func:`plan` for ``N`` environments sharing one model: ``s0 (N, S) -> actions (N, A)``."""
    keys = jax.random.split(rng, s0.shape[0])
    return jax.vmap(lambda k, s: plan(k, s, predict_fn, reward_fn, cfg, act_dim))(keys, s0)
