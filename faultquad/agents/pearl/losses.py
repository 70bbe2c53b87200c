"""PEARL's SAC variant (paper eq. 12-14; docs/method.md §5): losses and a jittable ``sgd_step``.

:class:`AgentConfig` (hyper-parameters; ``latent_size == 0`` is plain SAC),
:func:`init_training_state`, and :func:`sgd_step`: one gradient step on every network for a
meta-batch of tasks, plus the Polyak update of the target value network. The losses as
implemented: docs/architecture.md ("PEARL agent"); where they depart from PEARL and why:
docs/training.md ("Losses").
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.networks import PearlNetworks, PearlParams
from faultquad.agents.pearl.replay import Transition
from faultquad.common import fields

Array = jax.Array
Metrics = dict[str, Array]


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Hyper-parameters of the context-encoder SAC (Table II; PEARL defaults elsewhere).

    ``latent_size == 0`` selects plain SAC (no encoder). Hashable: pass it as a static
    argument or close over it.
    """

    latent_size: int = dataclasses.field(
        default=5, metadata={"help": "size of the task latent z (0: plain SAC, no encoder)"}
    )
    encoder_hidden: tuple[int, ...] = dataclasses.field(
        default=(200, 200, 200), metadata={"help": "context encoder hidden layer widths"}
    )
    actor_hidden: tuple[int, ...] = dataclasses.field(
        default=(300, 300, 300), metadata={"help": "actor hidden layer widths"}
    )
    critic_hidden: tuple[int, ...] = dataclasses.field(
        default=(300, 300, 300), metadata={"help": "each Q network's hidden layer widths"}
    )
    value_hidden: tuple[int, ...] = dataclasses.field(
        default=(300, 300, 300), metadata={"help": "value network hidden layer widths"}
    )
    encoder_lr: float = dataclasses.field(
        default=3e-4, metadata={"help": "Adam learning rate of the context encoder"}
    )
    actor_lr: float = dataclasses.field(
        default=3e-4, metadata={"help": "Adam learning rate of the actor"}
    )
    critic_lr: float = dataclasses.field(
        default=3e-4, metadata={"help": "Adam learning rate of the two Q networks"}
    )
    value_lr: float = dataclasses.field(
        default=3e-4, metadata={"help": "Adam learning rate of the value network"}
    )
    batch_size: int = dataclasses.field(
        default=256, metadata={"help": "transitions per task in each gradient step"}
    )
    gamma: float = dataclasses.field(default=0.99, metadata={"help": "discount factor"})
    tau: float = dataclasses.field(
        default=0.005, metadata={"help": "Polyak rate of the target value network"}
    )
    reward_scale: float = dataclasses.field(
        default=5.0, metadata={"help": "reward multiplier in the Q target (PEARL: 5)"}
    )
    alpha: float = dataclasses.field(
        default=1.0, metadata={"help": "entropy weight (the initial one with --agent.learn-alpha)"}
    )
    learn_alpha: bool = dataclasses.field(
        default=False, metadata={"help": "tune the entropy weight towards the target entropy"}
    )
    target_entropy: float | None = dataclasses.field(
        default=None, metadata={"help": "target entropy of learned alpha (none: -action size)"}
    )
    kl_beta: float = dataclasses.field(
        default=1.0, metadata={"help": "weight beta of the KL(q(z|c) || N(0, I)) term (eq. 12)"}
    )
    kl_warmup_steps: int = dataclasses.field(
        default=0,
        metadata={"help": "gradient steps over which beta ramps linearly from 0 (0: none)"},
    )
    context_size: int = dataclasses.field(
        default=100, metadata={"help": "transitions in each context the encoder reads"}
    )
    use_next_obs_in_context: bool = dataclasses.field(
        default=True, metadata={"help": "context rows hold the next observation too"}
    )
    policy_mean_reg: float = dataclasses.field(
        default=1e-3, metadata={"help": "weight of the actor's mean^2 penalty (PEARL: 1e-3)"}
    )
    policy_std_reg: float = dataclasses.field(
        default=1e-3, metadata={"help": "weight of the actor's log_std^2 penalty (PEARL: 1e-3)"}
    )
    min_var: float = dataclasses.field(
        default=1e-6, metadata={"help": "floor of the encoder's per-transition variance"}
    )
    log_std_min: float = dataclasses.field(
        default=-20.0, metadata={"help": "lower clip of the actor's log std"}
    )
    log_std_max: float = dataclasses.field(
        default=2.0, metadata={"help": "upper clip of the actor's log std"}
    )
    initial_log_std: float = dataclasses.field(
        default=0.0,
        metadata={
            "help": "initial bias of the actor's log std (pre-tanh std exp(value); 0: std 1)",
            fields.STORED_DEFAULT: 0.0,  # configs stored before the field existed had 0
        },
    )
    max_grad_norm: float | None = dataclasses.field(
        default=None,
        metadata={"help": "clip each network's gradient to this global norm (none: no clip)"},
    )

    def __post_init__(self) -> None:
        def fail(name: str, why: str, allowed: str) -> None:
            value = getattr(self, name)
            raise ValueError(f"AgentConfig.{name}={value!r}: {why}; allowed: {allowed}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        if not is_int(self.latent_size) or self.latent_size < 0:
            fail("latent_size", "not a non-negative int", "int >= 0 (0 = plain SAC)")
        for name in ("encoder_hidden", "actor_hidden", "critic_hidden", "value_hidden"):
            v = getattr(self, name)
            if isinstance(v, list):  # accept lists from CLI / JSON, keep the dataclass hashable
                object.__setattr__(self, name, tuple(v))
                v = getattr(self, name)
            if not (isinstance(v, tuple) and len(v) > 0 and all(is_int(h) and h > 0 for h in v)):
                fail(name, "not a non-empty tuple of positive ints", "e.g. (300, 300, 300)")
        for name in ("encoder_lr", "actor_lr", "critic_lr", "value_lr"):
            v = getattr(self, name)
            if not is_num(v) or not v > 0:
                fail(name, "learning rate must be a positive number", "float > 0, e.g. 3e-4")
        if not is_int(self.kl_warmup_steps) or self.kl_warmup_steps < 0:
            fail("kl_warmup_steps", "not a non-negative int", "int >= 0 (0 = no warm-up)")
        for name in ("batch_size", "context_size"):
            v = getattr(self, name)
            if not is_int(v) or v <= 0:
                fail(name, "not a positive int", "int >= 1")
        if not is_num(self.gamma) or not 0.0 <= self.gamma < 1.0:
            fail("gamma", "discount out of range", "0 <= gamma < 1")
        if not is_num(self.tau) or not 0.0 < self.tau <= 1.0:
            fail("tau", "Polyak rate out of range", "0 < tau <= 1")
        if not is_num(self.reward_scale) or not self.reward_scale > 0:
            fail("reward_scale", "must be positive", "float > 0 (PEARL: 5.0)")
        for name in ("alpha", "kl_beta", "policy_mean_reg", "policy_std_reg"):
            v = getattr(self, name)
            if not is_num(v) or v < 0:
                fail(name, "must be a non-negative number", "float >= 0")
        if not isinstance(self.learn_alpha, bool):
            fail("learn_alpha", "not a bool", "True or False")
        if self.target_entropy is not None and not is_num(self.target_entropy):
            fail("target_entropy", "not a number", "None (= -action_size) or a float")
        if self.learn_alpha and not self.alpha > 0:
            fail("alpha", "the initial alpha must be positive when learn_alpha", "float > 0")
        if not isinstance(self.use_next_obs_in_context, bool):
            fail("use_next_obs_in_context", "not a bool", "True or False")
        if not is_num(self.min_var) or not self.min_var > 0:
            fail("min_var", "variance floor must be positive", "float > 0, e.g. 1e-6")
        if not (is_num(self.log_std_min) and is_num(self.log_std_max)) or not (
            self.log_std_min < self.log_std_max
        ):
            fail("log_std_min", "must be a number below log_std_max", "log_std_min < log_std_max")
        if not is_num(self.initial_log_std) or not (
            self.log_std_min <= self.initial_log_std <= self.log_std_max
        ):
            fail(
                "initial_log_std",
                "must be a number within [log_std_min, log_std_max]",
                f"{self.log_std_min} <= initial_log_std <= {self.log_std_max} (0: std 1)",
            )
        if self.max_grad_norm is not None and (
            not is_num(self.max_grad_norm) or not self.max_grad_norm > 0
        ):
            fail("max_grad_norm", "must be None or positive", "None or float > 0")


def make_networks_from_config(
    obs_size: int, action_size: int, config: AgentConfig
) -> PearlNetworks:
    """``make_networks`` with the sizes of ``config``."""
    return nets.make_networks(
        obs_size,
        action_size,
        latent_size=config.latent_size,
        encoder_hidden=config.encoder_hidden,
        actor_hidden=config.actor_hidden,
        critic_hidden=config.critic_hidden,
        value_hidden=config.value_hidden,
        use_next_obs_in_context=config.use_next_obs_in_context,
        min_var=config.min_var,
        log_std_min=config.log_std_min,
        log_std_max=config.log_std_max,
    )


@struct.dataclass
class TrainingState:
    """Parameters, one Adam state per network, and the number of gradient steps taken."""

    params: PearlParams
    encoder_opt_state: optax.OptState
    actor_opt_state: optax.OptState
    critic_opt_state: optax.OptState
    value_opt_state: optax.OptState
    step: Array
    log_alpha: Array  # entropy weight log(alpha); constant unless config.learn_alpha
    alpha_opt_state: optax.OptState


def _optimizer(lr: float, max_grad_norm: float | None) -> optax.GradientTransformation:
    adam = optax.adam(lr)
    if max_grad_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam)


