"""Learned dynamics models shared by the GrBAL and ReBAL baselines.

:class:`DynamicsMLP` (normalised ``(s, a)`` -> normalised ``Δs``), :func:`predict_next`,
:func:`rollout`, the :class:`Normalizer`, :func:`dynamics_loss`, and the trajectory data set
(:class:`Transitions` / :data:`Trajectories`) with its segment sampler :func:`sample_segments`.
Data conventions: docs/architecture.md ("Model-based baselines").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array
PredictFn = Callable[[Array, Array], Array]

#: Floor on per-dimension std: constant dims (e.g. a locked joint's velocity) normalise to 0.
MIN_STD = 1e-3


@struct.dataclass
class Transitions:
    """A batch of transitions ``(..., S)``, ``(..., A)``, ``(..., S)`` and a ``(...)`` mask.

    ``episode`` (optional, ``(...)`` int32): episode number within a trajectory row (see
    :func:`sample_segments`); ``None`` means each row is one episode.
    """

    obs: Array
    act: Array
    next_obs: Array
    valid: Array
    episode: Array | None = None

    @staticmethod
    def make(
        obs: Array,
        act: Array,
        next_obs: Array,
        valid: Array | None = None,
        episode: Array | None = None,
    ) -> Transitions:
        """Build from arrays; ``valid`` defaults to all ones, ``episode`` to None."""
        obs, act, next_obs = jnp.asarray(obs), jnp.asarray(act), jnp.asarray(next_obs)
        if valid is None:
            valid = jnp.ones(obs.shape[:-1], jnp.float32)
        if episode is not None:
            episode = jnp.asarray(episode, jnp.int32)
        return Transitions(obs, act, next_obs, jnp.asarray(valid, jnp.float32), episode)


#: Trajectory data set: ``Transitions`` with leading axes ``(num_traj, T)``.
Trajectories = Transitions


@struct.dataclass
class Normalizer:
    """Per-dimension mean/std of observations, actions and state deltas."""

    obs_mean: Array
    obs_std: Array
    act_mean: Array
    act_std: Array
    delta_mean: Array
    delta_std: Array

    @staticmethod
    def identity(obs_dim: int, act_dim: int) -> Normalizer:
        """Zero mean / unit std normaliser (no-op)."""
        zs, os_ = jnp.zeros(obs_dim), jnp.ones(obs_dim)
        return Normalizer(zs, os_, jnp.zeros(act_dim), jnp.ones(act_dim), zs, os_)


def compute_normalizer(data: Transitions, min_std: float = MIN_STD) -> Normalizer:
    """Mean/std of ``s``, ``a`` and ``Δs`` over all valid transitions of ``data`` (any shape)."""
    S, A = data.obs.shape[-1], data.act.shape[-1]
    w = data.valid.reshape(-1, 1).astype(jnp.float32)
    n = jnp.maximum(w.sum(), 1.0)

    def stats(x: Array) -> tuple[Array, Array]:
        x = x.reshape(-1, x.shape[-1]).astype(jnp.float32)
        mean = (w * x).sum(0) / n
        var = (w * (x - mean) ** 2).sum(0) / n
        return mean, jnp.maximum(jnp.sqrt(var), min_std)

    om, os_ = stats(data.obs.reshape(-1, S))
    am, as_ = stats(data.act.reshape(-1, A))
    dm, ds = stats((data.next_obs - data.obs).reshape(-1, S))
    return Normalizer(om, os_, am, as_, dm, ds)


def normalize_inputs(norm: Normalizer, s: Array, a: Array) -> Array:
    """Concatenate normalised ``s`` and ``a`` -> ``(..., S + A)``."""
    return jnp.concatenate(
        [(s - norm.obs_mean) / norm.obs_std, (a - norm.act_mean) / norm.act_std], axis=-1
    )


def normalize_delta(norm: Normalizer, s: Array, s_next: Array) -> Array:
    """Normalised target ``(Δs - mean) / std``."""
    return (s_next - s - norm.delta_mean) / norm.delta_std


def denormalize_delta(norm: Normalizer, d: Array) -> Array:
    """Inverse of :func:`normalize_delta` (without adding ``s``)."""
    return d * norm.delta_std + norm.delta_mean


class DynamicsMLP(nn.Module):
    """MLP ``(s_n, a_n) -> Δs_n``; ``hidden=()`` gives a linear model (used in tests)."""

    hidden: Sequence[int]
    out_dim: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, name=f"hidden_{i}")(x))
        return nn.Dense(self.out_dim, name="out")(x)


def init_dynamics(
    rng: Array, obs_dim: int, act_dim: int, hidden: Sequence[int] = (512, 512)
) -> dict:
    """Initialise MLP params (flax ``{'params': ...}`` dict)."""
    model = DynamicsMLP(tuple(hidden), obs_dim)
    return model.init(rng, jnp.zeros((1, obs_dim + act_dim)))


def _module_from_params(params: dict) -> DynamicsMLP:
    """Rebuild the (static) module from parameter shapes, so functions take only ``params``."""
    p = params["params"]
    n_hidden = sum(1 for k in p if k.startswith("hidden_"))
    hidden = tuple(int(p[f"hidden_{i}"]["kernel"].shape[-1]) for i in range(n_hidden))
    return DynamicsMLP(hidden, int(p["out"]["kernel"].shape[-1]))


def apply_mlp(params: dict, x: Array) -> Array:
    """Raw MLP forward pass on normalised inputs ``(..., S + A) -> (..., S)``."""
    return _module_from_params(params).apply(params, x)


def predict_next(params: dict, norm: Normalizer, s: Array, a: Array) -> Array:
    """One-step prediction ``s' = s + denorm(MLP(norm(s, a)))`` for ``(..., S)``, ``(..., A)``."""
    d = apply_mlp(params, normalize_inputs(norm, s, a))
    return s + denormalize_delta(norm, d)


