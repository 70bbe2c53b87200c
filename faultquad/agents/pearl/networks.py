"""Networks and posterior maths of the context-encoder SAC (paper §II-C, eq. 11; Table I).

flax.linen modules (:class:`ContextEncoder`, :class:`Actor`, :class:`Critic`, :class:`Value`),
built by :func:`make_networks`, and pure functions over their parameters
(:func:`infer_posterior`, :func:`product_of_gaussians`, :func:`policy_sample`, :func:`q_values`,
...), safe under ``jit`` / ``vmap`` / ``lax.scan``. Shapes: docs/architecture.md ("PEARL agent").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

Params = Any
Array = jax.Array

_LOG_2 = 0.6931471805599453
_LOG_SQRT_2PI = 0.9189385332046727


def _final_init(scale: float = 3e-3) -> Callable[..., Array]:
    """Small uniform init of the last layer (rlkit / PEARL: init_w = 3e-3)."""

    def init(key: Array, shape: Sequence[int], dtype: Any = jnp.float32) -> Array:
        return jax.random.uniform(key, shape, dtype, -scale, scale)

    return init


class MLP(nn.Module):
    """ReLU MLP with a linear output layer."""

    hidden_sizes: Sequence[int]
    output_size: int
    final_init_scale: float = 3e-3

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for i, h in enumerate(self.hidden_sizes):
            x = nn.relu(nn.Dense(h, name=f"hidden_{i}")(x))
        return nn.Dense(
            self.output_size,
            kernel_init=_final_init(self.final_init_scale),
            bias_init=_final_init(self.final_init_scale),
            name="out",
        )(x)


def _with_z(x: Array, z: Array | None) -> Array:
    """concat(x, z) with z broadcast over x's leading dims; plain x when z is None."""
    if z is None:
        return x
    z = jnp.broadcast_to(z, x.shape[:-1] + z.shape[-1:])
    return jnp.concatenate([x, z.astype(x.dtype)], axis=-1)


class ContextEncoder(nn.Module):
    """E_phi: one transition c_n -> (mu_n, sigma^2_n) (eq. 11). Variance = softplus + floor."""

    latent_size: int
    hidden_sizes: Sequence[int] = (200, 200, 200)
    min_var: float = 1e-6

    @nn.compact
    def __call__(self, context: Array) -> tuple[Array, Array]:
        out = MLP(self.hidden_sizes, 2 * self.latent_size, name="mlp")(context)
        mu, raw = jnp.split(out, 2, axis=-1)
        var = jax.nn.softplus(raw) + self.min_var
        return mu, var


class Actor(nn.Module):
    """pi_theta(a | s, z): tanh-Gaussian head, returns (mean, log_std) of the pre-tanh Gaussian."""

    action_size: int
    hidden_sizes: Sequence[int] = (300, 300, 300)
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: Array, z: Array | None = None) -> tuple[Array, Array]:
        out = MLP(self.hidden_sizes, 2 * self.action_size, name="mlp")(_with_z(obs, z))
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class Critic(nn.Module):
    """Twin Q_theta_{1,2}(s, a, z) -> (..., 2)."""

    hidden_sizes: Sequence[int] = (300, 300, 300)
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: Array, action: Array, z: Array | None = None) -> Array:
        x = _with_z(jnp.concatenate([obs, action], axis=-1), z)
        qs = [MLP(self.hidden_sizes, 1, name=f"q{i}")(x)[..., 0] for i in range(self.num_critics)]
        return jnp.stack(qs, axis=-1)


class Value(nn.Module):
    """V(s, z) -> (...). Its Polyak copy is the target V-bar of eq. 13."""

    hidden_sizes: Sequence[int] = (300, 300, 300)

    @nn.compact
    def __call__(self, obs: Array, z: Array | None = None) -> Array:
        return MLP(self.hidden_sizes, 1, name="mlp")(_with_z(obs, z))[..., 0]


@struct.dataclass
class PearlParams:
    """All trainable parameters plus the target value network (a Polyak copy of ``value``)."""

    encoder: Params
    actor: Params
    critic: Params
    value: Params
    target_value: Params


@struct.dataclass
class PearlNetworks:
    """Static module definitions and sizes (no leaves: safe to close over or pass to jit)."""

    encoder: ContextEncoder | None = struct.field(pytree_node=False)
    actor: Actor = struct.field(pytree_node=False)
    critic: Critic = struct.field(pytree_node=False)
    value: Value = struct.field(pytree_node=False)
    obs_size: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    latent_size: int = struct.field(pytree_node=False)
    context_dim: int = struct.field(pytree_node=False)
    use_next_obs_in_context: bool = struct.field(pytree_node=False, default=True)

    def init_params(self, rng: Array) -> PearlParams:
        """Initialise all networks; ``target_value`` starts equal to ``value``."""
        return init_params(self, rng)

    def policy_sample(
        self, actor_params: Params, obs: Array, z: Array | None, rng: Array
    ) -> tuple[Array, Array]:
        return policy_sample(self, actor_params, obs, z, rng)

    def policy_deterministic(self, actor_params: Params, obs: Array, z: Array | None) -> Array:
        return policy_deterministic(self, actor_params, obs, z)

    def infer_posterior(
        self, encoder_params: Params, context: Array, mask: Array | None = None
    ) -> tuple[Array, Array]:
        return infer_posterior(self, encoder_params, context, mask)