def make_optimizers(config: AgentConfig) -> dict[str, optax.GradientTransformation]:
    """Adam per network (Table II: lr 3e-4 everywhere by default)."""
    g = config.max_grad_norm
    return {
        "encoder": _optimizer(config.encoder_lr, g),
        "actor": _optimizer(config.actor_lr, g),
        "critic": _optimizer(config.critic_lr, g),
        "value": _optimizer(config.value_lr, g),
        "alpha": optax.adam(config.actor_lr),
    }


def shift_initial_log_std(actor_params: nets.Params, initial_log_std: float) -> nets.Params:
    """Add ``initial_log_std`` to the bias of the actor's log_std outputs.

    The actor's last layer starts near zero (uniform +-3e-3), so its log_std starts at about
    ``initial_log_std``: the exploration noise of the first collections (pre-tanh std
    ``exp(initial_log_std)``). Only the initial parameters change; the forward pass does not.
    """
    out = actor_params["params"]["mlp"]["out"]
    half = out["bias"].shape[-1] // 2
    bias = out["bias"].at[half:].add(initial_log_std)
    new_out = {**out, "bias": bias}
    new_mlp = {**actor_params["params"]["mlp"], "out": new_out}
    return {**actor_params, "params": {**actor_params["params"], "mlp": new_mlp}}


