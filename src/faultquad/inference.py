"""numpy-only inference for exported policies (see :mod:`faultquad.export`).

This module imports nothing but the standard library and numpy — no jax, flax or mujoco, and
no other faultquad module — so it can be copied next to an export and used on a robot's
computer as a standalone file.

An export is a directory with ``params.npz`` (flattened parameter arrays, keys like
``actor/params/mlp/hidden_0/kernel``) and ``manifest.json`` (observation layout, joint order,
action mode and bounds, network layer lists, latent size; see ``faultquad.export``).
GrBAL / ReBAL exports (``format`` ``faultquad-dynamics-model``) hold a dynamics model for MPC,
not a policy: :class:`Policy` refuses them (``faultquad.evaluate`` runs them).

Maths (method.md §5): the actor is an MLP with ReLU hidden layers on ``concat(obs, z)``; its
output splits into (mean, log_std) of a tanh-Gaussian and the deterministic action is
``tanh(mean)``. The context encoder maps each transition ``c_n`` to ``(mu_n, var_n)`` with
``var_n = softplus(raw) + min_var``; the posterior is the product of Gaussians (eq. 11),
``var = 1 / sum(1 / var_n)``, ``mu = var * sum(mu_n / var_n)``, and its mean is used as z.
Observations are normalised before the networks with the manifest's
``observation_normalization`` (``(obs - offset) * scale``, as in training): :meth:`Policy.act`
takes raw observations, :meth:`Policy.context` builds encoder input from raw transitions.

Usage::

    policy = Policy.load("export_dir")
    ctx = policy.context(obs, act, rew, next_obs)  # raw (N, ...) transitions -> (N, context_dim)
    z = policy.infer_latent(ctx)             # (N, context_dim) -> (latent_size,)
    a = policy.act(obs, z)                   # raw (37,) or (B, 37) -> in [-1, 1]
    q_des = policy.joint_targets(a, q_ref)   # rad, per the manifest's action mode
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

MANIFEST_NAME = "manifest.json"
PARAMS_NAME = "params.npz"
FORMAT_NAME = "faultquad-policy"
FORMAT_VERSION = 1
#: GrBAL / ReBAL exports: a learned dynamics model for MPC, not a policy (refused here).
MB_FORMAT_NAME = "faultquad-dynamics-model"
MB_FORMAT_VERSION = 1


class ExportFormatError(ValueError):
    """An export directory whose manifest or arrays do not match the expected format."""


def _softplus(x: np.ndarray) -> np.ndarray:
    return np.logaddexp(x, 0.0)


_ACTIVATIONS = {
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "linear": lambda x: x,
}


def resolve_export_dir(path: str | os.PathLike[str]) -> Path:
    """The export directory for ``path`` (the directory, its manifest.json or its params.npz)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"policy export not found: {p}")
    if p.is_file():
        if p.name not in (MANIFEST_NAME, PARAMS_NAME):
            raise ExportFormatError(
                f"{p} is a file; pass an export directory (with {MANIFEST_NAME} and {PARAMS_NAME})"
            )
        p = p.parent
    for name in (MANIFEST_NAME, PARAMS_NAME):
        if not (p / name).is_file():
            raise FileNotFoundError(f"{p} is not a policy export: {name} is missing")
    return p


