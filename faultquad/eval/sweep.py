"""One source's whole sweep — every lock x seed x episode — as one jitted program (or one
sharded over devices), and the Table III criteria of its episodes.

The scored episode (:func:`make_episode_fn`) runs any :class:`~faultquad.eval.agents.Agent`
the same way; docs/architecture.md (Evaluation) describes the keys, seeds and protocols.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.eval import metrics
from faultquad.eval.agents import Agent, EvaluationError, Protocol, run_episode
from faultquad.eval.sources import PolicySource
from faultquad.training import distributed

_SWEEP_CACHE: dict[Hashable, tuple[fq_env.FaultQuadEnv, Callable[..., Any]]] = {}


def make_episode_fn(
    agent: Agent, env: Any, record_qpos: bool = False, record_reward: bool = False
) -> Callable[[Any, Any, jax.Array], dict[str, jax.Array]]:
    """``(params, fault, key) -> record`` of one scored episode of ``agent``, with the
    adaptation its ``init`` does first.

    ``jax.random.split(key, 5)``: the first three keys go to ``agent.init`` (an exploration
    episode's reset, z and steps), the fourth resets the scored episode, the fifth steps it.
    ``record_reward`` adds the env's weighted reward terms ``"reward/<term>"`` (T,) of the
    scored episode, 0 after it ended, and ``"valid"`` (T,), its steps before the end."""
    n_steps = env.episode_steps

    def episode(params: Any, fault: Any, key: jax.Array) -> dict[str, jax.Array]:
        *k_init, k_reset, k_scored = jax.random.split(key, 5)
        carry, extras = agent.init(params, fault, k_init)

        def act(c, state, k):
            return agent.act(params, c, state, k)

        def observe(c, state, action, stepped, valid):
            terms = None
            if record_reward:
                terms = {
                    k: jnp.where(valid, v, 0.0)
                    for k, v in stepped.metrics.items()
                    if k.startswith("reward/")
                }
            return agent.observe(params, c, state, action, stepped, valid), terms

        s0 = env.reset(k_reset, fault)
        rec, last = run_episode(env, s0, n_steps, act, observe, carry, k_scored, record_qpos)
        terms = rec.pop("out")
        valid = rec.pop("valid")
        if record_reward:
            rec.update(terms, valid=valid)
        rec.update(extras)
        rec.update(agent.finish(params, last))
        return rec

    return episode


def _build(
    source: PolicySource,
    env_config: fq_env.EnvConfig,
    protocol: Protocol,
    record_qpos: bool,
    record_reward: bool,
) -> tuple[fq_env.FaultQuadEnv, Callable[..., Any]]:
    env = fq_env.FaultQuadEnv(env_config)
    agent = source.agent.make_agent(env, protocol)
    return env, make_episode_fn(agent, env, record_qpos, record_reward)


def batched_episode_fn(
    source: PolicySource,
    env_config: fq_env.EnvConfig,
    protocol: Protocol,
    record_qpos: bool,
    record_reward: bool = False,
) -> tuple[fq_env.FaultQuadEnv, Callable[..., Any]]:
    """``(env, f)``, ``f(params, faults (M, 12), keys (S, M)) -> records (S, M, ...)``: a vmap
    over seeds of a vmap over items (one lock and one episode key each) of
    :func:`make_episode_fn`, not jitted (:func:`sweep_fn` jits it)."""
    env, ep = _build(source, env_config, protocol, record_qpos, record_reward)
    over_m = jax.vmap(ep, in_axes=(None, 0, 0))
    return env, jax.vmap(over_m, in_axes=(source.agent.seed_axes, None, 0))


def flatten_lock_episode(fault: Any, keys: jax.Array, multiple: int = 1) -> tuple[Any, jax.Array]:
    """Faults ``(L, ...)`` and keys ``(S, E)`` as the items of :func:`batched_episode_fn`:
    faults ``(M, ...)`` and keys ``(S, M)``, lock-major (item ``l * E + e``), ``M`` = L * E
    padded to a multiple of ``multiple`` by repeating the last item."""
    num_locks = jax.tree.leaves(fault)[0].shape[0]
    episodes = keys.shape[1]
    m = num_locks * episodes
    idx = np.minimum(np.arange(distributed.pad_to_multiple(m, multiple)), m - 1)
    fault_m = jax.tree.map(lambda x: jnp.asarray(x)[idx // episodes], fault)
    return fault_m, jnp.asarray(keys)[:, idx % episodes]


def sweep_fn(
    source: PolicySource,
    env_config: fq_env.EnvConfig,
    protocol: Protocol,
    record_qpos: bool,
    num_devices: int = 1,
    record_reward: bool = False,
) -> tuple[fq_env.FaultQuadEnv, Callable[..., Any]]:
    """``(env, sweep)``, the jitted sweep ``(params, faults (L, 12), keys (S, E))`` -> numpy
    records ``(L, S, E, ...)`` (``params`` with a leading seed axis on
    ``source.agent.seed_axes``).

    Inside: a vmap over seeds of a vmap over the flattened lock x episode axis of
    :func:`make_episode_fn` (two vmap levels, not three: tracing the episode's scans costs
    about twice as much per level). ``num_devices`` > 1 pads that axis to a multiple of the
    device count and splits it over a mesh (params replicated). Cached on what it depends on
    (``agent.program_key``), so a run and its export share one compiled program."""
    key = (num_devices, source.agent.program_key(protocol), env_config, record_qpos, record_reward)
    if key not in _SWEEP_CACHE:
        env, over_s = batched_episode_fn(source, env_config, protocol, record_qpos, record_reward)
        if num_devices > 1:
            mesh = distributed.make_mesh(num_devices)
            rep = distributed.replicated_sharding(mesh)
            items = jax.sharding.NamedSharding(mesh, distributed.sharded_spec(0))
            per_seed = jax.sharding.NamedSharding(mesh, distributed.sharded_spec(1))
            jitted = jax.jit(over_s, in_shardings=(rep, items, per_seed), out_shardings=per_seed)
        else:
            jitted = jax.jit(over_s)

        def run(params: Any, fault: Any, keys: jax.Array) -> dict[str, np.ndarray]:
            num_locks = jax.tree.leaves(fault)[0].shape[0]
            num_seeds, episodes = keys.shape[:2]
            m = num_locks * episodes
            fault_m, keys_m = flatten_lock_episode(fault, keys, num_devices)
            out = distributed.to_host(jitted(params, fault_m, keys_m))

            def unflatten(x):
                x = np.asarray(x)[:, :m].reshape((num_seeds, num_locks, episodes) + x.shape[2:])
                return np.swapaxes(x, 0, 1)

            return jax.tree.map(unflatten, out)

        _SWEEP_CACHE[key] = (env, run)
    return _SWEEP_CACHE[key]


def episode_keys(seed: int, num_seeds: int, episodes: int) -> jax.Array:
    """``(S, E)`` keys: ``fold_in(fold_in(PRNGKey(seed), s), e)`` (shared by locks, sources)."""
    base = jax.random.PRNGKey(seed)
    return jnp.stack(
        [
            jnp.stack([jax.random.fold_in(jax.random.fold_in(base, s), e) for e in range(episodes)])
            for s in range(num_seeds)
        ]
    )


def seed_params(source: PolicySource, num_seeds: int) -> Any:
    """The source's params for ``num_seeds`` seed slots: its first trained seeds, or (one
    trained seed) that one broadcast; shared leaves (``seed_axes`` None) as they are."""
    if source.num_trained_seeds > 1:
        take = lambda x: jnp.asarray(x)[:num_seeds]  # noqa: E731
    else:
        take = lambda x: jnp.broadcast_to(jnp.asarray(x)[:1], (num_seeds,) + x.shape[1:])  # noqa: E731

    def one(axis: int | None, tree: Any) -> Any:
        return jax.tree.map(jnp.asarray if axis is None else take, tree)

    return jax.tree.map(one, source.agent.seed_axes, source.params, is_leaf=lambda x: x is None)


@dataclass
class SweepResult:
    """Everything one source's sweep produced (numpy arrays, axes (lock, seed, episode, ...))."""

    source: PolicySource
    locks: tuple[str, ...]
    records: dict[str, np.ndarray]
    per_episode: dict[str, dict[str, np.ndarray]]  # {lock: {criterion: (S, E)}}
    num_seeds: int
    episodes: int
    n_steps: int
    duration: float
    v_d: float
    wall_s: float
    seed_axis: str