def make_networks(
    obs_size: int,
    action_size: int,
    latent_size: int = 5,
    encoder_hidden: Sequence[int] = (200, 200, 200),
    actor_hidden: Sequence[int] = (300, 300, 300),
    critic_hidden: Sequence[int] = (300, 300, 300),
    value_hidden: Sequence[int] | None = None,
    use_next_obs_in_context: bool = True,
    min_var: float = 1e-6,
    log_std_min: float = -20.0,
    log_std_max: float = 2.0,
) -> PearlNetworks:
    """Build the module definitions (Table I). ``value_hidden`` defaults to ``critic_hidden``.

    ``latent_size == 0``: no encoder, networks on plain s (plain SAC).
    """
    if obs_size <= 0 or action_size <= 0:
        raise ValueError(f"obs_size and action_size must be > 0, got {obs_size}, {action_size}")
    if latent_size < 0:
        raise ValueError(f"latent_size must be >= 0, got {latent_size}")
    value_hidden = critic_hidden if value_hidden is None else value_hidden
    context_dim = obs_size + action_size + 1 + (obs_size if use_next_obs_in_context else 0)
    encoder = (
        ContextEncoder(latent_size, tuple(encoder_hidden), min_var) if latent_size > 0 else None
    )
    return PearlNetworks(
        encoder=encoder,
        actor=Actor(action_size, tuple(actor_hidden), log_std_min, log_std_max),
        critic=Critic(tuple(critic_hidden)),
        value=Value(tuple(value_hidden)),
        obs_size=obs_size,
        action_size=action_size,
        latent_size=latent_size,
        context_dim=context_dim,
        use_next_obs_in_context=use_next_obs_in_context,
    )


def _dummy_z(networks: PearlNetworks, lead: tuple[int, ...]) -> Array | None:
    return jnp.zeros(lead + (networks.latent_size,)) if networks.latent_size > 0 else None


def init_params(networks: PearlNetworks, rng: Array) -> PearlParams:
    """Initialise all networks; ``encoder`` is ``{}`` when latent_size == 0."""
    k_enc, k_act, k_q, k_v = jax.random.split(rng, 4)
    obs = jnp.zeros((1, networks.obs_size))
    act = jnp.zeros((1, networks.action_size))
    z = _dummy_z(networks, (1,))
    enc = (
        networks.encoder.init(k_enc, jnp.zeros((1, networks.context_dim)))
        if networks.encoder is not None
        else {}
    )
    value = networks.value.init(k_v, obs, z)
    return PearlParams(
        encoder=enc,
        actor=networks.actor.init(k_act, obs, z),
        critic=networks.critic.init(k_q, obs, act, z),
        value=value,
        target_value=jax.tree_util.tree_map(jnp.array, value),
    )


# ----------------------------------------------------------------------------------------------
# Posterior maths (eq. 11, eq. 12's KL)
# ----------------------------------------------------------------------------------------------


def product_of_gaussians(mu: Array, var: Array, mask: Array | None = None) -> tuple[Array, Array]:
    """Product of N diagonal Gaussians, eq. 11: sigma^2 = 1 / sum 1/sigma_n^2,
    mu = sigma^2 * sum mu_n / sigma_n^2.

    mu, var: ``(..., N, L)``; mask: ``(..., N)`` (bool or 0/1; False entries are ignored).
    Returns ``(mu, var)`` of shape ``(..., L)``. If every entry is masked out the result is the
    prior N(0, I) (used e.g. for the first step of adaptation with an empty context).
    """
    precision = 1.0 / var
    if mask is not None:
        precision = precision * mask.astype(var.dtype)[..., None]
    return posterior_from_sums(jnp.sum(precision, axis=-2), jnp.sum(precision * mu, axis=-2))


def posterior_from_sums(total_precision: Array, weighted_mu: Array) -> tuple[Array, Array]:
    """Eq. 11 from its running sums ``sum 1/sigma_n^2`` and ``sum mu_n/sigma_n^2`` (``(..., L)``
    each): ``(mu, var)``, the prior N(0, I) where no factor was added (a zero precision sum).
    Lets a posterior be accumulated one transition at a time."""
    has_data = total_precision > 0
    safe_total = jnp.where(has_data, total_precision, 1.0)
    post_var = jnp.where(has_data, 1.0 / safe_total, 1.0)
    post_mu = jnp.where(has_data, weighted_mu / safe_total, 0.0)
    return post_mu, post_var