def init_training_state(networks: PearlNetworks, config: AgentConfig, rng: Array) -> TrainingState:
    """Fresh parameters (target V = V) and Adam states."""
    if networks.latent_size != config.latent_size:
        raise ValueError(
            f"networks.latent_size={networks.latent_size} != config.latent_size="
            f"{config.latent_size}; build the networks with make_networks_from_config"
        )
    params = networks.init_params(rng)
    if config.initial_log_std != 0.0:
        params = params.replace(actor=shift_initial_log_std(params.actor, config.initial_log_std))
    opt = make_optimizers(config)
    return TrainingState(
        params=params,
        encoder_opt_state=opt["encoder"].init(params.encoder),
        actor_opt_state=opt["actor"].init(params.actor),
        critic_opt_state=opt["critic"].init(params.critic),
        value_opt_state=opt["value"].init(params.value),
        step=jnp.zeros((), jnp.int32),
        log_alpha=jnp.log(jnp.asarray(config.alpha, jnp.float32)),
        alpha_opt_state=opt["alpha"].init(jnp.zeros((), jnp.float32)),
    )


# ----------------------------------------------------------------------------------------------
# Losses (pure functions)
# ----------------------------------------------------------------------------------------------


def task_latents(
    networks: PearlNetworks,
    encoder_params: Any,
    context: Array,
    rng: Array,
    context_mask: Array | None = None,
) -> tuple[Array, Array, Array, Array]:
    """Posterior and one z sample per task: context ``(T, N, dim)`` -> z, mu, var ``(T, L)``
    and KL ``(T,)`` (eq. 11, 12). All-zero-size arrays / zero KL when latent_size == 0."""
    mu, var = nets.infer_posterior(networks, encoder_params, context, context_mask)
    z = nets.sample_z(rng, mu, var)
    kl = nets.kl_to_standard_normal(mu, var)
    return z, mu, var, kl


