"""Plain SAC (latent_size 0) on a 1-D reach with a known optimum, using the package's replay
and sgd_step inside one jitted lax.scan (the same structure train.py uses)."""

import jax
import jax.numpy as jnp
import pytest

from faultquad.agents.pearl import (
    AgentConfig,
    init_training_state,
    make_networks_from_config,
    sgd_step,
)
from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.replay import Transition, replay_init, replay_insert, replay_sample

HORIZON, NUM_ENVS, STEP = 20, 16, 0.1
ITERS, RANDOM_ITERS = 2500, 200
HIDDEN = (32, 32)
CONFIG = AgentConfig(
    latent_size=0,
    actor_hidden=HIDDEN,
    critic_hidden=HIDDEN,
    value_hidden=HIDDEN,
    batch_size=128,
    actor_lr=1e-3,
    critic_lr=1e-3,
    value_lr=1e-3,
)
NETWORKS = make_networks_from_config(1, 1, CONFIG)


def env_step(x, a):
    """x' = x + 0.1 a, r = -|x' - goal|, goal = 0."""
    x2 = x + STEP * a[..., 0]
    return x2, -jnp.abs(x2)


def episode_return(policy, x0):
    def body(x, _):
        x2, r = env_step(x, policy(x[..., None]))
        return x2, r

    _, rewards = jax.lax.scan(body, x0, None, length=HORIZON)
    return rewards.sum(0).mean()


def random_return(rng, x0):
    def body(carry, _):
        x, k = carry
        k, ka = jax.random.split(k)
        x2, r = env_step(x, jax.random.uniform(ka, x.shape + (1,), minval=-1, maxval=1))
        return (x2, k), r

    _, rewards = jax.lax.scan(body, (x0, rng), None, length=HORIZON)
    return rewards.sum(0).mean()


@jax.jit
def train(rng):
    rng, k_init, k_x = jax.random.split(rng, 3)
    state = init_training_state(NETWORKS, CONFIG, k_init)
    buffer = replay_init(1, 20_000, 1, 1)
    x = jax.random.uniform(k_x, (NUM_ENVS,), minval=-1, maxval=1)
    task = jnp.zeros(NUM_ENVS, jnp.int32)

    def iteration(carry, i):
        state, buffer, x, t, rng = carry
        rng, k_act, k_reset, k_sgd, k_batch = jax.random.split(rng, 5)
        a_pi, _ = nets.policy_sample(NETWORKS, state.params.actor, x[:, None], None, k_act)
        a_rand = jax.random.uniform(k_act, (NUM_ENVS, 1), minval=-1, maxval=1)
        a = jnp.where(i < RANDOM_ITERS, a_rand, a_pi)
        x2, r = env_step(x, a)
        # time-limit ends are truncations: terminated = 0, bootstrap through them
        tr = Transition(x[:, None], a, r, x2[:, None], jnp.zeros(NUM_ENVS))
        buffer = replay_insert(buffer, task, tr, jnp.ones(NUM_ENVS, bool))
        t = t + 1
        done = t >= HORIZON
        x = jnp.where(done, jax.random.uniform(k_reset, (NUM_ENVS,), minval=-1, maxval=1), x2)
        t = jnp.where(done, 0, t)
        batch = replay_sample(buffer, k_batch, jnp.zeros(1, jnp.int32), CONFIG.batch_size)
        state, metrics = sgd_step(NETWORKS, CONFIG, state, batch, None, k_sgd)
        return (state, buffer, x, t, rng), metrics

    carry = (state, buffer, x, jnp.zeros((), jnp.int32), rng)
    carry, metrics = jax.lax.scan(iteration, carry, jnp.arange(ITERS))
    return carry[0], metrics