def kl_to_standard_normal(mu: Array, var: Array) -> Array:
    """KL(N(mu, diag var) || N(0, I)) = 0.5 * sum(var + mu^2 - 1 - log var); sums the last axis."""
    return 0.5 * jnp.sum(var + jnp.square(mu) - 1.0 - jnp.log(var), axis=-1)


def infer_posterior(
    networks: PearlNetworks,
    encoder_params: Params,
    context: Array,
    mask: Array | None = None,
) -> tuple[Array, Array]:
    """q_phi(z | c_{1:N}) (eq. 11): encode each transition, then take the product of Gaussians.

    context: ``(..., N, context_dim)`` (typically ``(T_tasks, N, dim)``); mask ``(..., N)``.
    Returns ``(mu, var)`` of shape ``(..., L)``; ``(..., 0)`` arrays when latent_size == 0.
    """
    if networks.encoder is None:
        shape = context.shape[:-2] + (0,)
        return jnp.zeros(shape, context.dtype), jnp.ones(shape, context.dtype)
    mu_n, var_n = networks.encoder.apply(encoder_params, context)
    return product_of_gaussians(mu_n, var_n, mask)


def sample_z(rng: Array, mu: Array, var: Array) -> Array:
    """Reparameterised z = mu + sqrt(var) * eps, eps ~ N(0, I)."""
    return mu + jnp.sqrt(var) * jax.random.normal(rng, mu.shape, mu.dtype)


# ----------------------------------------------------------------------------------------------
# Policy (tanh-Gaussian), critic and value helpers
# ----------------------------------------------------------------------------------------------


def _as_z(networks: PearlNetworks, z: Array | None) -> Array | None:
    return None if networks.latent_size == 0 else z


def actor_distribution(
    networks: PearlNetworks, actor_params: Params, obs: Array, z: Array | None
) -> tuple[Array, Array]:
    """(mean, log_std) of the pre-tanh Gaussian, each ``(..., action)``; log_std is clipped."""
    return networks.actor.apply(actor_params, obs, _as_z(networks, z))


def tanh_gaussian_log_prob(mean: Array, log_std: Array, pre_tanh: Array) -> Array:
    """log pi(a) for a = tanh(u), u ~ N(mean, std^2): sum_i [log N(u_i) - log(1 - tanh(u_i)^2)].

    Uses the stable identity log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u)).
    """
    normal_lp = -0.5 * jnp.square((pre_tanh - mean) / jnp.exp(log_std)) - log_std - _LOG_SQRT_2PI
    log_det = 2.0 * (_LOG_2 - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.sum(normal_lp - log_det, axis=-1)


def policy_sample_full(
    networks: PearlNetworks, actor_params: Params, obs: Array, z: Array | None, rng: Array
) -> tuple[Array, Array, Array, Array]:
    """Like ``policy_sample`` but also returns (mean, log_std) (for the policy regulariser)."""
    mean, log_std = actor_distribution(networks, actor_params, obs, z)
    u = mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype)
    return jnp.tanh(u), tanh_gaussian_log_prob(mean, log_std, u), mean, log_std


def policy_sample(
    networks: PearlNetworks, actor_params: Params, obs: Array, z: Array | None, rng: Array
) -> tuple[Array, Array]:
    """a ~ pi_theta(. | s, z), reparameterised. Returns (action in [-1, 1] ``(..., A)``,
    log_prob ``(...)``) with the tanh change-of-variables correction."""
    action, log_prob, _, _ = policy_sample_full(networks, actor_params, obs, z, rng)
    return action, log_prob


def policy_deterministic(
    networks: PearlNetworks, actor_params: Params, obs: Array, z: Array | None
) -> Array:
    """tanh(mean): the deterministic action used at evaluation / adaptation, ``(..., A)``."""
    mean, _ = actor_distribution(networks, actor_params, obs, z)
    return jnp.tanh(mean)


def q_values(
    networks: PearlNetworks, critic_params: Params, obs: Array, action: Array, z: Array | None
) -> Array:
    """Twin Q(s, a, z): ``(..., 2)``."""
    return networks.critic.apply(critic_params, obs, action, _as_z(networks, z))


def state_value(
    networks: PearlNetworks, value_params: Params, obs: Array, z: Array | None
) -> Array:
    """V(s, z): ``(...)`` (pass ``params.target_value`` for V-bar)."""
    return networks.value.apply(value_params, obs, _as_z(networks, z))