def dynamics_loss(params: dict, norm: Normalizer, batch: Transitions) -> Array:
    """Masked MSE on normalised ``Δs`` (mean over valid transitions and state dims)."""
    pred = apply_mlp(params, normalize_inputs(norm, batch.obs, batch.act))
    target = normalize_delta(norm, batch.obs, batch.next_obs)
    per = jnp.mean((pred - target) ** 2, axis=-1)
    return jnp.sum(per * batch.valid) / jnp.maximum(jnp.sum(batch.valid), 1.0)


def rollout_fn(predict_fn: PredictFn, s0: Array, actions: Array) -> Array:
    """Roll ``predict_fn`` over ``actions (N, H, A)`` from ``s0 (N, S)`` -> states ``(N, H, S)``.

    ``states[:, t]`` is the prediction *after* applying ``actions[:, t]`` (i.e. s_{t+1}).
    """

    def step(s: Array, a: Array) -> tuple[Array, Array]:
        s1 = predict_fn(s, a)
        return s1, s1

    _, states = jax.lax.scan(step, s0, jnp.swapaxes(actions, 0, 1))
    return jnp.swapaxes(states, 0, 1)


def rollout(params: dict, norm: Normalizer, s0: Array, actions: Array) -> Array:
    """Multi-step MLP rollout: ``s0 (N, S)``, ``actions (N, H, A)`` -> ``(N, H, S)``."""
    return rollout_fn(lambda s, a: predict_next(params, norm, s, a), s0, actions)


def sample_segments(rng: Array, data: Transitions, batch_size: int, length: int) -> Transitions:
    """Random contiguous segments ``(batch_size, length, ...)`` from ``(num_traj, T, ...)``.

    Trajectory index and start ``∈ [0, T - length]`` are uniform; segments never cross rows,
    so each segment belongs to one task. ``length`` must be ``<= T`` (checked statically).

    With ``data.episode`` set, rows are drawn uniformly among those holding at least one valid
    transition, and transitions of a segment whose episode differs from the segment's first
    transition's are marked invalid (a segment never mixes tasks across an auto-reset).
    """
    num_traj, T = data.valid.shape[:2]
    if length > T:
        raise ValueError(f"segment length {length} exceeds trajectory length T={T}")
    k1, k2 = jax.random.split(rng)
    if data.episode is None:
        idx = jax.random.randint(k1, (batch_size,), 0, num_traj)
    else:
        filled = jnp.sum(data.valid, axis=1) > 0
        logits = jnp.where(filled | ~jnp.any(filled), 0.0, -jnp.inf)
        idx = jax.random.categorical(k1, logits, shape=(batch_size,))
    start = jax.random.randint(k2, (batch_size,), 0, T - length + 1)
    offs = start[:, None] + jnp.arange(length)[None, :]
    seg = jax.tree.map(lambda x: x[idx[:, None], offs], data)
    if seg.episode is not None:
        same = (seg.episode == seg.episode[:, :1]).astype(seg.valid.dtype)
        seg = seg.replace(valid=seg.valid * same)
    return seg