def critic_loss(
    networks: PearlNetworks,
    config: AgentConfig,
    critic_params: Any,
    target_value_params: Any,
    batch: Transition,
    z: Array,
) -> tuple[Array, Metrics]:
    """Eq. 13 over batch fields ``(T, B, ...)`` and z ``(T, L)`` (not stopped: the encoder
    learns through it). Target: reward_scale * r + gamma * (1 - terminated) * V-bar(s', z-bar)."""
    zb = z[:, None, :]
    q = nets.q_values(networks, critic_params, batch.obs, batch.action, zb)  # (T, B, 2)
    v_next = nets.state_value(networks, target_value_params, batch.next_obs, zb)
    target = config.reward_scale * batch.reward + config.gamma * (1.0 - batch.terminated) * v_next
    target = jax.lax.stop_gradient(target)
    err = q - target[..., None]
    loss = jnp.sum(0.5 * jnp.mean(jnp.square(err), axis=(0, 1)))
    metrics = {
        "q_mean": jnp.mean(q),
        "q_target_mean": jnp.mean(target),
        "td_abs": jnp.mean(jnp.abs(err)),
    }
    return loss, metrics


def value_loss(
    networks: PearlNetworks,
    config: AgentConfig,
    value_params: Any,
    batch: Transition,
    z_bar: Array,
    min_q_new: Array,
    log_prob_new: Array,
    alpha: Array | float | None = None,
) -> tuple[Array, Metrics]:
    """V(s, z-bar) regressed to stop_grad(min Q(s, a~pi, z-bar) - alpha log pi)."""
    v = nets.state_value(networks, value_params, batch.obs, z_bar[:, None, :])
    alpha = config.alpha if alpha is None else alpha
    v_target = jax.lax.stop_gradient(min_q_new - alpha * log_prob_new)
    loss = 0.5 * jnp.mean(jnp.square(v - v_target))
    return loss, {"v_mean": jnp.mean(v)}


def actor_loss(
    networks: PearlNetworks,
    config: AgentConfig,
    actor_params: Any,
    critic_params: Any,
    batch: Transition,
    z_bar: Array,
    rng: Array,
    alpha: Array | float | None = None,
    policy_mean_reg: Array | float | None = None,
) -> tuple[Array, tuple[Array, Array, Metrics]]:
    """Eq. 14: alpha log pi(a|s, z-bar) - min_i Q_i(s, a, z-bar), a = tanh(mean + std eps),
    plus policy_mean_reg * mean^2 + policy_std_reg * log_std^2 (PEARL). Returns aux
    (min_q_new, log_prob_new) for the value loss (stop-gradient there). ``alpha`` and
    ``policy_mean_reg`` (None: the config's) may be traced, e.g. a schedule's value."""
    zb = z_bar[:, None, :]
    action, log_prob, mean, log_std = nets.policy_sample_full(
        networks, actor_params, batch.obs, zb, rng
    )
    q_new = nets.q_values(networks, critic_params, batch.obs, action, zb)
    min_q = jnp.min(q_new, axis=-1)
    mean_reg = config.policy_mean_reg if policy_mean_reg is None else policy_mean_reg
    reg = mean_reg * jnp.mean(jnp.sum(jnp.square(mean), -1)) + (
        config.policy_std_reg * jnp.mean(jnp.sum(jnp.square(log_std), -1))
    )
    alpha = config.alpha if alpha is None else alpha
    loss = jnp.mean(alpha * log_prob - min_q) + reg
    metrics = {
        "entropy": -jnp.mean(log_prob),
        "policy_log_std": jnp.mean(log_std),
        "policy_reg": reg,
        "action_abs": jnp.mean(jnp.abs(action)),
    }
    return loss, (min_q, log_prob, metrics)


