"""``python -m faultquad.evaluate``: batched Table III sweeps of trained policies (docs/method.md).

    python -m faultquad.evaluate SOURCE [SOURCE ...] --locks test --seeds 3 --episodes 64 --out DIR

Each SOURCE is one of

* ``run``: a training run directory (``config.json`` + checkpoints,
  :mod:`faultquad.agents.pearl.train`);
* ``export``: a policy export directory (``manifest.json`` + ``params.npz``,
  :mod:`faultquad.export.export`);
* ``mb``: a GrBAL / ReBAL run directory (:mod:`faultquad.agents.mb.train`, detected by
  ``train_mb.is_mb_run``): the learned dynamics model and normaliser of its newest checkpoint,
  driven by its MPC controller in the run's env config (``absolute`` action mode by default);
* ``mb_export``: a dynamics-model export of such a run (``python -m faultquad.export``,
  manifest ``format`` ``faultquad-dynamics-model``), evaluated exactly like its run directory;
* the literal ``reference`` (the zero-residual trot generator pi_G, ``residual`` action mode).

Every source is one method, one row per criterion in the table (name: the run's
``config.method``, e.g. ``grbal`` / ``rebal``, the export's ``manifest["method"]``,
``reference``, or ``--names``).

The whole sweep of a source — every lock x seed x episode — is ONE jitted program: a ``vmap``
over (lock, seed, episode) of a ``lax.scan`` over control steps that calls
``FaultQuadEnv.step`` directly (no ``VecEnv``, so no auto-reset). An episode is frozen at its
first ``done``: the state stops changing and the record is padded with the last state. A step
whose physics exploded (``info["nan_reset"]``) counts as a fall and freezes the episode at the
state *before* the explosion (``step`` would otherwise hand back a fresh reset). Trajectories
include the reset pose as their first point (``T + 1`` points for ``T`` control steps).

Seeds: for a run trained with ``num_seeds > 1`` the seed axis is the trained seeds (the first
``min(--seeds, num_seeds)``); otherwise (single-seed runs, exports, GrBAL/ReBAL, ``reference``)
the seeds are ``--seeds`` independent evaluation rng streams of the one policy or model.
Episode ``e`` of seed slot ``s`` uses the key ``fold_in(fold_in(PRNGKey(--seed), s), e)`` for
every lock and every source (common random numbers), so a run directory and its export give
identical numbers.

Adaptation (context methods, latent size > 0; paper §II-C, docs/method.md §5):

* ``--protocol explore`` (default): an exploration rollout of ``--explore-steps`` control steps
  (default 50 = 1 s) from its own reset under the same lock, with z = the prior mean (or a draw
  from the prior, ``--explore-z sample``) and the deterministic (or stochastic,
  ``--explore-policy stochastic``) policy; then z = the posterior mean ``infer_posterior`` of all
  valid exploration transitions (those up to the first done; exploded steps left out), each
  ``transition_to_context(norm(s), a, r, norm(s'))`` (``s'`` only where the agent was trained
  with ``use_next_obs_in_context``; ``norm`` as ``train.normalize_obs`` / the export's
  ``observation_normalization``); then the scored episode from a fresh reset with that z and the
  deterministic policy. Exploration starts at episode time 0, so a lock with a later onset is not
  yet in force during it — use ``online`` for those.
* ``--protocol online``: a single scored episode; before every step z is the posterior mean of
  the episode's own transitions so far, kept in a ring buffer of the newest ``--online-context``
  transitions (default: the agent's training ``context_size``) with a validity mask (all masked
  = the prior, the first step). Each transition is encoded once when it enters the buffer; the
  posterior is the product of the buffered Gaussians (eq. 11, ``product_of_gaussians``), the
  same numbers ``infer_posterior`` gives on the buffer.

Non-context methods (latent size 0) and ``reference`` run only the scored episode.

GrBAL / ReBAL (``mb`` sources) adapt by design, online, and have no exploration phase (the
``--protocol`` options do not apply to them): the scored episode runs the run's controller
through ``train_mb.episode_hooks`` — before every step GrBAL takes one inner SGD step from the
meta-trained prior on the episode's last ``grbal.past_m`` transitions, ReBAL re-reads its last
``rebal.context_len`` transitions from a zero LSTM carry (``online_mode="window"``) or carries
its recurrent state (``"stream"``) — and plans with its sampling MPC. ``--mpc-candidates`` /
``--mpc-horizon`` override the planner size of these sources at evaluation time.

Keys inside an episode: ``jax.random.split(key, 5)`` gives (exploration reset, exploration z,
exploration steps, scored reset, scored steps); the scored episode is ``run_episode(env,
env.reset(k[3], fault), T, ..., k[4])`` for every kind of source.

Several devices (``--devices N``, 0 = all; :mod:`faultquad.training.distributed`): the lock and
episode axes are flattened into one batch, padded to a multiple of N (padding repeats the last item
and is dropped afterwards) and sharded over a 1-D mesh (``NamedSharding``; policy or model
parameters replicated, the seed axis kept whole on every device); the numbers are those of the
one-device sweep. Multi-host: only process 0 writes ``--out``.

Outputs in ``--out``: ``table.md`` (Table III layout, header with the protocol), ``results.csv``,
``results.json`` (:func:`faultquad.eval.metrics.write_results`, plus a ``"_meta"`` entry with the
protocol, lengths, seeds and sources), ``episodes.npz`` (per-episode criteria, keys
``method/lock/criterion``, arrays (seeds, episodes)), ``latents.npz`` (context methods: the z of
every scored episode, keys ``method/lock``, (seeds, episodes, latent)) and ``fig_latents.png``
(their PCA, front-leg training locks against the others) with ``latents.md`` (how far each
lock's z lies from the training locks'), ``trajectories.npz``
(base xy paths, keys ``method/lock``, (seeds x episodes, points, 2), every 5th control step and
the last),
``fig2_trajectories.png``; with
``--reward-curves`` ``fig3_rewards.png`` (run directories' ``metrics.jsonl``), with
``--snapshots`` ``fig4_snapshots.png`` (one rendered episode per method, needs a headless GL
backend). ``--out`` must be a new or empty directory; ``--overwrite`` reuses one, deleting only
these files (:data:`OUTPUT_NAMES`) before the new ones are written, so no earlier sweep's file
is left beside the new table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.agents.pearl import networks as nets
from faultquad.agents.pearl.replay import transition_to_context
from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.eval import metrics
from faultquad.training import distributed, runs

REFERENCE = "reference"
PROTOCOLS: tuple[str, ...] = ("explore", "online")


class EvaluationError(ValueError):
    """A source or option that cannot be evaluated; the message says why."""


# --------------------------------------------------------------------------- protocol


@dataclass(frozen=True)
class Protocol:
    """How a context method adapts before / while it is scored (module docstring)."""

    kind: str = "explore"
    explore_steps: int = 50
    explore_z: str = "mean"  # "mean" (prior mean) or "sample" (z ~ N(0, I))
    explore_policy: str = "deterministic"  # or "stochastic"
    online_context: int = 0  # ring-buffer size; 0 = the agent's training context_size

    def __post_init__(self) -> None:
        if self.kind not in PROTOCOLS:
            raise EvaluationError(f"protocol must be one of {PROTOCOLS}, got {self.kind!r}")
        if self.explore_steps < 1:
            raise EvaluationError(f"explore_steps must be >= 1, got {self.explore_steps}")
        if self.explore_z not in ("mean", "sample"):
            raise EvaluationError(f"explore_z must be 'mean' or 'sample', got {self.explore_z!r}")
        if self.explore_policy not in ("deterministic", "stochastic"):
            raise EvaluationError(
                f"explore_policy must be 'deterministic' or 'stochastic', got "
                f"{self.explore_policy!r}"
            )
        if self.online_context < 0:
            raise EvaluationError(f"online_context must be >= 0, got {self.online_context}")


# --------------------------------------------------------------------------- sources


@dataclass
class PolicySource:
    """One method to evaluate: its env settings and policy parameters (leading seed axis)."""

    name: str
    kind: str  # "run", "export", "mb", "mb_export" or "reference"
    path: str | None
    env_config: fq_env.EnvConfig
    networks: nets.PearlNetworks | None = None
    actor: Any = None  # params with a leading axis of trained seeds
    encoder: Any = None  # idem, or None for latent size 0
    num_trained_seeds: int = 1
    obs_offset: np.ndarray | None = None
    obs_scale: np.ndarray | None = None
    context_size: int = 100
    info: dict[str, Any] = field(default_factory=dict)
    # GrBAL / ReBAL ("mb", "mb_export"): the MPC controller, its params, what it is built from
    controller: Any = None  # train_mb.MBController (static, closed over by the sweep)
    model_params: Any = None  # train_mb.MBParams (no seed axis)
    mb: MBSpec | None = None

    @property
    def latent_size(self) -> int:
        return 0 if self.networks is None else self.networks.latent_size


@dataclass(frozen=True)
class MBSpec:
    """What a GrBAL/ReBAL controller (and so its compiled sweep) is built from; hashable."""

    method: str  # "grbal" or "rebal"
    model: Any  # GrBALConfig | ReBALConfig
    mpc: Any  # MPCConfig
    env: fq_env.EnvConfig  # the run's env config (the MPC reward's weights)

    @staticmethod
    def from_manifest(manifest: dict[str, Any], source: str) -> MBSpec:
        """From a ``train_mb.manifest_for`` manifest (a run's or a dynamics-model export's)."""
        from faultquad.agents.mb import train as train_mb
        from faultquad.agents.mb.grbal import GrBALConfig
        from faultquad.agents.mb.mpc import MPCConfig
        from faultquad.agents.mb.rebal import ReBALConfig

        method = manifest.get("method")
        if method not in train_mb.METHODS:
            raise EvaluationError(f"{source}: method {method!r} is not one of {train_mb.METHODS}")
        cls = GrBALConfig if method == "grbal" else ReBALConfig
        return MBSpec(
            method=method,
            model=runs.config_from_dict(
                cls, manifest.get(method) or {}, source=source, stored=True
            ),
            mpc=runs.config_from_dict(
                MPCConfig, manifest.get("mpc") or {}, source=source, stored=True
            ),
            env=runs.config_from_dict(
                fq_env.EnvConfig, manifest.get("env") or {}, source=source, stored=True
            ),
        )

    def make_controller(self) -> Any:
        from faultquad.agents.mb import train as train_mb
        from faultquad.agents.mb.grbal import GrBALConfig
        from faultquad.agents.mb.rebal import ReBALConfig

        grbal = self.model if self.method == "grbal" else GrBALConfig()
        rebal = self.model if self.method == "rebal" else ReBALConfig()
        return train_mb.make_mb_controller(self.method, grbal, rebal, self.mpc, self.env)

    def info(self) -> dict[str, Any]:
        """Planner and online-adaptation settings, for results.json."""
        m = self.model
        out: dict[str, Any] = {
            "mpc_num_candidates": self.mpc.num_candidates,
            "mpc_horizon": self.mpc.horizon,
            "mpc_cem_iterations": self.mpc.cem_iterations,
            "action_mode": self.env.action.mode,
        }
        if self.method == "grbal":
            out.update(past_m=m.past_m, inner_lr=m.inner_lr, inner_steps=m.inner_steps)
        else:
            out.update(online_mode=m.online_mode, context_len=m.context_len)
        return out


def reference_source(env_config: fq_env.EnvConfig | None = None) -> PolicySource:
    """The zero-residual generator policy pi_G (residual action mode)."""
    cfg = env_config or fq_env.EnvConfig()
    cfg = dataclasses.replace(cfg, action=dataclasses.replace(cfg.action, mode="residual"))
    return PolicySource(name=REFERENCE, kind="reference", path=None, env_config=cfg)


def load_run_source(run_dir: str | Path) -> PolicySource:
    """A training run directory (newest checkpoint, all trained seeds)."""
    from faultquad.agents.pearl import train

    config, trainer, state, step = train.load_run(run_dir)
    params = state.agent.params
    latent = trainer.networks.latent_size
    return PolicySource(
        name=config.method,
        kind="run",
        path=str(run_dir),
        env_config=config.env,
        networks=trainer.networks,
        actor=params.actor,
        encoder=params.encoder if latent > 0 else None,
        num_trained_seeds=config.num_seeds,
        obs_offset=np.asarray(train.OBS_OFFSET, np.float32),
        obs_scale=np.asarray(train.OBS_SCALE, np.float32),
        context_size=config.agent.context_size,
        info={"checkpoint_iteration": int(step), "num_seeds_trained": config.num_seeds},
    )


def _unflatten(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, Any]:
    from faultquad.export.export import unflatten_params

    return jax.tree.map(jnp.asarray, unflatten_params(arrays, prefix))


def load_export_source(export_dir: str | Path) -> PolicySource:
    """A policy export: the exported arrays run through the same JAX networks as a run."""
    from faultquad.export import inference

    d = inference.resolve_export_dir(export_dir)
    manifest = json.loads((d / inference.MANIFEST_NAME).read_text(encoding="utf-8"))
    if manifest.get("format") == inference.MB_FORMAT_NAME:
        return load_mb_export_source(d)
    if manifest.get("format") != inference.FORMAT_NAME:
        raise EvaluationError(f"{d}: manifest format {manifest.get('format')!r} is not a policy")
    with np.load(d / inference.PARAMS_NAME, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    spec = manifest["networks"]
    latent = int(manifest["latent_size"])
    obs_size = int(manifest["observation"]["size"])
    action_size = int(manifest["action"]["size"])
    actor_spec, enc_spec = spec["actor"], spec.get("encoder") or {}
    actor_hidden = [int(ly["out"]) for ly in actor_spec["layers"][:-1]]
    enc_hidden = [int(ly["out"]) for ly in enc_spec.get("layers", [])[:-1]] or [1]
    context_dim = int(enc_spec.get("context_dim", 0))
    use_next = latent == 0 or context_dim == 2 * obs_size + action_size + 1
    networks = nets.make_networks(
        obs_size,
        action_size,
        latent_size=latent,
        encoder_hidden=enc_hidden,
        actor_hidden=actor_hidden,
        use_next_obs_in_context=use_next,
        min_var=float(enc_spec.get("min_var", 1e-6)),
        log_std_min=float(actor_spec.get("log_std_min", -20.0)),
        log_std_max=float(actor_spec.get("log_std_max", 2.0)),
    )
    if latent > 0 and networks.context_dim != context_dim:
        raise EvaluationError(
            f"{d}: encoder context_dim {context_dim} fits neither (s, a, r) nor (s, a, r, s')"
        )
    add_seed = lambda tree: jax.tree.map(lambda x: x[None], tree)  # noqa: E731
    actor = add_seed(_unflatten(arrays, "actor"))
    encoder = add_seed(_unflatten(arrays, "encoder")) if latent > 0 else None
    env_config = runs.config_from_dict(
        fq_env.EnvConfig, manifest.get("env") or {}, source=str(d), stored=True
    )
    mode = manifest["action"]["mode"]
    if env_config.action.mode != mode:
        env_config = dataclasses.replace(
            env_config, action=dataclasses.replace(env_config.action, mode=mode)
        )
    norm = manifest.get("observation_normalization")
    if norm is None:
        offset, scale = np.zeros(obs_size, np.float32), np.ones(obs_size, np.float32)
    else:
        offset = np.asarray(norm["offset"], np.float32)
        scale = np.asarray(norm["scale"], np.float32)
    return PolicySource(
        name=str(manifest.get("method") or d.name),
        kind="export",
        path=str(d),
        env_config=env_config,
        networks=networks,
        actor=actor,
        encoder=encoder,
        num_trained_seeds=1,
        obs_offset=offset,
        obs_scale=scale,
        context_size=int(enc_spec.get("context_size", 100)),
        info={
            k: manifest[k]
            for k in ("checkpoint_iteration", "seed_index", "run_dir")
            if k in manifest
        },
    )


def _mb_source(
    name: str, kind: str, path: str, manifest: dict[str, Any], params: Any, controller: Any = None
) -> PolicySource:
    spec = MBSpec.from_manifest(manifest, source=path)
    return PolicySource(
        name=name,
        kind=kind,
        path=path,
        env_config=spec.env,
        num_trained_seeds=1,
        controller=controller if controller is not None else spec.make_controller(),
        model_params=params,
        mb=spec,
        info={
            **{k: manifest[k] for k in ("checkpoint_iteration", "run_dir") if k in manifest},
            **spec.info(),
        },
    )


def load_mb_source(run_dir: str | Path) -> PolicySource:
    """A GrBAL / ReBAL run directory: its newest checkpoint's model under its MPC controller."""
    from faultquad.agents.mb import train as train_mb

    controller, params, manifest = train_mb.load_mb_controller(run_dir)
    return _mb_source(manifest["method"], "mb", str(run_dir), manifest, params, controller)


