"""GrBAL: gradient-based adaptive learner (Nagabandi et al. 2019), MAML on a dynamics MLP.

:class:`GrBALConfig`; meta-training of the prior (:func:`grbal_fit_iteration`,
:func:`meta_train_step`, :func:`meta_loss`: adapt on M past transitions, score on the next K);
:func:`adapt_online` (test time: one step from the prior on the last M real transitions, at every
control step). Details: docs/architecture.md ("Model-based baselines").
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import optax
from flax import struct

from faultquad.agents.mb.dynamics import (
    Normalizer,
    Transitions,
    compute_normalizer,
    dynamics_loss,
    init_dynamics,
    sample_segments,
)

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class GrBALConfig:
    """GrBAL hyper-parameters (defaults: Nagabandi et al. 2019 / docs/method.md §6)."""

    hidden: tuple[int, ...] = (512, 512)
    inner_lr: float = 0.01
    inner_steps: int = 1  # the paper's GrBAL uses exactly one inner SGD step
    past_m: int = 16  # M: transitions adapted on
    future_k: int = 16  # K: transitions the adapted model is scored on
    outer_lr: float = 1e-3
    meta_batch_size: int = 64  # segments (each one task) per outer step
    first_order: bool = False  # False: second-order MAML (grad through the inner grad)
    max_grad_norm: float | None = None  # optional global-norm clip of the outer gradient
    steps_per_iteration: int = 500  # outer steps per fit_iteration call
    refit_normalizer: bool = True  # recompute normalisation stats from each new data set

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if any(h <= 0 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        for name in ("inner_steps", "past_m", "future_k", "meta_batch_size", "steps_per_iteration"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if not self.inner_lr > 0:
            raise ValueError(f"inner_lr must be > 0, got {self.inner_lr}")
        if not self.outer_lr > 0:
            raise ValueError(f"outer_lr must be > 0, got {self.outer_lr}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0 or None, got {self.max_grad_norm}")

    @property
    def segment_length(self) -> int:
        """M + K."""
        return self.past_m + self.future_k


@struct.dataclass
class GrBALState:
    """Meta-training state: prior params, Adam state, normaliser, rng, step counter."""

    params: dict
    opt_state: optax.OptState
    norm: Normalizer
    rng: Array
    step: Array


def make_optimizer(cfg: GrBALConfig) -> optax.GradientTransformation:
    """Outer optimiser: Adam(outer_lr), optionally after global-norm clipping."""
    opt = optax.adam(cfg.outer_lr)
    if cfg.max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), opt)
    return opt


def init_grbal_state(
    rng: Array, norm: Normalizer, cfg: GrBALConfig, obs_dim: int, act_dim: int
) -> GrBALState:
    """Fresh prior with ``cfg.hidden`` and its optimiser state."""
    k_init, k_state = jax.random.split(rng)
    params = init_dynamics(k_init, obs_dim, act_dim, cfg.hidden)
    opt_state = make_optimizer(cfg).init(params)
    return GrBALState(params, opt_state, norm, k_state, jnp.zeros((), jnp.int32))


def inner_adapt(
    params: dict,
    norm: Normalizer,
    past: Transitions,
    inner_lr: float = 0.01,
    inner_steps: int = 1,
    first_order: bool = False,
) -> dict:
    """Adapted params ``θ' = θ - lr ∇θ L_past(θ)`` (``inner_steps`` times; default once).

    ``past``: transitions with leading shape ``(M,)``; invalid ones are masked out (with no
    valid transition the gradient is 0 and the prior is returned).
    """
    for _ in range(inner_steps):
        g = jax.grad(dynamics_loss)(params, norm, past)
        if first_order:
            g = jax.lax.stop_gradient(g)
        params = jax.tree.map(lambda p, gi: p - inner_lr * gi, params, g)
    return params


def split_segment(seg: Transitions, past_m: int) -> tuple[Transitions, Transitions]:
    """Split ``(..., M + K, ...)`` segments along the time axis (the last batch axis)."""
    t_axis = seg.valid.ndim - 1
    past = jax.tree.map(lambda x: jax.lax.slice_in_dim(x, 0, past_m, axis=t_axis), seg)
    fut = jax.tree.map(lambda x: jax.lax.slice_in_dim(x, past_m, x.shape[t_axis], axis=t_axis), seg)
    return past, fut


def meta_loss(params: dict, norm: Normalizer, segment: Transitions, cfg: GrBALConfig) -> Array:
    """MAML loss of one segment ``(M + K, ...)``: adapt on the first M, score on the next K."""
    past, fut = split_segment(segment, cfg.past_m)
    adapted = inner_adapt(params, norm, past, cfg.inner_lr, cfg.inner_steps, cfg.first_order)
    return dynamics_loss(adapted, norm, fut)


def batch_meta_loss(
    params: dict, norm: Normalizer, batch: Transitions, cfg: GrBALConfig
) -> tuple[Array, dict]:
    """Mean :func:`meta_loss` over ``(B, M + K, ...)`` segments, plus diagnostics."""
    post = jax.vmap(meta_loss, in_axes=(None, None, 0, None))(params, norm, batch, cfg)
    past, fut = split_segment(batch, cfg.past_m)
    pre = jax.vmap(dynamics_loss, in_axes=(None, None, 0))(params, norm, fut)
    inner = jax.vmap(dynamics_loss, in_axes=(None, None, 0))(params, norm, past)
    aux = {"pre_adapt_loss": pre.mean(), "inner_loss": inner.mean()}
    return post.mean(), aux


@partial(jax.jit, static_argnames="cfg")
def meta_train_step(
    state: GrBALState, batch: Transitions, cfg: GrBALConfig
) -> tuple[GrBALState, dict]:
    """One outer Adam step on segments ``batch`` of shape ``(B, M + K, ...)``.

    Metrics: ``meta_loss`` (adapted model on the K future transitions), ``pre_adapt_loss``
    (prior on the same K), ``inner_loss`` (prior on the M past), ``grad_norm``.
    """
    if batch.valid.shape[-1] != cfg.segment_length:
        raise ValueError(
            f"segments must have length M+K={cfg.segment_length}, got {batch.valid.shape[-1]}"
        )
    (loss, aux), grads = jax.value_and_grad(batch_meta_loss, has_aux=True)(
        state.params, state.norm, batch, cfg
    )
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"meta_loss": loss, "grad_norm": optax.tree.norm(grads), **aux}
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


@partial(jax.jit, static_argnames="cfg")
def grbal_fit_iteration(
    state: GrBALState, data: Transitions, cfg: GrBALConfig
) -> tuple[GrBALState, dict]:
    """Meta-train on a data set ``(num_traj, T, ...)`` for ``cfg.steps_per_iteration`` steps.

    Recomputes the normaliser from ``data`` first if ``cfg.refit_normalizer``. Each step draws
    ``meta_batch_size`` random segments of length M+K (one task per row). Returns metrics
    averaged over the steps plus ``*_last`` of the final step.
    """
    if cfg.refit_normalizer:
        state = state.replace(norm=compute_normalizer(data))

    def body(st: GrBALState, _: None) -> tuple[GrBALState, dict]:
        rng, k = jax.random.split(st.rng)
        seg = sample_segments(k, data, cfg.meta_batch_size, cfg.segment_length)
        return meta_train_step(st.replace(rng=rng), seg, cfg)

    state, ms = jax.lax.scan(body, state, None, length=cfg.steps_per_iteration)
    metrics = {k: v.mean() for k, v in ms.items()}
    metrics.update({f"{k}_last": v[-1] for k, v in ms.items()})
    return state, metrics


# ----------------------------------------------------------------------------- online history
def history_init(past_m: int, obs_dim: int, act_dim: int, batch_shape: tuple = ()) -> Transitions:
    """Empty FIFO of the last ``M`` transitions: arrays ``(*batch_shape, M, ...)``, valid 0."""
    z = partial(jnp.zeros, dtype=jnp.float32)
    return Transitions(
        z((*batch_shape, past_m, obs_dim)),
        z((*batch_shape, past_m, act_dim)),
        z((*batch_shape, past_m, obs_dim)),
        z((*batch_shape, past_m)),
    )


def history_push(
    hist: Transitions, s: Array, a: Array, s_next: Array, valid: Array | float = 1.0
) -> Transitions:
    """Append one transition (newest last), dropping the oldest. Unbatched: ``(M, ...)``.

    Use ``jax.vmap`` for ``(N, M, ...)`` histories.
    """

    def push(buf: Array, x: Array) -> Array:
        return jnp.concatenate([buf[1:], jnp.asarray(x, buf.dtype)[None]], axis=0)

    return Transitions(
        push(hist.obs, s),
        push(hist.act, a),
        push(hist.next_obs, s_next),
        push(hist.valid, jnp.asarray(valid, jnp.float32)),
    )


def history_clear(hist: Transitions, done: Array) -> Transitions:
    """Invalidate all entries where ``done`` (shape = history batch shape) is 1."""
    keep = 1.0 - jnp.asarray(done, jnp.float32)
    return hist.replace(valid=hist.valid * keep[..., None])


def adapt_online(prior: dict, norm: Normalizer, history: Transitions, cfg: GrBALConfig) -> dict:
    """Test-time adaptation: one inner step from the *prior* on the history ``(M, ...)``.

    Called at every control step; adaptations are never chained. vmap over environments.
    """
    return inner_adapt(prior, norm, history, cfg.inner_lr, cfg.inner_steps, first_order=True)