def kl_weight(config: AgentConfig, step: Array) -> Array:
    """beta of eq. 12, optionally ramped linearly from 0 over ``kl_warmup_steps`` steps."""
    if config.kl_warmup_steps == 0:
        return jnp.asarray(config.kl_beta, jnp.float32)
    frac = jnp.minimum(step.astype(jnp.float32) / config.kl_warmup_steps, 1.0)
    return config.kl_beta * frac


def _check_shapes(networks: PearlNetworks, batch: Transition, context: Array | None) -> None:
    if batch.obs.ndim != 3 or batch.reward.ndim != 2:
        raise ValueError(
            f"sgd_step: batch must be per task, obs (T, B, obs) and reward (T, B); got obs "
            f"{batch.obs.shape}, reward {batch.reward.shape}"
        )
    if networks.latent_size > 0:
        if context is None or context.ndim != 3:
            raise ValueError(
                "sgd_step: context must be (T, N_ctx, context_dim) when latent_size > 0, got "
                f"{None if context is None else context.shape}"
            )
        if context.shape[0] != batch.obs.shape[0] or context.shape[2] != networks.context_dim:
            raise ValueError(
                f"sgd_step: context shape {context.shape} does not match T={batch.obs.shape[0]}"
                f" tasks and context_dim={networks.context_dim}"
            )


