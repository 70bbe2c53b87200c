"""Per-task replay: batched multi-env inserts, skipping, wrap-around, sampling regions, S_c."""

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.agents.pearl.replay import (
    Transition,
    Window,
    replay_init,
    replay_insert,
    replay_sample,
    replay_sample_recent,
    sample_recent_context,
    sample_window_context,
    transition_to_context,
    windows_init,
)

OBS, ACT = 3, 2


def _transitions(ids):
    """Transitions whose every field encodes an integer id (obs = id, reward = id, ...)."""
    ids = jnp.asarray(ids, jnp.float32)
    return Transition(
        obs=jnp.repeat(ids[:, None], OBS, 1),
        action=jnp.repeat(-ids[:, None], ACT, 1),
        reward=ids,
        next_obs=jnp.repeat(ids[:, None] + 0.5, OBS, 1),
        terminated=(ids % 2 == 0).astype(jnp.float32),
    )


_insert = jax.jit(replay_insert)


def _sequential_reference(num_tasks, capacity, calls):
    """Python reference: insert envs one at a time in index order."""
    slots = [[None] * capacity for _ in range(num_tasks)]
    pos, size = [0] * num_tasks, [0] * num_tasks
    for task_id, ids, valid in calls:
        for t, i, v in zip(task_id, ids, valid, strict=True):
            if not v or not 0 <= t < num_tasks:
                continue
            slots[t][pos[t]] = i
            pos[t] = (pos[t] + 1) % capacity
            size[t] = min(size[t] + 1, capacity)
    return slots, pos, size


def test_many_envs_same_task_keep_order_and_skip_invalid():
    buf = replay_init(3, 8, OBS, ACT)
    task_id = jnp.array([1, 1, 0, 1, 2, 1, 0, -1])
    valid = jnp.array([True, True, True, False, True, True, True, True])
    ids = np.arange(10, 18)
    buf = _insert(buf, task_id, _transitions(ids), valid)
    np.testing.assert_array_equal(buf.size, [2, 3, 1])
    np.testing.assert_array_equal(buf.insert_pos, [2, 3, 1])
    # task 1 got envs 0, 1, 5 (env 3 invalid) in env order
    np.testing.assert_array_equal(buf.data.reward[1, :3], [10, 11, 15])
    np.testing.assert_array_equal(buf.data.reward[0, :2], [12, 16])
    np.testing.assert_array_equal(buf.data.reward[2, :1], [14])
    np.testing.assert_array_equal(buf.data.obs[1, 2], [15, 15, 15])
    np.testing.assert_array_equal(buf.data.action[1, 2], [-15, -15])
    np.testing.assert_array_equal(buf.data.next_obs[1, 2], [15.5] * 3)
    np.testing.assert_array_equal(buf.data.terminated[1, :3], [1, 0, 0])
    # the invalid one (13) and the out-of-range task (17) are nowhere
    assert not np.any(np.isin(np.asarray(buf.data.reward), [13, 17]))
    # untouched slots stay zero
    assert np.all(np.asarray(buf.data.reward[1, 3:]) == 0)


def test_wrap_around_matches_sequential_insertion():
    num_tasks, capacity, num_envs = 2, 5, 6
    rng = np.random.default_rng(0)
    buf = replay_init(num_tasks, capacity, OBS, ACT)
    calls = []
    next_id = 1
    for _ in range(6):
        task_id = rng.integers(0, num_tasks, size=num_envs)
        valid = rng.random(num_envs) < 0.8
        ids = np.arange(next_id, next_id + num_envs)
        next_id += num_envs
        calls.append((task_id, ids, valid))
        buf = _insert(buf, jnp.asarray(task_id), _transitions(ids), jnp.asarray(valid))
    slots, pos, size = _sequential_reference(num_tasks, capacity, calls)
    np.testing.assert_array_equal(buf.insert_pos, pos)
    np.testing.assert_array_equal(buf.size, size)
    for t in range(num_tasks):
        want = [0 if s is None else s for s in slots[t]]
        np.testing.assert_array_equal(buf.data.reward[t], want)
    assert max(size) == capacity  # the test really wrapped around


def test_more_envs_than_capacity_in_one_call_keeps_last():
    buf = replay_init(1, 4, OBS, ACT)
    buf = _insert(buf, jnp.zeros(3, jnp.int32), _transitions([1, 2, 3]), jnp.ones(3, bool))
    ids = np.arange(10, 20)
    buf = _insert(buf, jnp.zeros(10, jnp.int32), _transitions(ids), jnp.ones(10, bool))
    slots, pos, size = _sequential_reference(
        1, 4, [([0] * 3, [1, 2, 3], [True] * 3), ([0] * 10, list(ids), [True] * 10)]
    )
    np.testing.assert_array_equal(buf.data.reward[0], slots[0])
    assert int(buf.insert_pos[0]) == pos[0] and int(buf.size[0]) == size[0] == 4
    assert sorted(np.asarray(buf.data.reward[0]).tolist()) == [16, 17, 18, 19]


