"""On-device replay buffers keyed by task, and the context sampler S_c (docs/method.md §5).

:class:`ReplayBuffer` (one ring buffer per task, of :class:`Transition` s or of exploration
:class:`Window` s), :func:`replay_insert`, :func:`replay_sample`, and the two forms of S_c,
:func:`sample_window_context` and :func:`sample_recent_context`. Pure and jittable, with static
shapes. Slot layout and sampling rules: docs/architecture.md ("Replay and context").
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


@struct.dataclass
class Transition:
    """One (or a batch of) transition(s). ``terminated``: 1.0 on a true termination (no
    bootstrap); a time-limit truncation stores 0.0 (bootstrap through it).

    Shapes: obs/next_obs ``(..., obs)``, action ``(..., action)``, reward/terminated ``(...)``.
    """

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    terminated: Array


@struct.dataclass
class Window:
    """The first ``W`` transitions of one environment's episode: an encoder context.
    ``transitions`` fields ``(..., W, ...)``; ``length`` ``(...)`` int32, the number of valid
    leading transitions (an episode that ended early fills fewer)."""

    transitions: Transition
    length: Array


@struct.dataclass
class ReplayBuffer:
    """Per-task ring buffers. ``data`` (a :class:`Transition`, or a :class:`Window` per item)
    has leaves ``(num_tasks, capacity, ...)``; ``insert_pos`` and ``size`` are ``(num_tasks,)``
    int32."""

    data: Transition | Window
    insert_pos: Array
    size: Array

    @property
    def num_tasks(self) -> int:
        return self.insert_pos.shape[0]

    @property
    def capacity(self) -> int:
        return jax.tree_util.tree_leaves(self.data)[0].shape[1]


def replay_init(
    num_tasks: int, capacity: int, obs_size: int, action_size: int, dtype: jnp.dtype = jnp.float32
) -> ReplayBuffer:
    """Empty buffer: ``num_tasks`` ring buffers of ``capacity`` transitions each."""
    for name, value in (
        ("num_tasks", num_tasks),
        ("capacity", capacity),
        ("obs_size", obs_size),
        ("action_size", action_size),
    ):
        if int(value) <= 0:
            raise ValueError(f"replay_init: {name} must be a positive int, got {value!r}")
    data = empty_transitions((num_tasks, capacity), obs_size, action_size, dtype)
    zeros = jnp.zeros((num_tasks,), jnp.int32)
    return ReplayBuffer(data=data, insert_pos=zeros, size=zeros)


def empty_transitions(
    lead: tuple[int, ...], obs_size: int, action_size: int, dtype: jnp.dtype = jnp.float32
) -> Transition:
    """All-zero transitions with leading shape ``lead``."""
    return Transition(
        obs=jnp.zeros(lead + (obs_size,), dtype),
        action=jnp.zeros(lead + (action_size,), dtype),
        reward=jnp.zeros(lead, dtype),
        next_obs=jnp.zeros(lead + (obs_size,), dtype),
        terminated=jnp.zeros(lead, dtype),
    )


def windows_init(
    num_tasks: int, capacity: int, window_steps: int, obs_size: int, action_size: int
) -> ReplayBuffer:
    """Empty per-task ring buffers of ``capacity`` windows of ``window_steps`` transitions."""
    for name, value in (("num_tasks", num_tasks), ("capacity", capacity)):
        if int(value) <= 0:
            raise ValueError(f"windows_init: {name} must be a positive int, got {value!r}")
    if int(window_steps) < 0:
        raise ValueError(f"windows_init: window_steps must be >= 0, got {window_steps!r}")
    data = Window(
        transitions=empty_transitions((num_tasks, capacity, window_steps), obs_size, action_size),
        length=jnp.zeros((num_tasks, capacity), jnp.int32),
    )
    zeros = jnp.zeros((num_tasks,), jnp.int32)
    return ReplayBuffer(data=data, insert_pos=zeros, size=zeros)


def replay_insert(
    buffer: ReplayBuffer, task_id: Array, transitions: Transition | Window, valid: Array
) -> ReplayBuffer:
    """Insert E items (transitions, or windows into a window buffer) from E parallel envs, env e
    into task ``task_id[e]``'s ring buffer.

    Several envs may write to the same task in one call: env e's slot is the task's insert
    pointer plus the number of *valid* envs before e with the same task (an exclusive
    cumulative count), so envs keep their index order inside a task. Transitions with
    ``valid == False`` or a task id outside ``[0, num_tasks)`` (e.g. -1) are skipped and do not
    advance the pointer. If more than ``capacity`` envs hit one task in one call, only the last
    ``capacity`` of them are kept (what sequential insertion would leave).

    task_id ``(E,)`` int; transitions leaves ``(E, ...)``; valid ``(E,)`` bool.
    """
    num_tasks, capacity = buffer.num_tasks, buffer.capacity
    task_id = task_id.astype(jnp.int32)
    valid = valid.astype(bool) & (task_id >= 0) & (task_id < num_tasks)
    onehot = (task_id[:, None] == jnp.arange(num_tasks)[None, :]) & valid[:, None]  # (E, T)
    onehot_i = onehot.astype(jnp.int32)
    counts = jnp.sum(onehot_i, axis=0)  # (T,)
    safe_task = jnp.clip(task_id, 0, num_tasks - 1)
    # exclusive cumulative count of valid envs of the same task before env e
    rank = jnp.take_along_axis(jnp.cumsum(onehot_i, axis=0), safe_task[:, None], axis=1)[:, 0] - 1
    keep = valid & (rank >= counts[safe_task] - capacity)
    slot = (buffer.insert_pos[safe_task] + rank) % capacity
    row = jnp.where(keep, safe_task, num_tasks)  # out of range -> dropped by the scatter

    def put(dst: Array, src: Array) -> Array:
        return dst.at[row, slot].set(src.astype(dst.dtype), mode="drop")

    data = jax.tree_util.tree_map(put, buffer.data, transitions)
    return ReplayBuffer(
        data=data,
        insert_pos=(buffer.insert_pos + counts) % capacity,
        size=jnp.minimum(buffer.size + counts, capacity),
    )


def _gather(buffer: ReplayBuffer, task_ids: Array, slots: Array) -> Any:
    """slots ``(T', B)`` of tasks ``task_ids (T',)`` -> items with leaves ``(T', B, ...)``."""
    rows = task_ids[:, None]
    return jax.tree_util.tree_map(lambda x: x[rows, slots], buffer.data)


def replay_sample(buffer: ReplayBuffer, rng: Array, task_ids: Array, batch_size: int) -> Transition:
    """Uniform sample (with replacement) of ``batch_size`` transitions from the filled part of
    each listed task. task_ids ``(T',)`` -> fields ``(T', batch_size, ...)``. A task must hold
    at least one transition (an empty task returns slot 0, i.e. zeros)."""
    task_ids = task_ids.astype(jnp.int32)
    size = jnp.maximum(buffer.size[task_ids], 1)
    slots = jax.random.randint(rng, (task_ids.shape[0], batch_size), 0, size[:, None])
    return _gather(buffer, task_ids, slots)


def replay_sample_recent(
    buffer: ReplayBuffer, rng: Array, task_ids: Array, num: int, recent_window: int
) -> Transition:
    """S_c: ``num`` transitions per task drawn uniformly (with replacement) from that task's
    ``min(recent_window, size)`` newest transitions. Fields ``(T', num, ...)``."""
    task_ids = task_ids.astype(jnp.int32)
    window = jnp.maximum(jnp.minimum(buffer.size[task_ids], recent_window), 1)
    age = jax.random.randint(rng, (task_ids.shape[0], num), 0, window[:, None])  # 0 = newest
    slots = (buffer.insert_pos[task_ids][:, None] - 1 - age) % buffer.capacity
    return _gather(buffer, task_ids, slots)


def sample_window_context(
    buffer: ReplayBuffer, rng: Array, task_ids: Array, use_next_obs: bool = True
) -> tuple[Array, Array]:
    """One stored :class:`Window` per listed task, drawn uniformly from that task's filled part,
    as encoder input: context ``(T', W, context_dim)`` and its validity mask ``(T', W)`` (all
    False for a task with no window yet, i.e. the prior)."""
    task_ids = task_ids.astype(jnp.int32)
    size = buffer.size[task_ids]
    slots = jax.random.randint(rng, (task_ids.shape[0], 1), 0, jnp.maximum(size, 1)[:, None])
    window: Window = _gather(buffer, task_ids, slots)
    tr = jax.tree_util.tree_map(lambda x: x[:, 0], window.transitions)
    steps = tr.reward.shape[-1]
    length = jnp.where(size > 0, window.length[:, 0], 0)
    mask = jnp.arange(steps)[None, :] < length[:, None]
    context = transition_to_context(
        tr.obs, tr.action, tr.reward, tr.next_obs if use_next_obs else None
    )
    return context, mask


def transition_to_context(
    obs: Array, action: Array, reward: Array, next_obs: Array | None = None
) -> Array:
    """Encoder input c_n = concat(s, a, r[, s']) along the last axis; reward is ``(...)``."""
    parts = [obs, action, reward[..., None].astype(obs.dtype)]
    if next_obs is not None:
        parts.append(next_obs)
    return jnp.concatenate(parts, axis=-1)


def sample_recent_context(
    buffer: ReplayBuffer,
    rng: Array,
    task_ids: Array,
    context_size: int,
    recent_window: int,
    use_next_obs: bool = True,
) -> Array:
    """S_c as encoder input: ``(T', context_size, context_dim)`` from each task's recent
    ``recent_window`` transitions (see ``replay_sample_recent``)."""
    tr = replay_sample_recent(buffer, rng, task_ids, context_size, recent_window)
    return transition_to_context(
        tr.obs, tr.action, tr.reward, tr.next_obs if use_next_obs else None
    )