def sgd_step(
    networks: PearlNetworks,
    config: AgentConfig,
    state: TrainingState,
    batch: Transition,
    context: Array | None,
    rng: Array,
    context_mask: Array | None = None,
    axis_name: str | None = None,
    update_actor: Array | bool = True,
    policy_mean_reg: Array | float | None = None,
) -> tuple[TrainingState, Metrics]:
    """One gradient step on all networks (eq. 12-14) + Polyak update of V-bar.

    batch: Transition with fields ``(T, B, ...)`` (T tasks, B transitions each, off-policy);
    context: ``(T, N_ctx, context_dim)`` from S_c (ignored, may be None, when latent_size == 0);
    context_mask: optional ``(T, N_ctx)``. One z per task is shared by that task's batch.
    ``networks`` and ``config`` are static (close over them or mark them static under jit).

    ``axis_name``: data-parallel training under ``shard_map`` / a named ``vmap`` axis — every
    device holds its own shard of the batch (and its own context); the gradients, the entropy
    gap of the temperature update and the metrics are ``jax.lax.pmean``-ed over that axis, so
    replicated parameters and optimizer states stay identical on every device. None (default):
    no collective, exactly the single-device step.

    ``update_actor`` (bool or traced scalar): False keeps the actor, its optimizer state and the
    entropy weight unchanged (a critic burn-in: the critic, value and encoder still learn).

    ``policy_mean_reg`` (float or traced scalar; None: ``config.policy_mean_reg``): the actor's
    policy-mean regulariser weight for this step (a schedule's current value).
    """
    _check_shapes(networks, batch, context)
    opt = make_optimizers(config)
    params = state.params
    rng_z, rng_pi = jax.random.split(rng)
    num_tasks = batch.obs.shape[0]
    if networks.latent_size == 0:
        context = jnp.zeros((num_tasks, 1, 0), batch.obs.dtype)

    kl_beta = kl_weight(config, state.step)
    alpha = jnp.exp(state.log_alpha) if config.learn_alpha else jnp.float32(config.alpha)

    # --- critic + encoder (eq. 12, 13): one loss, grads to both ---------------------------
    def critic_encoder_objective(critic_params: Any, encoder_params: Any) -> tuple[Array, Any]:
        z, mu, var, kl = task_latents(networks, encoder_params, context, rng_z, context_mask)
        q_loss, q_metrics = critic_loss(
            networks, config, critic_params, params.target_value, batch, z
        )
        kl_mean = jnp.mean(kl)
        total = q_loss + kl_beta * kl_mean
        return total, (q_loss, kl_mean, z, mu, var, q_metrics)

    (_, (q_loss, kl_mean, z, mu, var, q_metrics)), (g_critic, g_encoder) = jax.value_and_grad(
        critic_encoder_objective, argnums=(0, 1), has_aux=True
    )(params.critic, params.encoder)
    z_bar = jax.lax.stop_gradient(z)
    if axis_name is not None:
        g_critic, g_encoder = jax.lax.pmean((g_critic, g_encoder), axis_name)

    # --- actor (eq. 14) --------------------------------------------------------------------
    (pi_loss, (min_q_new, log_prob_new, pi_metrics)), g_actor = jax.value_and_grad(
        lambda p: actor_loss(
            networks, config, p, params.critic, batch, z_bar, rng_pi, alpha, policy_mean_reg
        ),
        has_aux=True,
    )(params.actor)

    # --- value -----------------------------------------------------------------------------
    (v_loss, v_metrics), g_value = jax.value_and_grad(
        lambda p: value_loss(networks, config, p, batch, z_bar, min_q_new, log_prob_new, alpha),
        has_aux=True,
    )(params.value)

    if axis_name is not None:
        g_actor, g_value = jax.lax.pmean((g_actor, g_value), axis_name)

    def apply(name: str, p: Any, g: Any, s: Any) -> tuple[Any, Any]:
        updates, s = opt[name].update(g, s, p)
        return optax.apply_updates(p, updates), s

    critic_p, critic_s = apply("critic", params.critic, g_critic, state.critic_opt_state)
    encoder_p, encoder_s = apply("encoder", params.encoder, g_encoder, state.encoder_opt_state)
    actor_p, actor_s = apply("actor", params.actor, g_actor, state.actor_opt_state)
    keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
        lambda a, b: jnp.where(update_actor, a, b), new, old
    )
    actor_p, actor_s = keep(actor_p, params.actor), keep(actor_s, state.actor_opt_state)
    value_p, value_s = apply("value", params.value, g_value, state.value_opt_state)
    # Entropy weight (SAC with automatic temperature): drive E[-log pi] towards the target.
    log_alpha, alpha_s = state.log_alpha, state.alpha_opt_state
    if config.learn_alpha:
        target = (
            -float(networks.action_size) if config.target_entropy is None else config.target_entropy
        )
        mean_log_prob = jnp.mean(log_prob_new)
        if axis_name is not None:
            mean_log_prob = jax.lax.pmean(mean_log_prob, axis_name)
        entropy_gap = jax.lax.stop_gradient(mean_log_prob + target)
        g_alpha = -entropy_gap  # d/d log_alpha of -log_alpha * (log pi + target)
        updates, new_alpha_s = opt["alpha"].update(g_alpha, alpha_s, log_alpha)
        log_alpha = keep(optax.apply_updates(log_alpha, updates), log_alpha)
        alpha_s = keep(new_alpha_s, alpha_s)
    target_p = jax.tree_util.tree_map(
        lambda t, v: (1.0 - config.tau) * t + config.tau * v, params.target_value, value_p
    )

    new_state = TrainingState(
        params=PearlParams(
            encoder=encoder_p,
            actor=actor_p,
            critic=critic_p,
            value=value_p,
            target_value=target_p,
        ),
        encoder_opt_state=encoder_s,
        actor_opt_state=actor_s,
        critic_opt_state=critic_s,
        value_opt_state=value_s,
        step=state.step + 1,
        log_alpha=log_alpha,
        alpha_opt_state=alpha_s,
    )
    metrics: Metrics = {
        "loss/critic": q_loss,
        "loss/actor": pi_loss,
        "loss/value": v_loss,
        "loss/encoder": q_loss + kl_beta * kl_mean,
        "kl": kl_mean,
        "kl_beta": kl_beta,
        "alpha": alpha,
        "reward_mean": jnp.mean(batch.reward),
        **{f"critic/{k}": v for k, v in q_metrics.items()},
        **{f"value/{k}": v for k, v in v_metrics.items()},
        **{f"policy/{k}": v for k, v in pi_metrics.items()},
    }
    if networks.latent_size > 0:
        metrics.update(
            {
                "z/mu_abs": jnp.mean(jnp.abs(mu)),
                "z/var_mean": jnp.mean(var),
                "z/mu_task_std": jnp.mean(jnp.std(mu, axis=0)),
                "z/sample_std": jnp.std(z),
            }
        )
    if axis_name is not None:
        metrics = jax.lax.pmean(metrics, axis_name)
    return new_state, metrics
