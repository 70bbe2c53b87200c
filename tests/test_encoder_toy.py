"""The context encoder learns, through the critic loss only (eq. 12-13), to tell two tasks with
opposite dynamics apart: x' = x + 0.3 k a with k = +1 (task 0) or k = -1 (task 1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.agents.pearl import (
    AgentConfig,
    init_training_state,
    make_networks_from_config,
    sgd_step,
)
from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.replay import (
    Transition,
    replay_init,
    replay_insert,
    replay_sample,
    sample_recent_context,
)

HORIZON, NUM_ENVS, STEP, NUM_TASKS = 20, 16, 0.3, 2
GAINS = jnp.array([1.0, -1.0])
ITERS, CAPACITY, N_CTX = 3000, 20_000, 16
HIDDEN = (32, 32)
# Test-specific choices: gamma 0.9 (fast critic convergence) and reward scale 25, so that the
# critic's task-dependent error outweighs the KL term (beta = 1, the paper's value). With
# rewards this small (|r| <= ~1.5) and reward scale 5 the posterior collapses to the prior.
CONFIG = AgentConfig(
    latent_size=2,
    encoder_hidden=HIDDEN,
    actor_hidden=HIDDEN,
    critic_hidden=HIDDEN,
    value_hidden=HIDDEN,
    batch_size=64,
    context_size=N_CTX,
    gamma=0.9,
    reward_scale=25.0,
    kl_beta=1.0,
    encoder_lr=1e-3,
    actor_lr=1e-3,
    critic_lr=1e-3,
    value_lr=1e-3,
)
NETWORKS = make_networks_from_config(1, 1, CONFIG)
TASK_OF_ENV = jnp.arange(NUM_ENVS) % NUM_TASKS


def env_step(x, a, k):
    x2 = x + STEP * k * a[..., 0]
    return x2, -jnp.abs(x2)


@jax.jit
def train(rng):
    rng, k_init, k_x = jax.random.split(rng, 3)
    state = init_training_state(NETWORKS, CONFIG, k_init)
    buffer = replay_init(NUM_TASKS, CAPACITY, 1, 1)
    x = jax.random.uniform(k_x, (NUM_ENVS,), minval=-1, maxval=1)
    tasks = jnp.arange(NUM_TASKS)

    def iteration(carry, _):
        state, buffer, x, t, rng = carry
        rng, k_act, k_reset, k_sgd, k_batch, k_ctx = jax.random.split(rng, 6)
        # exploratory data keeps every context informative about k
        a = jax.random.uniform(k_act, (NUM_ENVS, 1), minval=-1, maxval=1)
        x2, r = env_step(x, a, GAINS[TASK_OF_ENV])
        tr = Transition(x[:, None], a, r, x2[:, None], jnp.zeros(NUM_ENVS))
        buffer = replay_insert(buffer, TASK_OF_ENV, tr, jnp.ones(NUM_ENVS, bool))
        t = t + 1
        done = t >= HORIZON
        x = jnp.where(done, jax.random.uniform(k_reset, (NUM_ENVS,), minval=-1, maxval=1), x2)
        t = jnp.where(done, 0, t)
        batch = replay_sample(buffer, k_batch, tasks, CONFIG.batch_size)
        context = sample_recent_context(buffer, k_ctx, tasks, N_CTX, CAPACITY)
        state, metrics = sgd_step(NETWORKS, CONFIG, state, batch, context, k_sgd)
        return (state, buffer, x, t, rng), metrics

    carry = (state, buffer, x, jnp.zeros((), jnp.int32), rng)
    carry, metrics = jax.lax.scan(iteration, carry, None, length=ITERS)
    return carry[0], carry[1], metrics


def posterior_means(encoder_params, buffer, rng, per_task=100):
    ids = jnp.repeat(jnp.arange(NUM_TASKS), per_task)
    context = sample_recent_context(buffer, rng, ids, N_CTX, CAPACITY)
    mu, _ = nets.infer_posterior(NETWORKS, encoder_params, context)
    return np.asarray(mu), np.asarray(ids)


def nearest_mean_accuracy_and_separation(encoder_params, buffer):
    mu_fit, y_fit = posterior_means(encoder_params, buffer, jax.random.PRNGKey(10))
    mu_test, y_test = posterior_means(encoder_params, buffer, jax.random.PRNGKey(11))
    centres = np.stack([mu_fit[y_fit == c].mean(0) for c in range(NUM_TASKS)])
    pred = np.argmin(((mu_test[:, None] - centres[None]) ** 2).sum(-1), axis=1)
    spread = np.sqrt(np.mean([mu_fit[y_fit == c].var(0).sum() for c in range(NUM_TASKS)]))
    separation = np.linalg.norm(centres[0] - centres[1]) / (spread + 1e-8)
    return float((pred == y_test).mean()), float(separation)


def adapted_return(state, buffer, task, context_task):
    """Deterministic policy on `task` with z = posterior mean from `context_task`'s data."""
    context = sample_recent_context(
        buffer, jax.random.PRNGKey(3), jnp.array([context_task]), N_CTX, CAPACITY
    )
    mu, _ = nets.infer_posterior(NETWORKS, state.params.encoder, context)
    x0 = jnp.linspace(-1.0, 1.0, 41)

    def body(x, _):
        a = nets.policy_deterministic(NETWORKS, state.params.actor, x[:, None], mu)
        return env_step(x, a, GAINS[task])

    _, rewards = jax.lax.scan(body, x0, None, length=HORIZON)
    return float(rewards.sum(0).mean())


@pytest.mark.slow
def test_encoder_separates_tasks():
    state, buffer, metrics = train(jax.random.PRNGKey(0))
    init_state = init_training_state(NETWORKS, CONFIG, jax.random.PRNGKey(99))
    acc0, sep0 = nearest_mean_accuracy_and_separation(init_state.params.encoder, buffer)
    acc, sep = nearest_mean_accuracy_and_separation(state.params.encoder, buffer)
    assert acc > 0.9, (acc, acc0)
    assert sep > 3.0 and sep > 3.0 * sep0, (sep, sep0)
    # the posterior is informative, not the prior
    assert float(metrics["kl"][-200:].mean()) > 0.5
    # and the policy uses it: with its own task's z it does far better than with the other's
    for task in range(NUM_TASKS):
        own = adapted_return(state, buffer, task, task)
        other = adapted_return(state, buffer, task, 1 - task)
        assert own > other + 10.0, (task, own, other)