def load_mb_export_source(export_dir: str | Path) -> PolicySource:
    """A dynamics-model export (:func:`faultquad.export.export.export_mb_model`) of a GrBAL/ReBAL
    run."""
    from faultquad.export import export, inference

    d = Path(export_dir)
    try:
        manifest, params = export.load_mb_model(d)
    except inference.ExportFormatError as e:
        raise EvaluationError(str(e)) from None
    return _mb_source(str(manifest.get("method") or d.name), "mb_export", str(d), manifest, params)


def with_mpc(source: PolicySource, **overrides: Any) -> PolicySource:
    """A GrBAL/ReBAL source with planner settings replaced (e.g. ``num_candidates=200``)."""
    if source.mb is None:
        raise EvaluationError(f"{source.name}: MPC settings apply only to GrBAL/ReBAL sources")
    try:
        mpc = dataclasses.replace(source.mb.mpc, **overrides)
    except (TypeError, ValueError) as e:
        raise EvaluationError(f"{source.name}: bad MPC override {overrides}: {e}") from None
    spec = dataclasses.replace(source.mb, mpc=mpc)
    info = {**source.info, **spec.info()}
    return dataclasses.replace(source, mb=spec, controller=spec.make_controller(), info=info)


def load_source(spec: str) -> PolicySource:
    """``reference``, a run directory (PEARL/SAC or GrBAL/ReBAL) or an export directory (policy
    or dynamics model); EvaluationError otherwise."""
    if spec == REFERENCE:
        return reference_source()
    path = Path(spec)
    if not path.exists():
        raise EvaluationError(f"source {spec!r} is neither 'reference' nor an existing directory")
    if (path / "config.json").is_file():
        from faultquad.agents.mb import train as train_mb

        try:
            if train_mb.is_mb_run(path):
                return load_mb_source(path)
            return load_run_source(path)
        except FileNotFoundError as e:
            raise EvaluationError(
                f"run directory {path} has no checkpoint to evaluate ({e})"
            ) from e
    if (path / "manifest.json").is_file() and (path / "params.npz").is_file():
        return load_export_source(path)
    raise EvaluationError(
        f"source {spec!r} is neither a run directory (config.json) nor an export "
        "(manifest.json + params.npz)"
    )


