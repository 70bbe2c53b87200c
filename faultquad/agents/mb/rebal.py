"""ReBAL: recurrence-based adaptive learner (Nagabandi et al. 2019), an LSTM dynamics model.

:class:`ReBALConfig`; training by truncated BPTT (:func:`rebal_fit_iteration`,
:func:`rebal_train_step`); online, the hidden state as the task estimate
(:func:`rebal_read_history`, :func:`rebal_update_state`); prediction for MPC rollouts
(:func:`rebal_predict`, :func:`rebal_step`). The model and its modes: docs/architecture.md
("Model-based baselines").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from faultquad.agents.mb.dynamics import (
    DynamicsMLP,
    Normalizer,
    Transitions,
    compute_normalizer,
    denormalize_delta,
    normalize_delta,
    normalize_inputs,
    sample_segments,
)

Array = jax.Array
Carry = tuple[Array, Array]  # (c, h), each (*batch, lstm_size)


@dataclasses.dataclass(frozen=True)
class ReBALConfig:
    """ReBAL hyper-parameters."""

    lstm_size: int = 256  # paper: one LSTM layer of 256
    head_hidden: tuple[int, ...] = (256,)
    seq_len: int = 32  # truncated-BPTT segment length
    context_len: int = 16  # online window re-read at each step (< seq_len); = GrBAL's M
    batch_size: int = 64
    lr: float = 1e-3
    max_grad_norm: float | None = 1.0
    steps_per_iteration: int = 500
    refit_normalizer: bool = True
    online_mode: str = "window"  # "window" (re-read history) or "stream" (carry updated)
    propagate_hidden: bool = False  # MPC: False holds the hidden state fixed in rollouts

    def __post_init__(self) -> None:
        object.__setattr__(self, "head_hidden", tuple(int(h) for h in self.head_hidden))
        for name in ("lstm_size", "seq_len", "context_len", "batch_size", "steps_per_iteration"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if any(h <= 0 for h in self.head_hidden):
            raise ValueError(f"head_hidden sizes must be positive, got {self.head_hidden}")
        if self.context_len >= self.seq_len:
            raise ValueError(
                f"context_len ({self.context_len}) must be < seq_len ({self.seq_len}): the "
                "model is only trained to predict after reading up to seq_len - 1 transitions"
            )
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0 or None, got {self.max_grad_norm}")
        if self.online_mode not in ("window", "stream"):
            raise ValueError(f"online_mode must be 'window' or 'stream', got {self.online_mode}")


class ReBALModel(nn.Module):
    """LSTM reader + MLP head."""

    lstm_size: int
    head_hidden: Sequence[int]
    obs_dim: int

    def setup(self) -> None:
        self.cell = nn.OptimizedLSTMCell(self.lstm_size, name="cell")
        self.head = DynamicsMLP(tuple(self.head_hidden), self.obs_dim, name="head")

    def read(self, carry: Carry, x: Array) -> Carry:
        """Consume one normalised transition ``x (..., 2S + A)``."""
        carry, _ = self.cell(carry, x)
        return carry

    def predict(self, h: Array, sa: Array) -> Array:
        """Normalised ``Δs`` for normalised ``sa (..., S + A)`` given ``h`` (broadcast)."""
        h = jnp.broadcast_to(h, (*sa.shape[:-1], h.shape[-1]))
        return self.head(jnp.concatenate([h, sa], axis=-1))

    def __call__(self, carry: Carry, x: Array, sa: Array) -> tuple[Carry, Array]:
        return self.read(carry, x), self.predict(carry[1], sa)


def _model_from_params(params: dict) -> ReBALModel:
    p = params["params"]
    lstm = int(p["cell"]["hi"]["kernel"].shape[-1])
    head = p["head"]
    n = sum(1 for k in head if k.startswith("hidden_"))
    hidden = tuple(int(head[f"hidden_{i}"]["kernel"].shape[-1]) for i in range(n))
    return ReBALModel(lstm, hidden, int(head["out"]["kernel"].shape[-1]))


def init_rebal(rng: Array, obs_dim: int, act_dim: int, cfg: ReBALConfig) -> dict:
    """Initialise ReBAL params."""
    model = ReBALModel(cfg.lstm_size, cfg.head_hidden, obs_dim)
    z = jnp.zeros((1, cfg.lstm_size))
    return model.init(
        rng, (z, z), jnp.zeros((1, 2 * obs_dim + act_dim)), jnp.zeros((1, obs_dim + act_dim))
    )


def rebal_reset_state(params: dict, batch_shape: tuple = ()) -> Carry:
    """Zero carry ``(c, h)`` of shape ``(*batch_shape, lstm_size)``."""
    n = int(params["params"]["cell"]["hi"]["kernel"].shape[-1])
    z = jnp.zeros((*batch_shape, n), jnp.float32)
    return (z, z)


def rebal_reset_where(carry: Carry, done: Array) -> Carry:
    """Zero the carry where ``done`` (shape = carry batch shape) is 1."""
    keep = (1.0 - jnp.asarray(done, jnp.float32))[..., None]
    return jax.tree.map(lambda x: x * keep, carry)


def _read_input(norm: Normalizer, s: Array, a: Array, s_next: Array) -> Array:
    return jnp.concatenate([normalize_inputs(norm, s, a), normalize_delta(norm, s, s_next)], -1)


def rebal_update_state(params: dict, norm: Normalizer, carry: Carry, tr: Transitions) -> Carry:
    """Read one real transition (any batch shape); entries with ``tr.valid = 0`` are skipped."""
    new = _model_from_params(params).apply(
        params, carry, _read_input(norm, tr.obs, tr.act, tr.next_obs), method=ReBALModel.read
    )
    keep = jnp.asarray(tr.valid, jnp.float32)[..., None]
    return jax.tree.map(lambda n, o: keep * n + (1 - keep) * o, new, carry)


def rebal_predict(params: dict, norm: Normalizer, carry: Carry, s: Array, a: Array) -> Array:
    """``s' = s + Δs`` for ``s (..., S), a (..., A)``; ``carry`` broadcasts over leading axes."""
    d = _model_from_params(params).apply(
        params, carry[1], normalize_inputs(norm, s, a), method=ReBALModel.predict
    )
    return s + denormalize_delta(norm, d)