@pytest.mark.slow
def test_sac_solves_1d_reach():
    state, metrics = train(jax.random.PRNGKey(0))
    x0 = jnp.linspace(-1.0, 1.0, 41)
    learned = float(
        episode_return(
            lambda o: nets.policy_deterministic(NETWORKS, state.params.actor, o, None), x0
        )
    )
    optimum = float(episode_return(lambda o: jnp.clip(-o / STEP, -1.0, 1.0), x0))  # greedy
    rand = float(random_return(jax.random.PRNGKey(1), x0))
    assert optimum == pytest.approx(-1.5, abs=1e-3)
    assert rand < optimum - 5.0  # the task is not trivial
    score = (learned - rand) / (optimum - rand)
    assert score > 0.85, (learned, optimum, rand)
    assert learned > optimum - 1.0, (learned, optimum)
    # sane training signals
    assert bool(jnp.all(jnp.isfinite(metrics["loss/critic"])))
    assert float(metrics["loss/critic"][-100:].mean()) < float(metrics["loss/critic"][:100].mean())
    assert int(state.step) == ITERS
    assert float(metrics["kl"][-1]) == 0.0


def test_agent_config_validation_names_the_field():
    assert AgentConfig().latent_size == 5 and AgentConfig().kl_beta == 1.0
    assert AgentConfig(actor_hidden=[8, 8]).actor_hidden == (8, 8)  # lists accepted, hashable
    hash(AgentConfig())
    bad = [
        ({"latent_size": -1}, "latent_size"),
        ({"gamma": 1.0}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"actor_lr": 0.0}, "actor_lr"),
        ({"batch_size": 0}, "batch_size"),
        ({"critic_hidden": ()}, "critic_hidden"),
        ({"reward_scale": -5.0}, "reward_scale"),
        ({"kl_warmup_steps": -1}, "kl_warmup_steps"),
        ({"use_next_obs_in_context": 1}, "use_next_obs_in_context"),
        ({"initial_log_std": 3.0}, "initial_log_std"),  # above log_std_max
    ]
    for kwargs, field in bad:
        with pytest.raises(ValueError, match=f"AgentConfig.{field}=.*allowed"):
            AgentConfig(**kwargs)
    with pytest.raises(ValueError, match="latent_size"):
        init_training_state(make_networks_from_config(3, 2, AgentConfig()), CONFIG, None)


@pytest.mark.slow
def random_batch(key: jax.Array) -> tuple[jax.Array, Transition]:
    """Three keys and one task's batch of 32 random transitions of the 1-D reach's shapes."""
    k = jax.random.split(key, 3)
    batch = Transition(
        obs=jax.random.normal(k[0], (1, 32, 1)),
        action=jax.random.uniform(k[1], (1, 32, 1), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (1, 32)),
        next_obs=jax.random.normal(k[0], (1, 32, 1)),
        terminated=jnp.zeros((1, 32)),
    )
    return k, batch


def test_critic_burn_in_keeps_the_actor_and_temperature():
    """update_actor=False: the critic and value learn, the actor, its Adam state and alpha do
    not; update_actor=True moves them."""
    config = AgentConfig(**{**CONFIG.__dict__, "learn_alpha": True, "alpha": 0.1})
    state = init_training_state(NETWORKS, config, jax.random.PRNGKey(0))
    k, batch = random_batch(jax.random.PRNGKey(1))
    step = jax.jit(lambda s, u: sgd_step(NETWORKS, config, s, batch, None, k[2], update_actor=u))
    frozen, _ = step(state, jnp.bool_(False))
    moved, _ = step(state, jnp.bool_(True))

    def same(a, b):
        pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        return all(bool(jnp.array_equal(x, y)) for x, y in pairs)

    assert same(frozen.params.actor, state.params.actor)
    assert same(frozen.actor_opt_state, state.actor_opt_state)
    assert float(frozen.log_alpha) == float(state.log_alpha)
    assert not same(frozen.params.critic, state.params.critic)
    assert same(frozen.params.critic, moved.params.critic)  # the critic step is the same
    assert not same(moved.params.actor, state.params.actor)
    assert float(moved.log_alpha) != float(state.log_alpha)