# --------------------------------------------------------------------------- rollout


def _freeze(keep: jax.Array, old: Any, new: Any) -> Any:
    return jax.tree.map(lambda a, b: jnp.where(keep, a, b), old, new)


def run_episode(
    env: Any,
    state0: fq_env.State,
    n_steps: int,
    act: Any,
    observe: Any,
    carry: Any,
    key: jax.Array,
    record_qpos: bool = False,
) -> tuple[dict[str, Any], Any]:
    """One episode of ``n_steps`` control steps from ``state0``, frozen at its first done.

    ``act(carry, state, key) -> action``; after each step ``observe(carry, state, action,
    stepped, valid) -> (carry, out)`` sees the transition (``valid``: the episode was not done
    before this step and the step did not explode). A done episode keeps its last state; an
    exploded step (``info["nan_reset"]``) ends the episode as a fall and keeps the state before
    it. Returns (record, last carry), record = ``{"xy" (T+1, 2), "yaw" (T+1,), "fallen" (T+1,)
    (1 at the step the episode fell or exploded), "nan_reset" (T+1,), "valid" (T,), "out" (T,
    ...) [, "qpos" (T+1, nq)]}``, the first point being ``state0``.
    """

    def body(c, k):
        state, done, pcarry = c
        action = act(pcarry, state, k)
        stepped = env.step(state, action)
        nan = stepped.info["nan_reset"] > 0
        valid = ~done & ~nan
        new_state = _freeze(done | nan, state, stepped)
        fallen = jnp.where(
            done, 0.0, jnp.maximum(stepped.info["terminated"], stepped.info["nan_reset"])
        )
        pcarry, out = observe(pcarry, state, action, stepped, valid)
        rec = {
            "xy": new_state.info["base_pos"][:2],
            "yaw": new_state.info["yaw"],
            "fallen": fallen,
            "nan_reset": jnp.where(done, 0.0, stepped.info["nan_reset"]),
            "valid": valid,
            "out": out,
        }
        if record_qpos:
            rec["qpos"] = new_state.data.qpos
        return (new_state, done | (stepped.done > 0), pcarry), rec

    keys = jax.random.split(key, n_steps)
    (_, _, carry), rec = jax.lax.scan(body, (state0, jnp.bool_(False), carry), keys)
    first = {
        "xy": state0.info["base_pos"][:2],
        "yaw": state0.info["yaw"],
        "fallen": jnp.zeros((), rec["fallen"].dtype),
        "nan_reset": jnp.zeros((), rec["nan_reset"].dtype),
    }
    if record_qpos:
        first["qpos"] = state0.data.qpos
    out = {k: jnp.concatenate([v[None], rec[k]]) for k, v in first.items()}
    out["valid"] = rec["valid"]
    out["out"] = rec["out"]
    return out, carry