def test_sample_only_from_filled_region():
    buf = replay_init(3, 50, OBS, ACT)
    # task 0: 7 transitions (ids 1..7); task 2: 50 + 13 (wrapped); task 1: 3
    buf = _insert(buf, jnp.zeros(7, jnp.int32), _transitions(np.arange(1, 8)), jnp.ones(7, bool))
    buf = _insert(buf, jnp.full(63, 2), _transitions(np.arange(100, 163)), jnp.ones(63, bool))
    buf = _insert(buf, jnp.ones(3, jnp.int32), _transitions([201, 202, 203]), jnp.ones(3, bool))
    batch = jax.jit(replay_sample, static_argnums=3)(
        buf, jax.random.PRNGKey(0), jnp.array([0, 2, 1, 0]), 400
    )
    assert batch.obs.shape == (4, 400, OBS) and batch.reward.shape == (4, 400)
    r = np.asarray(batch.reward)
    assert set(r[0].tolist()) == set(range(1, 8))  # all 7 seen, nothing else (no zeros)
    assert set(r[3].tolist()) <= set(range(1, 8))
    assert set(r[1].tolist()) <= set(range(113, 163)) and len(set(r[1].tolist())) > 40
    assert set(r[2].tolist()) == {201, 202, 203}
    # fields stay aligned
    np.testing.assert_array_equal(batch.obs[..., 0], batch.reward)
    np.testing.assert_array_equal(batch.next_obs[..., 0], batch.reward + 0.5)


def test_recent_context_only_from_last_window():
    buf = replay_init(2, 20, OBS, ACT)
    buf = _insert(buf, jnp.zeros(27, jnp.int32), _transitions(np.arange(1, 28)), jnp.ones(27, bool))
    buf = _insert(buf, jnp.ones(4, jnp.int32), _transitions([51, 52, 53, 54]), jnp.ones(4, bool))
    tr = jax.jit(replay_sample_recent, static_argnums=(3, 4))(
        buf, jax.random.PRNGKey(1), jnp.array([0, 1]), 300, 6
    )
    r = np.asarray(tr.reward)
    # task 0 wrapped: newest 6 are 22..27 (slots 1..6 after wrap + 0)
    assert set(r[0].tolist()) == set(range(22, 28))
    # task 1 has only 4 < window: all of them
    assert set(r[1].tolist()) == {51, 52, 53, 54}
    ctx = jax.jit(sample_recent_context, static_argnums=(3, 4))(
        buf, jax.random.PRNGKey(2), jnp.array([0, 1]), 64, 6
    )
    assert ctx.shape == (2, 64, OBS + ACT + 1 + OBS)
    # layout (s, a, r, s')
    np.testing.assert_array_equal(ctx[..., OBS + ACT], ctx[..., 0])
    np.testing.assert_array_equal(ctx[..., OBS], -ctx[..., 0])
    np.testing.assert_array_equal(ctx[..., -1], ctx[..., 0] + 0.5)
    assert set(np.asarray(ctx[0, :, 0]).tolist()) <= set(range(22, 28))
    ctx_no_next = jax.jit(sample_recent_context, static_argnums=(3, 4, 5))(
        buf, jax.random.PRNGKey(2), jnp.array([0]), 8, 6, False
    )
    assert ctx_no_next.shape == (1, 8, OBS + ACT + 1)


def test_transition_to_context_layout():
    c = transition_to_context(
        jnp.ones((2, 3)), jnp.full((2, 2), 2.0), jnp.full((2,), 3.0), jnp.full((2, 3), 4.0)
    )
    np.testing.assert_array_equal(c[0], [1, 1, 1, 2, 2, 3, 4, 4, 4])


def test_window_buffer_stores_whole_windows_and_samples_them_with_their_mask():
    """Windows are items of a per-task ring (inserted like transitions); a sampled context is
    one stored window of its task with the mask of its valid length; a task with no window
    gives an all-False mask (the prior)."""
    W = 3
    buf = windows_init(num_tasks=3, capacity=2, window_steps=W, obs_size=OBS, action_size=ACT)
    ids = jnp.arange(4 * W, dtype=jnp.float32).reshape(4, W) + 1.0  # window e: rows e*W+1..
    tr = jax.vmap(_transitions)(ids)
    windows = Window(transitions=tr, length=jnp.asarray([3, 1, 2, 3], jnp.int32))
    # env 0 -> task 0, env 1 -> task 0, env 2 -> task 1 (not valid), env 3 -> task 1
    buf = _insert(buf, jnp.asarray([0, 0, 1, 1]), windows, jnp.asarray([True, True, False, True]))
    assert np.asarray(buf.size).tolist() == [2, 1, 0]
    seen = {0: set(), 1: set()}
    for k in range(40):
        ctx, mask = sample_window_context(buf, jax.random.PRNGKey(k), jnp.arange(3), True)
        assert ctx.shape == (3, W, 2 * OBS + ACT + 1)
        assert not np.asarray(mask[2]).any()  # empty task: prior
        for t in (0, 1):
            first = int(ctx[t, 0, 0])  # the window's first row id
            e = (first - 1) // W
            seen[t].add(e)
            np.testing.assert_array_equal(
                ctx[t], transition_to_context(tr.obs[e], tr.action[e], tr.reward[e], tr.next_obs[e])
            )
            assert np.asarray(mask[t]).tolist() == [i < int(windows.length[e]) for i in range(W)]
    assert seen == {0: {0, 1}, 1: {3}}