def test_initial_log_std_shifts_only_the_log_std_bias():
    """initial_log_std moves the log_std half of the actor's output bias and nothing else: the
    initial mean is unchanged, the initial log_std is about the value, and 0 (the default)
    leaves the parameters bit-identical to the plain init."""
    key = jax.random.PRNGKey(3)
    plain = init_training_state(NETWORKS, CONFIG, key)
    same = init_training_state(NETWORKS, AgentConfig(**{**CONFIG.__dict__}), key)
    for x, y in zip(jax.tree.leaves(plain.params), jax.tree.leaves(same.params), strict=True):
        assert bool(jnp.array_equal(x, y))
    low = init_training_state(
        NETWORKS, AgentConfig(**{**CONFIG.__dict__, "initial_log_std": -1.5}), key
    )
    obs = jax.random.normal(jax.random.PRNGKey(4), (64, 1))
    mean0, log_std0 = NETWORKS.actor.apply(plain.params.actor, obs)
    mean1, log_std1 = NETWORKS.actor.apply(low.params.actor, obs)
    assert bool(jnp.array_equal(mean0, mean1))
    assert jnp.allclose(log_std1, log_std0 - 1.5, atol=1e-6)
    assert float(jnp.max(jnp.abs(log_std1 + 1.5))) < 0.05  # the last layer starts near zero
    kernels = (plain.params.actor["params"]["mlp"]["out"]["kernel"],
               low.params.actor["params"]["mlp"]["out"]["kernel"])  # fmt: skip
    assert bool(jnp.array_equal(*kernels))


def test_policy_mean_reg_override_is_the_config_weight_traced():
    """A traced ``policy_mean_reg`` in ``sgd_step`` is the same step as that weight in the
    config, and the penalty it adds to the actor loss is λ·E[Σ mean²] of the actor's pre-tanh
    mean computed directly from the network."""
    from faultquad.agents.pearl.losses import actor_loss

    state = init_training_state(NETWORKS, CONFIG, jax.random.PRNGKey(5))
    k, batch = random_batch(jax.random.PRNGKey(6))
    strong = AgentConfig(**{**CONFIG.__dict__, "policy_mean_reg": 10.0})
    # a freshly initialised actor's mean is ~0: move it so the penalty is not vanishing
    state = sgd_step(NETWORKS, AgentConfig(**{**CONFIG.__dict__, "actor_lr": 0.5}), state,
                     batch, None, k[2])[0]  # fmt: skip
    by_config, _ = jax.jit(lambda s: sgd_step(NETWORKS, strong, s, batch, None, k[2]))(state)
    traced, _ = jax.jit(
        lambda s, lam: sgd_step(NETWORKS, CONFIG, s, batch, None, k[2], policy_mean_reg=lam)
    )(state, jnp.float32(10.0))
    pairs = zip(jax.tree.leaves(by_config.params), jax.tree.leaves(traced.params), strict=True)
    assert all(bool(jnp.allclose(x, y, rtol=1e-6, atol=1e-7)) for x, y in pairs)
    default, _ = jax.jit(lambda s: sgd_step(NETWORKS, CONFIG, s, batch, None, k[2]))(state)
    moved = zip(
        jax.tree.leaves(default.params.actor), jax.tree.leaves(traced.params.actor), strict=True
    )
    assert not all(bool(jnp.allclose(x, y)) for x, y in moved)

    z_bar = jnp.zeros((1, 0))
    no_std = AgentConfig(**{**CONFIG.__dict__, "policy_std_reg": 0.0})
    loss = lambda lam: actor_loss(  # noqa: E731
        NETWORKS, no_std, state.params.actor, state.params.critic, batch, z_bar, k[1],
        policy_mean_reg=lam,
    )[0]  # fmt: skip
    mean, _ = NETWORKS.actor.apply(state.params.actor, batch.obs)
    penalty = 3.0 * float(jnp.mean(jnp.sum(jnp.square(mean), -1)))
    assert penalty > 1e-4
    assert float(loss(3.0) - loss(0.0)) == pytest.approx(penalty, rel=1e-4)