def rebal_step(
    params: dict, norm: Normalizer, carry: Carry, s: Array, a: Array
) -> tuple[Carry, Array]:
    """Predict then read the *predicted* transition (for ``propagate_hidden`` rollouts)."""
    s1 = rebal_predict(params, norm, carry, s, a)
    ones = jnp.ones(s.shape[:-1])
    return rebal_update_state(params, norm, carry, Transitions(s, a, s1, ones)), s1


def rebal_read_history(params: dict, norm: Normalizer, history: Transitions) -> Carry:
    """Zero carry, then read the transitions of ``history (M, ...)`` oldest first."""
    carry = rebal_reset_state(params)

    def body(c: Carry, tr: Transitions) -> tuple[Carry, None]:
        return rebal_update_state(params, norm, c, tr), None

    carry, _ = jax.lax.scan(body, carry, history)
    return carry


def sequence_losses(params: dict, norm: Normalizer, seg: Transitions) -> tuple[Array, Array]:
    """Per-position MSE of normalised Δs over one segment ``(L, ...)`` from a zero carry.

    Returns ``(losses (L,), valid (L,))``; position ``t`` has read ``t`` transitions.
    """
    model = _model_from_params(params)
    x_read = _read_input(norm, seg.obs, seg.act, seg.next_obs)
    sa = normalize_inputs(norm, seg.obs, seg.act)
    target = normalize_delta(norm, seg.obs, seg.next_obs)

    def body(c: Carry, inp: tuple) -> tuple[Carry, Array]:
        x, q, y, v = inp
        new, pred = model.apply(params, c, x, q)
        err = jnp.mean((pred - y) ** 2)
        c = jax.tree.map(lambda n, o: v * n + (1 - v) * o, new, c)
        return c, err

    _, errs = jax.lax.scan(body, rebal_reset_state(params), (x_read, sa, target, seg.valid))
    return errs, seg.valid


@struct.dataclass
class ReBALState:
    """Training state."""

    params: dict
    opt_state: optax.OptState
    norm: Normalizer
    rng: Array
    step: Array


def make_optimizer(cfg: ReBALConfig) -> optax.GradientTransformation:
    """Adam(lr), optionally after global-norm clipping."""
    opt = optax.adam(cfg.lr)
    if cfg.max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), opt)
    return opt


def init_rebal_state(
    rng: Array, norm: Normalizer, cfg: ReBALConfig, obs_dim: int, act_dim: int
) -> ReBALState:
    """Fresh ReBAL model and optimiser state."""
    k1, k2 = jax.random.split(rng)
    params = init_rebal(k1, obs_dim, act_dim, cfg)
    return ReBALState(params, make_optimizer(cfg).init(params), norm, k2, jnp.zeros((), jnp.int32))


def rebal_loss(params: dict, norm: Normalizer, batch: Transitions) -> tuple[Array, dict]:
    """Masked mean over ``(B, L)`` positions of the per-position losses."""
    errs, valid = jax.vmap(sequence_losses, in_axes=(None, None, 0))(params, norm, batch)
    loss = jnp.sum(errs * valid) / jnp.maximum(valid.sum(), 1.0)
    return loss, {"loss_pos0": errs[:, 0].mean(), "loss_pos_last": errs[:, -1].mean()}


@partial(jax.jit, static_argnames="cfg")
def rebal_train_step(
    state: ReBALState, batch: Transitions, cfg: ReBALConfig
) -> tuple[ReBALState, dict]:
    """One Adam step of truncated BPTT on segments ``(B, L, ...)``."""
    (loss, aux), grads = jax.value_and_grad(rebal_loss, has_aux=True)(
        state.params, state.norm, batch
    )
    updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), **aux}
    return state.replace(params=params, opt_state=opt_state, step=state.step + 1), metrics


@partial(jax.jit, static_argnames="cfg")
def rebal_fit_iteration(
    state: ReBALState, data: Transitions, cfg: ReBALConfig
) -> tuple[ReBALState, dict]:
    """Train on ``(num_traj, T, ...)`` for ``cfg.steps_per_iteration`` steps (see GrBAL's)."""
    if cfg.refit_normalizer:
        state = state.replace(norm=compute_normalizer(data))

    def body(st: ReBALState, _: None) -> tuple[ReBALState, dict]:
        rng, k = jax.random.split(st.rng)
        seg = sample_segments(k, data, cfg.batch_size, cfg.seq_len)
        return rebal_train_step(st.replace(rng=rng), seg, cfg)

    state, ms = jax.lax.scan(body, state, None, length=cfg.steps_per_iteration)
    metrics = {k: v.mean() for k, v in ms.items()}
    metrics.update({f"{k}_last": v[-1] for k, v in ms.items()})
    return state, metrics