def _no_observe(carry, state, action, stepped, valid):
    return carry, None


def zero_action_policy(env: Any):
    """``act`` of the reference policy pi_G: zero residual."""
    return lambda carry, state, key: jnp.zeros(env.action_size, jnp.float32)


def _spec_key(source: PolicySource) -> tuple[Any, ...]:
    """What the compiled sweep of a source depends on besides the arrays passed to it."""
    if source.mb is not None:
        return ("mb", source.mb)  # method, model / MPC config, the controller's env config
    n = source.networks
    if n is None:
        return ("reference",)
    enc = n.encoder
    return (
        n.obs_size, n.action_size, n.latent_size, n.use_next_obs_in_context,
        tuple(n.actor.hidden_sizes), n.actor.log_std_min, n.actor.log_std_max,
        None if enc is None else (tuple(enc.hidden_sizes), enc.min_var),
    )  # fmt: skip


_SWEEP_CACHE: dict[tuple[Any, ...], Any] = {}


def make_episode_fn(
    networks: nets.PearlNetworks | None,
    env: Any,
    protocol: Protocol,
    online_context: int,
    record_qpos: bool = False,
    controller: Any = None,
):
    """``(actor, encoder, offset, scale, fault, key) -> record`` of one scored episode,
    including the adaptation the protocol prescribes for a context method.

    With a GrBAL/ReBAL ``controller`` (``train_mb.MBController``; ``networks`` None) ``actor``
    is its ``MBParams`` and the episode runs ``train_mb.episode_hooks`` (online model
    adaptation, no exploration); ``encoder``, ``offset`` and ``scale`` are unused."""
    n_steps = env.episode_steps
    latent = 0 if networks is None else networks.latent_size

    def episode(actor, encoder, offset, scale, fault, key):
        k_explore_reset, k_explore_z, k_explore, k_reset, k_scored = jax.random.split(key, 5)

        def norm(o):
            return (o - offset) * scale

        def policy_action(z, state, k, stochastic=False):
            obs = norm(state.obs)
            if stochastic:
                return nets.policy_sample(networks, actor, obs, z, k)[0]
            return nets.policy_deterministic(networks, actor, obs, z)

        def context_row(state, action, stepped):
            nxt = norm(stepped.info["next_obs"]) if networks.use_next_obs_in_context else None
            return transition_to_context(norm(state.obs), action, stepped.reward, nxt)

        extra: dict[str, Any] = {}
        if controller is not None:
            from faultquad.agents.mb import train as train_mb

            act, observe, carry = train_mb.episode_hooks(controller, actor)
        elif networks is None:
            act, observe, carry = zero_action_policy(env), _no_observe, None
        elif latent == 0:
            act = lambda c, s, k: policy_action(None, s, k)  # noqa: E731
            observe, carry = _no_observe, None
        elif protocol.kind == "explore":
            if protocol.explore_z == "sample":
                z0 = jax.random.normal(k_explore_z, (latent,))
            else:
                z0 = jnp.zeros((latent,))
            stochastic = protocol.explore_policy == "stochastic"

            def explore_observe(c, state, action, stepped, valid):
                return c, context_row(state, action, stepped)

            s0 = env.reset(k_explore_reset, fault)
            explore, _ = run_episode(
                env, s0, protocol.explore_steps,
                lambda c, s, k: policy_action(z0, s, k, stochastic), explore_observe, None,
                k_explore,
            )  # fmt: skip
            z, _ = nets.infer_posterior(networks, encoder, explore["out"], explore["valid"])
            extra = {
                "z": z,
                "explore_transitions": jnp.sum(explore["valid"]),
                "explore_fell": jnp.max(explore["fallen"]),
            }
            act = lambda c, s, k: policy_action(z, s, k)  # noqa: E731
            observe, carry = _no_observe, None
        else:  # online: posterior of this episode's newest transitions before every step
            k_buf = online_context
            carry = (
                jnp.zeros((k_buf, latent)),
                jnp.ones((k_buf, latent)),
                jnp.zeros((k_buf,), bool),
                jnp.int32(0),
            )

            def online_act(c, state, k):
                mu_buf, var_buf, mask, _ = c
                z, _ = nets.product_of_gaussians(mu_buf, var_buf, mask)
                return policy_action(z, state, k)

            def online_observe(c, state, action, stepped, valid):
                mu_buf, var_buf, mask, ptr = c
                mu_n, var_n = networks.encoder.apply(
                    encoder, context_row(state, action, stepped)[None]
                )
                mu_buf = jnp.where(valid, mu_buf.at[ptr].set(mu_n[0]), mu_buf)
                var_buf = jnp.where(valid, var_buf.at[ptr].set(var_n[0]), var_buf)
                mask = jnp.where(valid, mask.at[ptr].set(True), mask)
                ptr = jnp.where(valid, (ptr + 1) % k_buf, ptr)
                return (mu_buf, var_buf, mask, ptr), None

            act, observe = online_act, online_observe
        s0 = env.reset(k_reset, fault)
        rec, last = run_episode(env, s0, n_steps, act, observe, carry, k_scored, record_qpos)
        rec.pop("out")
        rec.pop("valid")
        if networks is not None and latent > 0 and protocol.kind == "online":
            extra = {"z": nets.product_of_gaussians(last[0], last[1], last[2])[0]}
        rec.update(extra)
        return rec

    return episode


def sweep_fn(
    source: PolicySource, env_config: fq_env.EnvConfig, protocol: Protocol, record_qpos: bool
):
    """The jitted sweep ``(actor, encoder, offset, scale, faults (L, 12), keys (S, E))`` ->
    records ``(L, S, E, ...)``: a vmap over (lock, seed, episode) of :func:`make_episode_fn`
    (``actor``: the policy's params, or a GrBAL/ReBAL source's ``MBParams``, leading seed axis).
    Cached on what it depends on, so a run and its export share one compiled program."""
    context = source.latent_size > 0
    online_k = (protocol.online_context or source.context_size) if context else 0
    key = (_spec_key(source), env_config, protocol if context else None, online_k, record_qpos)
    if key not in _SWEEP_CACHE:
        env = fq_env.FaultQuadEnv(env_config)
        ep = make_episode_fn(
            source.networks, env, protocol, online_k, record_qpos, source.controller
        )
        over_e = jax.vmap(ep, in_axes=(None, None, None, None, None, 0))
        over_s = jax.vmap(over_e, in_axes=(0, 0, None, None, None, 0))
        over_l = jax.vmap(over_s, in_axes=(None, None, None, None, 0, None))
        _SWEEP_CACHE[key] = (env, jax.jit(over_l))
    return _SWEEP_CACHE[key]


