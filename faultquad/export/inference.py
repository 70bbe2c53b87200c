"""numpy-only inference for exported policies (see :mod:`faultquad.export.export`).

Imports only the standard library and numpy (no jax, flax or mujoco): :class:`Policy` (actor and
context encoder) works as a standalone copy of this file; :class:`Controller` (trot generator +
policy + adaptation, ``step(obs, foot_force, reward) -> q_des``) also needs the faultquad package
(:mod:`faultquad.envs.gaitcore`), but not its JAX dependencies. Export format, maths and usage:
docs/architecture.md ("Export format", "Deployment runtime (inference)").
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
#: The actor's log-std clip when the manifest gives none (the trained actor's defaults).
LOG_STD_BOUNDS = (-20.0, 2.0)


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


def _yaw_index(manifest: Mapping[str, Any]) -> int:
    """Where the base yaw (rad) lies in the raw observation: the last entry of the layout's
    ``roll_pitch_yaw`` (the generator's heading feedback reads it); the exporter's layout
    (:data:`faultquad.envs.layout.OBSERVATION_LAYOUT`) where the manifest records none. Called by
    :class:`Controller` only, which needs the faultquad package anyway."""
    from faultquad.envs.layout import OBSERVATION_LAYOUT

    layout = manifest["observation"].get("layout") or OBSERVATION_LAYOUT
    for part in layout:
        if part.get("name") == "roll_pitch_yaw":
            return int(part["stop"]) - 1
    raise ExportFormatError("manifest: observation.layout has no 'roll_pitch_yaw' entry")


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


def product_of_gaussians(
    mu: np.ndarray, var: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 11: ``(mu, var)`` ``(..., L)`` of the product of the Gaussians ``(..., N, L)``;
    masked-out entries (mask ``(..., N)`` False) are ignored, none left gives the prior N(0, I)."""
    prec = 1.0 / np.asarray(var, np.float64)
    if mask is not None:
        prec = prec * np.asarray(mask, np.float64)[..., None]
    total = prec.sum(axis=-2)
    has = total > 0
    safe = np.where(has, total, 1.0)
    post_var = np.where(has, 1.0 / safe, 1.0)
    post_mu = np.where(has, (prec * np.asarray(mu, np.float64)).sum(axis=-2) / safe, 0.0)
    return post_mu, post_var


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
        self.log_std_bounds = (
            float(nets["actor"].get("log_std_min", LOG_STD_BOUNDS[0])),
            float(nets["actor"].get("log_std_max", LOG_STD_BOUNDS[1])),
        )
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
        return product_of_gaussians(*self.encode(c), mask)

    def encode(self, context: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-transition ``(mu_n, var_n)``, each ``(..., latent_size)``, of encoder input rows
        ``(..., context_dim)`` (no posterior yet: :func:`product_of_gaussians` combines them)."""
        if self.encoder is None:
            raise ValueError("this policy has no context encoder (latent_size 0)")
        c = np.asarray(context, np.float64)
        if c.shape[-1:] != (self.context_dim,):
            raise ValueError(f"context must be (..., {self.context_dim}), got {c.shape}")
        out = self.encoder(c)
        mu_n, raw = out[..., : self.latent_size], out[..., self.latent_size :]
        return mu_n, _softplus(raw) + self.min_var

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
        (``normalized=True``: obs is already the network input); log_std clipped to
        :attr:`log_std_bounds` as the trained actor clips it."""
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
        log_std = np.clip(out[..., self.action_size :], *self.log_std_bounds)
        return out[..., : self.action_size], log_std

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


# --------------------------------------------------------------------------------------------
# Controller: generator + encoder + actor + adaptation protocol

PROTOCOLS: tuple[str, ...] = ("explore", "online")
DEFAULT_CONTEXT_SIZE = 100  # online buffer when the manifest has no networks.encoder.context_size


def _gaitcore() -> Any:
    """:mod:`faultquad.envs.gaitcore`, the trot generator's maths (numpy-only; imported here, not at
    the top, so that :class:`Policy` alone still works from a copy of this file)."""
    try:
        from faultquad.envs import gaitcore
    except ImportError as e:
        raise ImportError(
            "Controller needs the faultquad package (faultquad.envs.gaitcore: the trot reference "
            f"generator, numpy-only); install it or put it on sys.path ({e})"
        ) from e
    return gaitcore


def _per_joint_gain(values: Any, n: int, what: str) -> np.ndarray:
    v = np.asarray(values, np.float64).ravel()
    if v.size == 3:
        v = np.tile(v, n // 3)
    if v.shape != (n,):
        raise ExportFormatError(f"manifest: env.{what} must have 3 (per kind) or {n} values")
    return v


def _optional_per_joint(values: Any, n: int, what: str) -> np.ndarray | None:
    if values is None:
        return None
    v = np.asarray(values, np.float64).ravel()
    if v.shape != (n,):
        raise ExportFormatError(f"manifest: action.{what} must have {n} values, got {v.size}")
    return v


def lock_mask(lock_hint: Any, names: tuple[str, ...]) -> np.ndarray:
    """Bool mask over the motors ``names`` of a lock hint: ``None`` (healthy), ``"FL_knee"``,
    ``"FL_hip+HR_knee"``, a list of names or a bool mask; ValueError if malformed."""
    if lock_hint is None:
        return np.zeros(len(names), bool)
    if isinstance(lock_hint, str):
        text = lock_hint.strip()
        parts = [] if text == "none" else [p.strip() for p in text.split("+")]
    else:
        arr = np.asarray(lock_hint)
        if arr.dtype == bool:
            if arr.shape != (len(names),):
                raise ValueError(f"a lock mask must be ({len(names)},) bool, got {arr.shape}")
            return arr.copy()
        parts = [str(p) for p in lock_hint]
    unknown = [p for p in parts if p not in names]
    if unknown:
        raise ValueError(
            f"lock hint {lock_hint!r}: unknown motor(s) {unknown}; give motor names joined "
            f"by '+' (angles and onsets are not needed), from {', '.join(names)}"
        )
    return np.isin(np.asarray(names), parts)


class Controller:
    """An exported policy as a robot controller: ``step(obs, foot_force, reward) -> q_des``.

    One object holds the trot reference generator pi_G (:mod:`faultquad.envs.gaitcore`, stepped as
    :mod:`faultquad.envs.env` steps it), the context encoder, the actor and the adaptation protocol:

    * ``"explore"`` (the paper's explore-then-act): the first ``explore_steps`` control steps act
      with z = the prior mean and the deterministic policy while their transitions
      ``(obs, action, reward, next_obs)`` are collected; from then on z is the posterior mean of
      those transitions, held.
    * ``"online"``: before every step z is the posterior mean of the episode's newest
      ``online_context`` transitions (the prior at the first step).

    Policies without an encoder (latent size 0) just act. The reward of a transition is known
    only after it, so ``step`` takes the reward of the *previous* control step (the one that led
    to ``obs``), from the caller (the env's reward, whatever its terms); it is needed only while
    transitions are collected (every step but the first under ``online``, steps 1 ..
    ``explore_steps`` under ``explore``) and ignored otherwise.

    ``reset(lock_hint)`` starts an episode; ``lock_hint`` names the locked motors as far as they
    are known (``None`` = healthy, ``"FL_knee"``, ``"FL_hip+HR_knee"``, a list of names or a
    (12,) bool mask). Only the generator uses it: a lock on a FL motor makes FR its reference
    leg (as in training, where the env tells pi_G the locks in force); :meth:`set_lock_hint`
    changes it mid-episode (a lock that strikes later). Time is ``steps * ctrl_dt``, accumulated
    in float32 as the env does, so the gait clock's events land on the same steps.

    Attributes from the manifest: ``ctrl_dt`` (s), ``kp`` (N·m/rad) and ``kd`` (N·m·s/rad) per
    joint of the PD law the policy was trained with (``tau = kp (q_des - q) - kd qd``),
    ``torque_limit`` (N·m; tau is clipped to it) and ``speed_limit`` (rad/s; no torque in the
    driving direction beyond it), ``joint_names`` (the order of obs joints and of q_des) and
    ``joint_range`` (rad, q_des is clipped to it).
    """

    def __init__(
        self,
        policy: Policy,
        protocol: str = "explore",
        explore_steps: int = 50,
        online_context: int | None = None,
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if explore_steps < 1:
            raise ValueError(f"explore_steps must be >= 1, got {explore_steps}")
        core = _gaitcore()
        m = policy.manifest
        env = m.get("env") or {}
        gen = m.get("generator") if m.get("generator") is not None else env.get("gait")
        missing = [f"env.{k}" for k in ("ctrl_dt", "pd_kp", "pd_kd") if k not in env]
        if gen is None:
            missing.insert(0, "generator")
        if missing:
            raise ExportFormatError(
                "manifest: the controller needs the generator's parameters and the env's "
                f"ctrl_dt, pd_kp and pd_kd; missing: {', '.join(missing)} (the exports of "
                "training runs have them)"
            )
        try:
            self.gait_config = core.config_from_dict(gen)
        except (TypeError, ValueError) as e:
            raise ExportFormatError(f"manifest: bad generator parameters ({e})") from e
        if policy.joint_names != core.robot.JOINT_NAMES:
            raise ExportFormatError(
                f"manifest: joint order {policy.joint_names} differs from the generator's "
                f"{core.robot.JOINT_NAMES}"
            )
        self.policy = policy
        self.protocol = protocol
        self.explore_steps = int(explore_steps)
        enc = dict(m["networks"].get("encoder") or {})
        self.online_context = int(online_context or enc.get("context_size", DEFAULT_CONTEXT_SIZE))
        if self.online_context < 1:
            raise ValueError(f"online_context must be >= 1, got {self.online_context}")
        self.ctrl_dt = float(env["ctrl_dt"])
        n = policy.action_size
        self.kp = _per_joint_gain(env["pd_kp"], n, "pd_kp")
        self.kd = _per_joint_gain(env["pd_kd"], n, "pd_kd")
        self.joint_names = policy.joint_names
        self.joint_range = policy.joint_range
        act = m["action"]
        # per-joint torque (N·m) and speed (rad/s) limits of the PD law the policy was trained
        # with (None in exports written before the manifest carried them)
        self.torque_limit = _optional_per_joint(act.get("torque_limit"), n, "torque_limit")
        self.speed_limit = _optional_per_joint(act.get("speed_limit"), n, "speed_limit")
        self.generator = core.ReferenceGenerator(self.gait_config)
        self.yaw_index = _yaw_index(m)
        self.reset()

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        protocol: str = "explore",
        explore_steps: int = 50,
        online_context: int | None = None,
    ) -> Controller:
        """The controller of an export directory (or its manifest.json / params.npz)."""
        return cls(Policy.load(path), protocol, explore_steps, online_context)

    # -- episode ----------------------------------------------------------------------------

    def lock_mask(self, lock_hint: Any) -> np.ndarray:
        """(12,) bool mask of a lock hint (see the class docstring); ValueError if malformed."""
        return lock_mask(lock_hint, self.joint_names)

    def reset(self, lock_hint: Any = None, keep_latent: bool = False) -> None:
        """Start an episode (step 0, time 0, no context) with the locks named by ``lock_hint``
        in force; z = the prior mean, or with ``keep_latent`` the posterior mean of what the
        previous episode collected, held from the first step (the paper's protocol: a short
        exploration episode, then the task episode with the inferred z)."""
        latent = self.policy.latent_size
        if keep_latent and self.protocol != "explore":
            raise ValueError("reset(keep_latent=True) is for the explore protocol only")
        kept = self.posterior_mean() if keep_latent and latent > 0 else None
        self._lock = self.lock_mask(lock_hint)
        self.generator.reset(self._lock)
        self.steps = 0
        self.time = np.float32(0.0)
        cap = self.online_context if self.protocol == "online" else self.explore_steps
        self._mu = np.zeros((cap, latent))
        self._var = np.ones((cap, latent))
        self._valid = np.zeros(cap, bool)
        self._ptr = 0
        self._held: np.ndarray | None = kept
        self._adapted = kept is not None
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self.z: np.ndarray | None = self.policy.prior_z() if latent > 0 else None
        self.q_ref: np.ndarray | None = None
        self.action: np.ndarray | None = None

    def posterior_mean(self) -> np.ndarray:
        """The posterior mean z of the transitions collected so far (the prior mean if none);
        the held z once the exploration is over."""
        if self._held is not None:
            return self._held.copy()
        mu, _ = product_of_gaussians(self._mu, self._var, self._valid)
        return mu.astype(np.float32)

    def set_lock_hint(self, lock_hint: Any) -> None:
        """The locks in force from the next step on (e.g. a lock that struck mid-episode)."""
        self._lock = self.lock_mask(lock_hint)

    @property
    def locks(self) -> np.ndarray:
        """(12,) bool: the locks the generator takes as in force (a copy)."""
        return self._lock.copy()

    @property
    def phase(self) -> str:
        """``"explore"`` (prior z, collecting), ``"act"`` (held posterior z), ``"online"`` or
        ``"none"`` (no encoder)."""
        if self.policy.latent_size == 0:
            return "none"
        if self.protocol == "online":
            return "online"
        return "explore" if self.steps < self.explore_steps and not self._adapted else "act"

    def _collecting(self) -> bool:
        """Whether the transition that ended at this step goes into the context."""
        if self.policy.latent_size == 0 or self._prev is None or self._adapted:
            return False
        return self.protocol == "online" or self.steps <= self.explore_steps

    def _add_transition(self, obs: np.ndarray, reward: float | None) -> None:
        if reward is None:
            raise ValueError(
                f"step {self.steps} ({self.protocol} protocol) needs reward=: the reward of the "
                "previous control step's transition, for the context"
            )
        prev_obs, prev_action = self._prev  # type: ignore[misc]
        row = self.policy.context(prev_obs, prev_action, np.float64(reward), obs)
        mu, var = self.policy.encode(row)
        self._mu[self._ptr], self._var[self._ptr], self._valid[self._ptr] = mu, var, True
        self._ptr = (self._ptr + 1) % len(self._valid)

    def _latent(self) -> np.ndarray | None:
        if self.policy.latent_size == 0:
            return None
        if self.phase == "explore":
            return self.policy.prior_z()
        z = self.posterior_mean()
        if self.phase == "act":
            self._held = z
        return z

    def step(
        self, obs: np.ndarray, foot_force: np.ndarray, reward: float | None = None
    ) -> np.ndarray:
        """Desired joint angles q_des (12,) float32 (rad, ``joint_names`` order) for this
        control step.

        Args:
            obs: the raw (37,) observation (docs/architecture.md layout).
            foot_force: (4,) vertical foot contact forces (N), FL FR HL HR, measured with obs.
            reward: the reward of the previous control step's transition (see the class
                docstring); ignored when no transition is being collected.
        """
        o = np.asarray(obs, np.float32)
        if o.shape != (self.policy.obs_size,):
            raise ValueError(f"obs must be ({self.policy.obs_size},), got {o.shape}")
        force = np.asarray(foot_force, np.float32)
        if force.shape != (4,):
            raise ValueError(f"foot_force must be (4,) N (FL FR HL HR), got {force.shape}")
        for what, v in (("obs", o), ("foot_force", force)):
            if not np.all(np.isfinite(v)):
                bad = np.flatnonzero(~np.isfinite(v)).tolist()
                raise ValueError(f"{what} has non-finite entries at {bad}; no target is sent")
        if self._collecting():
            self._add_transition(o, reward)
        self.z = self._latent()
        self.q_ref = self.generator.step(self.time, force, self._lock, o[self.yaw_index])
        self.action = self.policy.act(o, self.z)
        q_des = self.policy.joint_targets(self.action, self.q_ref)
        self._prev = (o, self.action)
        self.steps += 1
        self.time = np.float32(self.time + np.float32(self.ctrl_dt))
        return q_des