def evaluate_source(
    source: PolicySource,
    fault_set: faults.FaultSet,
    seeds: int = 3,
    episodes: int = 64,
    protocol: Protocol | None = None,
    episode_length: float | None = None,
    seed: int = 0,
    record_qpos: bool = False,
    num_devices: int = 1,
    record_reward: bool = False,
) -> SweepResult:
    """Run one source's whole sweep (one jitted call) and compute the Table III criteria.

    ``num_devices`` > 1 (0: all) shards the sweep over that many devices (:func:`sweep_fn`);
    ``record_reward`` keeps the reward terms in ``records`` (:func:`make_episode_fn`)."""
    if seeds < 1 or episodes < 1:
        raise EvaluationError(f"seeds and episodes must be >= 1, got {seeds}, {episodes}")
    protocol = protocol or Protocol()
    env_config = source.env_config
    if episode_length is not None:
        env_config = dataclasses.replace(env_config, episode_length_s=float(episode_length))
    t0 = time.time()
    try:
        num_devices = distributed.resolve_num_devices(num_devices)
    except ValueError as e:
        raise EvaluationError(f"--devices: {e}") from None
    env, fn = sweep_fn(source, env_config, protocol, record_qpos, num_devices, record_reward)
    if source.num_trained_seeds > 1:
        n_seeds = min(seeds, source.num_trained_seeds)
        seed_axis = f"trained seeds 0..{n_seeds - 1}"
    else:
        n_seeds = seeds
        seed_axis = f"evaluation rng seeds (one {source.agent.noun})"
    params = seed_params(source, n_seeds)
    keys = episode_keys(seed, n_seeds, episodes)
    out = fn(params, fault_set.faults, keys)
    records = {k: np.asarray(v) for k, v in jax.block_until_ready(out).items()}
    n_steps = env.episode_steps
    duration = n_steps * env_config.ctrl_dt
    v_d = env_config.target_velocity
    per_ep = metrics.episode_metrics(
        records["xy"], records["yaw"], records["fallen"], v_d=v_d, duration=duration
    )
    per_episode = {
        lock: {crit: np.asarray(v[i]) for crit, v in per_ep.items()}
        for i, lock in enumerate(fault_set.names)
    }
    return SweepResult(
        source=source, locks=tuple(fault_set.names), records=records, per_episode=per_episode,
        num_seeds=n_seeds, episodes=episodes, n_steps=n_steps, duration=duration, v_d=v_d,
        wall_s=time.time() - t0, seed_axis=seed_axis,
    )  # fmt: skip