def sharded_sweep_fn(
    source: PolicySource,
    env_config: fq_env.EnvConfig,
    protocol: Protocol,
    record_qpos: bool,
    num_devices: int,
):
    """:func:`sweep_fn` with the (lock x episode) batch sharded over ``num_devices`` devices.

    Same signature and result ``(L, S, E, ...)``; inside, a vmap over seeds of a vmap over the
    flattened, padded lock x episode axis, jitted with that axis split over the mesh."""
    context = source.latent_size > 0
    online_k = (protocol.online_context or source.context_size) if context else 0
    key = (
        "sharded", num_devices, _spec_key(source), env_config, protocol if context else None,
        online_k, record_qpos,
    )  # fmt: skip
    if key not in _SWEEP_CACHE:
        env = fq_env.FaultQuadEnv(env_config)
        mesh = distributed.make_mesh(num_devices)
        ep = make_episode_fn(
            source.networks, env, protocol, online_k, record_qpos, source.controller
        )
        over_m = jax.vmap(ep, in_axes=(None, None, None, None, 0, 0))
        over_s = jax.vmap(over_m, in_axes=(0, 0, None, None, None, 0))
        rep = distributed.replicated_sharding(mesh)
        items = jax.sharding.NamedSharding(mesh, distributed.sharded_spec(0))
        per_seed = jax.sharding.NamedSharding(mesh, distributed.sharded_spec(1))
        jitted = jax.jit(
            over_s, in_shardings=(rep, rep, rep, rep, items, per_seed), out_shardings=per_seed
        )

        def run(actor, encoder, offset, scale, fault, keys):
            num_locks = jax.tree.leaves(fault)[0].shape[0]
            num_seeds, episodes = keys.shape[:2]
            m = num_locks * episodes
            pad = distributed.pad_to_multiple(m, num_devices)
            idx = np.minimum(np.arange(pad), m - 1)  # padding repeats the last item
            lock_idx, ep_idx = idx // episodes, idx % episodes
            fault_m = jax.tree.map(lambda x: jnp.asarray(x)[lock_idx], fault)
            keys_m = jnp.asarray(keys)[:, ep_idx]
            out = distributed.to_host(jitted(actor, encoder, offset, scale, fault_m, keys_m))

            def unflatten(x):
                x = np.asarray(x)[:, :m].reshape((num_seeds, num_locks, episodes) + x.shape[2:])
                return np.swapaxes(x, 0, 1)

            return jax.tree.map(unflatten, out)

        _SWEEP_CACHE[key] = (env, run)
    return _SWEEP_CACHE[key]


def episode_keys(seed: int, num_seeds: int, episodes: int) -> jax.Array:
    """``(S, E)`` keys: ``fold_in(fold_in(PRNGKey(seed), s), e)`` (shared by locks, sources)."""
    base = jax.random.PRNGKey(seed)
    return jnp.stack(
        [
            jnp.stack([jax.random.fold_in(jax.random.fold_in(base, s), e) for e in range(episodes)])
            for s in range(num_seeds)
        ]
    )


@dataclass
class SweepResult:
    """Everything one source's sweep produced (numpy arrays, axes (lock, seed, episode, ...))."""

    source: PolicySource
    locks: tuple[str, ...]
    records: dict[str, np.ndarray]
    per_episode: dict[str, dict[str, np.ndarray]]  # {lock: {criterion: (S, E)}}
    num_seeds: int
    episodes: int
    n_steps: int
    duration: float
    v_d: float
    wall_s: float
    seed_axis: str


def evaluate_source(
    source: PolicySource,
    fault_set: faults.FaultSet,
    seeds: int = 3,
    episodes: int = 64,
    protocol: Protocol | None = None,
    episode_length: float | None = None,
    seed: int = 0,
    record_qpos: bool = False,
    num_devices: int = 1,
) -> SweepResult:
    """Run one source's whole sweep (one jitted call) and compute the Table III criteria.

    ``num_devices`` > 1 (0: all) shards the sweep (:func:`sharded_sweep_fn`)."""
    if seeds < 1 or episodes < 1:
        raise EvaluationError(f"seeds and episodes must be >= 1, got {seeds}, {episodes}")
    protocol = protocol or Protocol()
    env_config = source.env_config
    if episode_length is not None:
        env_config = dataclasses.replace(env_config, episode_length_s=float(episode_length))
    t0 = time.time()
    try:
        num_devices = distributed.resolve_num_devices(num_devices)
    except ValueError as e:
        raise EvaluationError(f"--devices: {e}") from None
    if num_devices > 1:
        env, fn = sharded_sweep_fn(source, env_config, protocol, record_qpos, num_devices)
    else:
        env, fn = sweep_fn(source, env_config, protocol, record_qpos)
    if source.num_trained_seeds > 1:
        n_seeds = min(seeds, source.num_trained_seeds)
        seed_axis = f"trained seeds 0..{n_seeds - 1}"
        take = lambda x: jnp.asarray(x)[:n_seeds]  # noqa: E731
    else:
        n_seeds = seeds
        seed_axis = f"evaluation rng seeds (one {'model' if source.mb else 'policy'})"
        take = lambda x: jnp.broadcast_to(jnp.asarray(x)[:1], (n_seeds,) + x.shape[1:])  # noqa: E731
    if source.mb is not None:  # the one model, broadcast over the evaluation seeds
        actor = jax.tree.map(lambda x: take(jnp.asarray(x)[None]), source.model_params)
        encoder = jnp.zeros((n_seeds,))
        offset = scale = jnp.zeros(())
    elif source.networks is None:
        actor = jnp.zeros((n_seeds,))
        encoder = jnp.zeros((n_seeds,))
        offset = scale = jnp.zeros(())
    else:
        actor = jax.tree.map(take, source.actor)
        encoder = (
            jax.tree.map(take, source.encoder) if source.encoder is not None
            else jnp.zeros((n_seeds,))
        )  # fmt: skip
        offset, scale = jnp.asarray(source.obs_offset), jnp.asarray(source.obs_scale)
    keys = episode_keys(seed, n_seeds, episodes)
    out = fn(actor, encoder, offset, scale, fault_set.faults, keys)
    records = {k: np.asarray(v) for k, v in jax.block_until_ready(out).items()}
    n_steps = env.episode_steps
    duration = n_steps * env_config.ctrl_dt
    v_d = env_config.target_velocity
    per_ep = metrics.episode_metrics(
        records["xy"], records["yaw"], records["fallen"], v_d=v_d, duration=duration
    )
    per_episode = {
        lock: {crit: np.asarray(v[i]) for crit, v in per_ep.items()}
        for i, lock in enumerate(fault_set.names)
    }
    return SweepResult(
        source=source, locks=tuple(fault_set.names), records=records, per_episode=per_episode,
        num_seeds=n_seeds, episodes=episodes, n_steps=n_steps, duration=duration, v_d=v_d,
        wall_s=time.time() - t0, seed_axis=seed_axis,
    )  # fmt: skip