class _MLP:
    """A dense stack ``x -> act_i(x @ W_i + b_i)`` in float64."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], activations: list[str]):
        self.weights = weights
        self.activations = [_ACTIVATIONS[a] for a in activations]

    @property
    def in_size(self) -> int:
        return int(self.weights[0][0].shape[0])

    @property
    def out_size(self) -> int:
        return int(self.weights[-1][0].shape[1])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        for (w, b), act in zip(self.weights, self.activations, strict=True):
            x = act(x @ w + b)
        return x


def _build_mlp(spec: Mapping[str, Any], arrays: Mapping[str, np.ndarray], what: str) -> _MLP:
    layers = spec.get("layers")
    if not layers:
        raise ExportFormatError(f"manifest: networks.{what}.layers is missing or empty")
    prefix = spec.get("prefix", what)
    weights, acts = [], []
    for layer in layers:
        name = layer["name"]
        kk, bk = f"{prefix}/{name}/kernel", f"{prefix}/{name}/bias"
        if kk not in arrays or bk not in arrays:
            raise ExportFormatError(f"{PARAMS_NAME}: {kk!r} or {bk!r} is missing")
        w = np.asarray(arrays[kk], np.float64)
        b = np.asarray(arrays[bk], np.float64)
        if w.ndim != 2 or b.shape != (w.shape[1],):
            raise ExportFormatError(f"{what} layer {name}: bad shapes {w.shape}, {b.shape}")
        if weights and weights[-1][0].shape[1] != w.shape[0]:
            raise ExportFormatError(f"{what} layer {name}: input {w.shape[0]} does not chain")
        act = layer.get("activation", "linear")
        if act not in _ACTIVATIONS:
            raise ExportFormatError(f"{what} layer {name}: unknown activation {act!r}")
        weights.append((w, b))
        acts.append(act)
    return _MLP(weights, acts)


def _normalization(manifest: Mapping[str, Any], obs_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) of ``observation_normalization`` (identity when the manifest has none)."""
    norm = manifest.get("observation_normalization")
    if norm is None:
        return np.zeros(obs_size), np.ones(obs_size)
    try:
        # float32 first: the networks were trained on float32 (obs - offset) * scale
        offset = np.asarray(np.asarray(norm["offset"], np.float32), np.float64)
        scale = np.asarray(np.asarray(norm["scale"], np.float32), np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise ExportFormatError(f"manifest: malformed observation_normalization ({e})") from e
    if offset.shape != (obs_size,) or scale.shape != (obs_size,):
        raise ExportFormatError(
            f"manifest: observation_normalization offset/scale must have {obs_size} values, got "
            f"{offset.shape} and {scale.shape}"
        )
    formula = norm.get("formula", "(obs - offset) * scale")
    if formula.replace(" ", "") != "(obs-offset)*scale":
        raise ExportFormatError(f"manifest: unsupported observation_normalization {formula!r}")
    return offset, scale


class Policy:
    """An exported actor (and context encoder) evaluated with numpy."""

    def __init__(self, manifest: Mapping[str, Any], arrays: Mapping[str, np.ndarray]):
        if manifest.get("format") == MB_FORMAT_NAME:
            raise ExportFormatError(
                f"this is a {manifest.get('method', 'GrBAL/ReBAL')} dynamics-model export "
                f"(format {MB_FORMAT_NAME!r}), not a policy: its actions come from sampling MPC "
                "on the learned model, which numpy inference does not run; evaluate it (or its "
                "run directory) with python -m faultquad.evaluate"
            )
        if manifest.get("format") != FORMAT_NAME:
            raise ExportFormatError(
                f"manifest: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}"
            )
        if int(manifest.get("format_version", -1)) > FORMAT_VERSION:
            raise ExportFormatError(
                f"manifest: format_version {manifest.get('format_version')} is newer than this "
                f"reader ({FORMAT_VERSION})"
            )
        self.manifest = dict(manifest)
        try:
            nets = manifest["networks"]
            action = manifest["action"]
            self.obs_size = int(manifest["observation"]["size"])
            self.latent_size = int(manifest["latent_size"])
            self.action_size = int(action["size"])
            self.action_mode = str(action["mode"])
            self.joint_names: tuple[str, ...] = tuple(action["joint_order"])
            self.bound = np.asarray(action["bound"], np.float64)
            self.j_init = np.asarray(action["j_init"], np.float64)
            self.joint_range = np.asarray(action["joint_range"], np.float64)
        except (KeyError, TypeError) as e:
            raise ExportFormatError(f"manifest: missing or malformed field {e}") from e
        self.actor = _build_mlp(nets["actor"], arrays, "actor")
        if self.actor.in_size != self.obs_size + self.latent_size:
            raise ExportFormatError(
                f"actor input {self.actor.in_size} != obs {self.obs_size} + z {self.latent_size}"
            )
        if self.actor.out_size != 2 * self.action_size:
            raise ExportFormatError(
                f"actor output {self.actor.out_size} != 2 * action size {self.action_size}"
            )
        self.obs_offset, self.obs_scale = _normalization(manifest, self.obs_size)
        self.encoder: _MLP | None = None
        self.min_var = 0.0
        self.context_dim = 0
        if self.latent_size > 0:
            if "encoder" not in nets:
                raise ExportFormatError("manifest: latent_size > 0 but networks.encoder missing")
            enc = nets["encoder"]
            self.encoder = _build_mlp(enc, arrays, "encoder")
            if self.encoder.out_size != 2 * self.latent_size:
                raise ExportFormatError(
                    f"encoder output {self.encoder.out_size} != 2 * latent {self.latent_size}"
                )
            if enc.get("var_transform", "softplus") != "softplus":
                raise ExportFormatError(f"unsupported var_transform {enc.get('var_transform')!r}")
            self.min_var = float(enc.get("min_var", 0.0))
            self.context_dim = self.encoder.in_size
        for name, arr in (("bound", self.bound), ("j_init", self.j_init)):
            if arr.shape != (self.action_size,):
                raise ExportFormatError(f"manifest: action.{name} must have {self.action_size}")
        if self.joint_range.shape != (self.action_size, 2):
            raise ExportFormatError(f"manifest: action.joint_range must be ({self.action_size}, 2)")

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Policy:
        """Load an export directory (or its manifest.json / params.npz)."""
        d = resolve_export_dir(path)
        try:
            manifest = json.loads((d / MANIFEST_NAME).read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ExportFormatError(f"{d / MANIFEST_NAME}: not valid JSON ({e})") from e
        with np.load(d / PARAMS_NAME, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        return cls(manifest, arrays)

    # -- observations -----------------------------------------------------------------------------

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Network input from a raw observation: ``(obs - offset) * scale`` (the manifest's
        ``observation_normalization``; identity for exports without one)."""
        o = np.asarray(obs, np.float64)
        if o.shape[-1:] != (self.obs_size,):
            raise ValueError(f"obs must be (..., {self.obs_size}), got {o.shape}")
        return (o - self.obs_offset) * self.obs_scale

    @property
    def uses_next_obs(self) -> bool:
        """Whether a context transition holds s' (context_dim = 2 obs + action + 1)."""
        return self.context_dim == 2 * self.obs_size + self.action_size + 1

    def context(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray | None = None,
    ) -> np.ndarray:
        """Encoder input rows ``concat(norm(s), a, r[, norm(s')])`` from *raw* observations
        ``(..., obs)``, actions ``(..., action)`` and rewards ``(...)``."""
        parts = [self.normalize(obs), np.asarray(action, np.float64)]
        parts.append(np.asarray(reward, np.float64)[..., None])
        if self.uses_next_obs:
            if next_obs is None:
                raise ValueError("this policy's context includes next_obs; pass it")
            parts.append(self.normalize(next_obs))
        return np.concatenate(parts, axis=-1)

    # -- latent ---------------------------------------------------------------------------------

    def posterior(
        self, context: np.ndarray, mask: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(mu, var) of q(z | c_1..N), eq. 11, for context ``(..., N, context_dim)``.

        Masked-out or absent transitions are ignored; with none left it is the prior N(0, I).
        """
        if self.encoder is None:
            c = np.asarray(context)
            shape = c.shape[:-2] + (0,) if c.ndim >= 2 else (0,)
            return np.zeros(shape), np.ones(shape)
        c = np.asarray(context, np.float64)
        if c.ndim < 2 or c.shape[-1] != self.context_dim:
            raise ValueError(f"context must be (..., N, {self.context_dim}), got {c.shape}")
        out = self.encoder(c)
        mu_n, raw = out[..., : self.latent_size], out[..., self.latent_size :]
        var_n = _softplus(raw) + self.min_var
        prec = 1.0 / var_n
        if mask is not None:
            prec = prec * np.asarray(mask, np.float64)[..., None]
        total = prec.sum(axis=-2)
        has = total > 0
        safe = np.where(has, total, 1.0)
        var = np.where(has, 1.0 / safe, 1.0)
        mu = np.where(has, (prec * mu_n).sum(axis=-2) / safe, 0.0)
        return mu, var

    def infer_latent(self, context: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Posterior mean z for context ``(N, context_dim)`` (or batched ``(..., N, dim)``)."""
        mu, _ = self.posterior(context, mask)
        return mu.astype(np.float32)

    def prior_z(self) -> np.ndarray:
        """The prior's mean (zeros), the z of the first, context-free phase of adaptation."""
        return np.zeros(self.latent_size, np.float32)

    def sample_prior(self, rng: np.random.Generator) -> np.ndarray:
        """A draw z ~ N(0, I) from the prior."""
        return rng.standard_normal(self.latent_size).astype(np.float32)

    # -- action ---------------------------------------------------------------------------------

    def mean_log_std(
        self, obs: np.ndarray, z: np.ndarray | None = None, normalized: bool = False
    ) -> tuple[np.ndarray, ...]:
        """(mean, log_std) of the actor's pre-tanh Gaussian for raw obs ``(..., obs_size)``
        (``normalized=True``: obs is already the network input)."""
        o = np.asarray(obs, np.float64)
        if o.shape[-1:] != (self.obs_size,):
            raise ValueError(f"obs must be (..., {self.obs_size}), got {o.shape}")
        if not normalized:
            o = self.normalize(o)
        if self.latent_size > 0:
            zz = np.zeros(self.latent_size) if z is None else np.asarray(z, np.float64)
            if zz.shape[-1:] != (self.latent_size,):
                raise ValueError(f"z must be (..., {self.latent_size}), got {zz.shape}")
            lead = np.broadcast_shapes(o.shape[:-1], zz.shape[:-1])
            x = np.concatenate(
                [
                    np.broadcast_to(o, lead + o.shape[-1:]),
                    np.broadcast_to(zz, lead + zz.shape[-1:]),
                ],
                axis=-1,
            )
        else:
            x = o
        out = self.actor(x)
        return out[..., : self.action_size], out[..., self.action_size :]

    def act(
        self, obs: np.ndarray, z: np.ndarray | None = None, normalized: bool = False
    ) -> np.ndarray:
        """Deterministic action ``tanh(mean)`` in [-1, 1], ``(..., action_size)`` float32.

        ``obs`` is the raw observation (normalised here per the manifest) unless
        ``normalized``. ``z`` defaults to the prior mean (zeros); it broadcasts against obs'
        batch dims.
        """
        mean, _ = self.mean_log_std(obs, z, normalized)
        return np.tanh(mean).astype(np.float32)

    def joint_targets(self, action: np.ndarray, q_ref: np.ndarray | None = None) -> np.ndarray:
        """Desired joint angles (rad) for a policy action, per the manifest's action mode.

        ``residual``: ``q_ref + bound * clip(a)`` (q_ref: the gait generator's targets, needed);
        ``absolute``: ``j_init + bound * clip(a)``; ``joint``: the action itself. Clipped to the
        joint ranges, in the manifest's joint order.
        """
        a = np.asarray(action, np.float64)
        if self.action_mode == "residual":
            if q_ref is None:
                raise ValueError("residual action mode needs q_ref (the reference joint targets)")
            q = np.asarray(q_ref, np.float64) + self.bound * np.clip(a, -1.0, 1.0)
        elif self.action_mode == "absolute":
            q = self.j_init + self.bound * np.clip(a, -1.0, 1.0)
        elif self.action_mode == "joint":
            q = a
        else:
            raise ExportFormatError(f"unknown action mode {self.action_mode!r}")
        return np.clip(q, self.joint_range[:, 0], self.joint_range[:, 1]).astype(np.float32)