# --------------------------------------------------------------------------- reporting


def protocol_meta(protocol: Protocol, source: PolicySource) -> dict[str, Any]:
    """What adaptation a source got, for results.json."""
    if source.mb is not None:
        m = source.mb.model
        if source.mb.method == "grbal":
            how = (
                f"GrBAL: {m.inner_steps} inner SGD step(s) (lr {m.inner_lr}) from the "
                f"meta-trained prior on the last M={m.past_m} transitions, every step"
            )
        elif m.online_mode == "stream":
            how = "ReBAL: recurrent state carried over the episode's transitions"
        else:
            how = (
                f"ReBAL: recurrent state re-read from a zero carry over the last "
                f"{m.context_len} transitions, every step"
            )
        return {
            "kind": "online model adaptation",
            "how": how,
            "exploration": "none (adapts by design)",
            "planner": f"MPC, {source.mb.mpc.num_candidates} candidates x horizon "
            f"{source.mb.mpc.horizon}, {source.mb.mpc.cem_iterations} CEM iterations",
        }
    if source.latent_size == 0:
        return {"kind": "none", "why": "no context encoder" if source.networks else "reference"}
    if protocol.kind == "explore":
        return {
            "kind": "explore",
            "explore_steps": protocol.explore_steps,
            "explore_z": "prior mean" if protocol.explore_z == "mean" else "prior sample",
            "explore_policy": protocol.explore_policy,
            "scored_z": "posterior mean of the exploration transitions",
            "scored_policy": "deterministic",
        }
    return {
        "kind": "online",
        "context_buffer": protocol.online_context or source.context_size,
        "scored_z": "posterior mean of the episode's newest transitions, updated every step",
        "scored_policy": "deterministic",
    }


def protocol_text(protocol: Protocol, ctrl_dt: float) -> str:
    if protocol.kind == "explore":
        return (
            f"context methods: exploration rollout of {protocol.explore_steps} steps "
            f"({protocol.explore_steps * ctrl_dt:g} s, z = prior "
            f"{'mean' if protocol.explore_z == 'mean' else 'sample'}, {protocol.explore_policy} "
            "policy), then the scored episode from a fresh reset with the posterior-mean z "
            "(deterministic policy)"
        )
    return (
        f"context methods: online adaptation, z = posterior mean of the episode's newest "
        f"{protocol.online_context or 'context_size'} transitions, updated every step "
        "(deterministic policy)"
    )


def adaptation_text(results: dict[str, SweepResult], protocol: Protocol, ctrl_dt: float) -> str:
    """The table header's adaptation sentence for the kinds of sources present."""
    sources = [r.source for r in results.values()]
    parts = []
    if any(s.latent_size > 0 for s in sources):
        parts.append(protocol_text(protocol, ctrl_dt))
    if any(s.mb is not None for s in sources):
        parts.append(
            "GrBAL/ReBAL: online model adaptation before every step (GrBAL: one inner SGD step "
            "on the last M transitions; ReBAL: recurrent state), MPC, no exploration"
        )
    parts.append("non-context methods and reference: none")
    return "; ".join(parts)


def reward_curves(run_dir: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per-seed (env steps of that seed, episode return) curves from a run's ``metrics.jsonl``.

    The logged ``env_steps`` of a run with K vmapped seeds (``episode_return/seed<k>`` keys) is
    the total over the seeds; each seed's curve is put on its own K-th of it.
    """
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise EvaluationError(f"{path} not found (no training metrics)")
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    seed_keys = sorted(
        {k for r in recs for k in r if k.startswith("episode_return/seed")},
        key=lambda k: int(k.rsplit("seed", 1)[1]),
    )
    keys = seed_keys or ["episode_return"]
    steps = np.array([float(r.get("env_steps", r["step"])) for r in recs]) / len(keys)
    out = []
    for k in keys:
        y = np.array([float(r[k]) if r.get(k) is not None else math.nan for r in recs])
        out.append((steps, y))
    return out


def _unique_names(sources: list[PolicySource], names: list[str] | None) -> list[str]:
    if names is not None:
        if len(names) != len(sources):
            raise EvaluationError(f"--names gives {len(names)} names for {len(sources)} sources")
        result = names
    else:
        result = [s.name for s in sources]
    dup = sorted({n for n in result if result.count(n) > 1})
    if dup:
        raise EvaluationError(
            f"method name(s) {', '.join(dup)} appear more than once; give --names"
        )
    bad = [n for n in result if not n or n.startswith("_")]
    if bad:
        raise EvaluationError(f"method names must be non-empty and not start with '_': {bad}")
    return result


def render_snapshot_strip(
    results: dict[str, SweepResult], lock: str, path: Path, frames: int = 6
) -> Path:
    """fig4: one rendered strip per method (episode 0 of seed 0 under ``lock``), stacked."""
    import matplotlib.pyplot as plt

    from faultquad.envs import robot
    from faultquad.eval import figures

    model = robot.load_model("scene.xml")
    strips = []
    for i, (name, res) in enumerate(results.items()):
        li = res.locks.index(lock)
        qpos = res.records["qpos"][li, 0, 0]
        one = path.with_name(f"{path.stem}_{i}.png")
        figures.render_snapshots(model, qpos, one, n=frames)
        strips.append((name, plt.imread(one)))
        one.unlink()
    fig, axes = plt.subplots(len(strips), 1, figsize=(12, 2.2 * len(strips)), squeeze=False)
    for ax, (name, img) in zip(axes[:, 0], strips, strict=True):
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(f"{name} — {lock}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return path


TRAJECTORY_STRIDE = 5  # control steps between the saved trajectory points (0.1 s)


def _subsample_path(xy: np.ndarray) -> np.ndarray:
    """``(N, T, 2)`` -> every TRAJECTORY_STRIDE-th point along T, the last point always kept."""
    idx = np.arange(0, xy.shape[1], TRAJECTORY_STRIDE)
    if idx[-1] != xy.shape[1] - 1:
        idx = np.append(idx, xy.shape[1] - 1)
    return np.asarray(xy)[:, idx]


def latent_table(latents: dict[str, dict[str, np.ndarray]], train_locks: Sequence[str]) -> str:
    """Markdown: per method and lock, how far the lock's mean z lies from the nearest training
    lock's and how widely its episodes spread (:func:`faultquad.eval.figures.latent_separation`,
    per seed, then mean and range over seeds)."""
    from faultquad.eval import figures

    lines = [
        "# Inferred z per lock (units: mean distance between the training locks' mean z)",
        "",
        "nearest: distance of the lock's mean z to the nearest training lock's; spread: RMS "
        "distance of its episodes' z to their mean. Mean over seeds [min, max].",
        "",
        "| method | lock | nearest | spread |",
        "| --- | --- | --- | --- |",
    ]
    for method, by_lock in latents.items():
        if sum(k in train_locks for k in by_lock) < 2:
            continue
        seeds = min(np.shape(v)[0] for v in by_lock.values())
        per_seed = [
            figures.latent_separation({k: v[s] for k, v in by_lock.items()}, train_locks)
            for s in range(seeds)
        ]
        for lock in by_lock:
            cells = []
            for key in ("nearest", "spread"):
                vals = np.array([p[lock][key] for p in per_seed])
                cells.append(f"{vals.mean():.2f} [{vals.min():.2f}, {vals.max():.2f}]")
            lines.append(f"| {method} | {lock} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def write_outputs(
    results: dict[str, SweepResult],
    out_dir: Path,
    protocol: Protocol,
    meta: dict[str, Any],
) -> dict[str, Path]:
    """table.md, results.csv, results.json (+ _meta), episodes.npz, trajectories.npz,
    fig2_trajectories.png."""
    from faultquad.eval import figures

    first = next(iter(results.values()))
    locks = list(first.locks)
    table = {name: metrics.summarize(res.per_episode) for name, res in results.items()}
    paths = metrics.write_results(table, out_dir, locks=locks)
    ctrl_dt = first.duration / first.n_steps
    header = (
        f"# Table III — {first.duration:g} s episodes ({first.n_steps} control steps), "
        f"v_d = {first.v_d} m/s (ideal {first.v_d * first.duration:g} m)\n\n"
        f"mean ± std over seeds (episodes averaged per seed, population std); "
        + "; ".join(
            f"{n}: {r.num_seeds} × {r.episodes} episodes ({r.seed_axis})"
            for n, r in results.items()
        )
        + f".\nAdaptation: {adaptation_text(results, protocol, ctrl_dt)}.\n\n"
    )
    paths["table"].write_text(
        header + metrics.table3_markdown(table, locks=locks), encoding="utf-8"
    )
    tree = json.loads(paths["json"].read_text(encoding="utf-8"))
    tree["_meta"] = meta
    paths["json"].write_text(json.dumps(tree, indent=2) + "\n", encoding="utf-8")
    arrays = {
        f"{name}/{lock}/{crit}": v
        for name, res in results.items()
        for lock, crits in res.per_episode.items()
        for crit, v in crits.items()
    }
    paths["episodes"] = out_dir / "episodes.npz"
    np.savez(paths["episodes"], **arrays)
    by_method = {  # context methods: the z each scored episode acted with, (seeds, episodes, L)
        name: {lock: res.records["z"][i] for i, lock in enumerate(res.locks)}
        for name, res in results.items()
        if "z" in res.records
    }
    if by_method:
        paths["latents"] = out_dir / "latents.npz"
        np.savez(
            paths["latents"],
            **{f"{m}/{lock}": z for m, by_lock in by_method.items() for lock, z in by_lock.items()},
        )
        front = faults.parse_fault_set("train").names
        paths["fig_latents"] = figures.plot_latents(by_method, out_dir / "fig_latents.png", front)
        paths["latents_table"] = out_dir / "latents.md"
        paths["latents_table"].write_text(latent_table(by_method, front), encoding="utf-8")
    trajs = {
        name: {
            lock: res.records["xy"][i].reshape((-1,) + res.records["xy"].shape[-2:])
            for i, lock in enumerate(res.locks)
        }
        for name, res in results.items()
    }
    # Top-view base paths for later merging (experiments/merge_results.py): every
    # TRAJECTORY_STRIDE-th point and the last, float32, keys method/lock, (seeds x episodes, T, 2).
    paths["trajectories"] = out_dir / "trajectories.npz"
    np.savez_compressed(
        paths["trajectories"],
        **{
            f"{name}/{lock}": _subsample_path(xy).astype(np.float32)
            for name, by_lock in trajs.items()
            for lock, xy in by_lock.items()
        },
    )
    paths["fig2"] = figures.plot_trajectories(
        trajs, out_dir / "fig2_trajectories.png", locks=locks, v_d=first.v_d,
        duration=first.duration,
    )  # fmt: skip
    return paths


# Every file evaluate writes into --out (the only ones --overwrite deletes).
OUTPUT_NAMES: tuple[str, ...] = (
    "table.md", "results.csv", "results.json", "episodes.npz", "latents.npz", "fig_latents.png",
    "latents.md", "trajectories.npz", "fig2_trajectories.png", "fig3_rewards.png",
    "fig4_snapshots.png",
)  # fmt: skip


def _check_out_dir(out: Path, overwrite: bool = False) -> None:
    """EvaluationError, before any sweep runs, unless ``out`` is (or can be made) a writable
    directory that is new or empty (or ``overwrite``)."""
    if out.exists() and not out.is_dir():
        raise EvaluationError(f"--out {out}: exists and is not a directory")
    problem = runs.writable_dir_problem(out)
    if problem is not None:
        raise EvaluationError(f"--out {out}: {problem}")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise EvaluationError(
            f"--out {out}: exists and is not empty; give a new directory, or --overwrite to "
            f"replace the files of an earlier sweep there ({', '.join(OUTPUT_NAMES)}; other "
            "files are kept)"
        )


def clear_outputs(out_dir: Path) -> list[Path]:
    """Delete the :data:`OUTPUT_NAMES` files (and fig4's per-method leftovers) in ``out_dir``;
    returns the paths deleted. Nothing else there is touched."""
    names = set(OUTPUT_NAMES)
    gone = []
    for f in sorted(out_dir.iterdir()) if out_dir.is_dir() else []:
        if f.is_file() and (
            f.name in names or re.fullmatch(r"fig4_snapshots_\d+\.png", f.name) is not None
        ):
            f.unlink()
            gone.append(f)
    return gone


def evaluate(
    sources: Sequence[str | PolicySource],
    locks: str = "test",
    seeds: int = 3,
    episodes: int = 64,
    out: str | Path | None = None,
    names: list[str] | None = None,
    protocol: Protocol | None = None,
    episode_length: float | None = None,
    seed: int = 0,
    reward_curves_fig: bool = False,
    snapshots: bool = False,
    snapshot_lock: str | None = None,
    quiet: bool = True,
    num_devices: int = 1,
    mpc: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> dict[str, SweepResult]:
    """Evaluate every source on every lock; write the outputs into ``out`` (if given; on
    process 0 only): a new or empty directory, or with ``overwrite`` one whose earlier
    outputs (:data:`OUTPUT_NAMES`) are deleted first. ``num_devices`` > 1 (0: all) shards
    every sweep over the devices. ``mpc`` (e.g. ``{"num_candidates": 200}``) overrides the
    planner of GrBAL/ReBAL sources."""
    protocol = protocol or Protocol()
    fault_set = faults.parse_fault_set(locks)
    if out is not None:
        _check_out_dir(Path(out), overwrite)
    if snapshot_lock is not None and snapshot_lock not in fault_set.names:
        raise EvaluationError(f"--snapshot-lock {snapshot_lock!r} is not among {fault_set.names}")
    if snapshots:
        from faultquad.eval import figures

        try:
            figures.gl_backend()
        except RuntimeError as e:
            raise EvaluationError(f"--snapshots needs off-screen rendering: {e}") from e
    loaded = [s if isinstance(s, PolicySource) else load_source(s) for s in sources]
    if not loaded:
        raise EvaluationError("no source to evaluate")
    if mpc:
        if not any(s.mb is not None for s in loaded):
            raise EvaluationError("--mpc-* options apply only to GrBAL/ReBAL sources; none given")
        loaded = [with_mpc(s, **mpc) if s.mb is not None else s for s in loaded]
    method_names = _unique_names(loaded, names)
    results: dict[str, SweepResult] = {}
    for name, src in zip(method_names, loaded, strict=True):
        if not quiet and distributed.is_main_process():
            print(f"{name}: compiling and running its sweep ...", flush=True)
        res = evaluate_source(
            src, fault_set, seeds, episodes, protocol, episode_length, seed, snapshots,
            num_devices=num_devices,
        )  # fmt: skip
        results[name] = res
        if not quiet and distributed.is_main_process():
            print(
                f"{name}: {len(res.locks)} locks × {res.num_seeds} seeds × {res.episodes} "
                f"episodes in {res.wall_s:.1f} s (incl. compile)",
                flush=True,
            )
    durations = {round(r.duration, 9) for r in results.values()}
    if len(durations) > 1:
        raise EvaluationError(
            f"sources have different episode lengths {sorted(durations)} s; pass --episode-length"
        )
    if out is None or not distributed.is_main_process():
        return results
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    clear_outputs(out_dir)  # only with --overwrite is there anything to clear
    first = next(iter(results.values()))
    meta = {
        "locks": list(fault_set.names),
        "lock_spec": locks,
        "episode_length_s": first.duration,
        "control_steps": first.n_steps,
        "ctrl_dt": first.duration / first.n_steps,
        "v_d": first.v_d,
        "episodes_per_seed": episodes,
        "eval_seed": seed,
        "protocol": dataclasses.asdict(protocol),
        "aggregation": "episodes averaged per seed; mean and population std over seeds",
        "methods": {
            name: {
                "source": r.source.kind,
                "path": r.source.path,
                "seeds": r.num_seeds,
                "seed_axis": r.seed_axis,
                "adaptation": protocol_meta(protocol, r.source),
                "nan_resets": int(r.records["nan_reset"].sum()),
                "wall_s": round(r.wall_s, 3),
                **r.source.info,
            }
            for name, r in results.items()
        },
    }
    write_outputs(results, out_dir, protocol, meta)
    if reward_curves_fig:
        from faultquad.eval import figures

        curves = {
            name: reward_curves(r.source.path)
            for name, r in results.items()
            if r.source.kind in ("run", "mb")
        }
        if not curves:
            raise EvaluationError("--reward-curves needs at least one run directory source")
        figures.plot_reward_curves(curves, out_dir / "fig3_rewards.png")
    if snapshots:
        render_snapshot_strip(
            results, snapshot_lock or first.locks[0], out_dir / "fig4_snapshots.png"
        )
    return results


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = runs.ArgumentParser(
        prog="python -m faultquad.evaluate",
        description=__doc__.split("\n\n")[0],
        epilog="See the module docstring (python -c 'import faultquad.evaluate as e; "
        "help(e)') for the protocol details.",
        allow_abbrev=False,
    )
    p.add_argument(
        "sources",
        nargs="+",
        metavar="SOURCE",
        help="run directory (PEARL/SAC or GrBAL/ReBAL), export directory or 'reference'",
    )
    p.add_argument("--locks", default="test", help="fault spec list (faults.py syntax)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (see docstring)")
    p.add_argument("--episodes", type=int, default=64, help="episodes per lock and seed")
    p.add_argument("--out", required=True, help="output directory (new or empty)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="reuse a non-empty --out: delete the files an earlier sweep wrote there first",
    )
    p.add_argument("--names", default=None, help="comma-separated method names, one per SOURCE")
    p.add_argument("--protocol", choices=PROTOCOLS, default="explore", help="adaptation protocol")
    p.add_argument("--explore-steps", type=int, default=50, help="exploration control steps")
    p.add_argument("--explore-z", choices=("mean", "sample"), default="mean")
    p.add_argument(
        "--explore-policy", choices=("deterministic", "stochastic"), default="deterministic"
    )
    p.add_argument(
        "--online-context", type=int, default=0, help="online buffer size (0: training's)"
    )
    p.add_argument("--episode-length", type=float, default=None, help="scored episode length (s)")
    p.add_argument("--seed", type=int, default=0, help="evaluation rng seed")
    p.add_argument("--reward-curves", action="store_true", help="write fig3_rewards.png")
    p.add_argument("--snapshots", action="store_true", help="write fig4_snapshots.png")
    p.add_argument("--snapshot-lock", default=None, help="lock of the snapshots (default first)")
    p.add_argument(
        "--devices", type=int, default=1, help="devices to shard each sweep over (0: all)"
    )
    p.add_argument(
        "--mpc-candidates", type=int, default=None, help="GrBAL/ReBAL: MPC candidates override"
    )
    p.add_argument(
        "--mpc-horizon", type=int, default=None, help="GrBAL/ReBAL: MPC horizon override"
    )
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    # multi-host launchers (faultquad.training.distributed)
    distributed.maybe_initialize_distributed()
    try:
        protocol = Protocol(
            kind=args.protocol,
            explore_steps=args.explore_steps,
            explore_z=args.explore_z,
            explore_policy=args.explore_policy,
            online_context=args.online_context,
        )
        names = [n.strip() for n in args.names.split(",")] if args.names else None
        mpc = {
            k: v
            for k, v in (("num_candidates", args.mpc_candidates), ("horizon", args.mpc_horizon))
            if v is not None
        }
        evaluate(
            args.sources,
            locks=args.locks,
            seeds=args.seeds,
            episodes=args.episodes,
            out=args.out,
            names=names,
            protocol=protocol,
            episode_length=args.episode_length,
            seed=args.seed,
            reward_curves_fig=args.reward_curves,
            snapshots=args.snapshots,
            snapshot_lock=args.snapshot_lock,
            quiet=args.quiet,
            num_devices=args.devices,
            mpc=mpc,
            overwrite=args.overwrite,
        )
    except (
        EvaluationError,
        faults.FaultSpecError,
        FileNotFoundError,
        runs.ConfigError,
        runs.CheckpointError,
    ) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # e.g. a full disk while writing --out
        print(f"error: writing the results failed: {e}", file=sys.stderr)
        return 1
    if not args.quiet and distributed.is_main_process():
        print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
