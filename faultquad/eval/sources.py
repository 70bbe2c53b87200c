"""What an evaluation sweep evaluates: :class:`PolicySource` (env settings, agent spec, params)
and its loaders for ``reference``, PEARL/SAC run directories and policy exports, and GrBAL/ReBAL
run directories and dynamics-model exports.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.agents.pearl import networks as nets
from faultquad.envs import env as fq_env
from faultquad.eval.agents import (
    AgentSpec,
    EvaluationError,
    MBSpec,
    PearlParams,
    PearlSpec,
    ReferenceSpec,
)
from faultquad.training.config import config_from_dict

REFERENCE = "reference"


@dataclass
class PolicySource:
    """One method to evaluate: its env settings (those it trained with, without the training-only
    perturbations), its agent spec and the agent's params.

    ``params`` is a pytree whose leaves on ``agent.seed_axes`` carry a leading axis of
    ``num_trained_seeds`` (the others, e.g. the observation normalisation, are shared)."""

    name: str
    kind: str  # "run", "export", "mb", "mb_export" or "reference"
    path: str | None
    env_config: fq_env.EnvConfig
    agent: AgentSpec
    params: Any = None
    num_trained_seeds: int = 1
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Every evaluator (sweeps, play, the probes) runs Table III's episodes: the training-only
        # perturbations a policy trained with (initial heading noise, yaw torque) are not
        # evaluated.
        self.env_config = self.env_config.for_evaluation()

    @property
    def latent_size(self) -> int:
        return self.agent.latent_size


def reference_source(env_config: fq_env.EnvConfig | None = None) -> PolicySource:
    """The zero-residual generator policy pi_G (residual action mode)."""
    cfg = env_config or fq_env.EnvConfig()
    cfg = dataclasses.replace(cfg, action=dataclasses.replace(cfg.action, mode="residual"))
    return PolicySource(
        name=REFERENCE, kind="reference", path=None, env_config=cfg, agent=ReferenceSpec()
    )


def load_run_source(run_dir: str | Path, step: int | None = None) -> PolicySource:
    """A training run directory at checkpoint ``step`` (default: the newest), all trained
    seeds."""
    from faultquad.agents.pearl import train

    config, trainer, state, step = train.load_run(run_dir, step)
    params = state.agent.params
    latent = trainer.networks.latent_size
    return PolicySource(
        name=config.method,
        kind="run",
        path=str(run_dir),
        env_config=config.env,
        agent=PearlSpec(trainer.networks, context_size=config.agent.context_size),
        params=PearlParams(
            actor=params.actor,
            encoder=params.encoder if latent > 0 else None,
            obs_offset=np.asarray(train.OBS_OFFSET, np.float32),
            obs_scale=np.asarray(train.OBS_SCALE, np.float32),
        ),
        num_trained_seeds=config.num_seeds,
        info={"checkpoint_iteration": int(step), "num_seeds_trained": config.num_seeds},
    )


def _unflatten(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, Any]:
    from faultquad.export.export import unflatten_params

    return jax.tree.map(jnp.asarray, unflatten_params(arrays, prefix))


def load_export_source(export_dir: str | Path) -> PolicySource:
    """A policy export: the exported arrays run through the same JAX networks as a run (a
    dynamics-model export is handed to :func:`load_mb_export_source`)."""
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
    env_config = config_from_dict(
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
        agent=PearlSpec(networks, context_size=int(enc_spec.get("context_size", 100))),
        params=PearlParams(
            actor=add_seed(_unflatten(arrays, "actor")),
            encoder=add_seed(_unflatten(arrays, "encoder")) if latent > 0 else None,
            obs_offset=offset,
            obs_scale=scale,
        ),
        num_trained_seeds=1,
        info={
            k: manifest[k]
            for k in ("checkpoint_iteration", "seed_index", "run_dir")
            if k in manifest
        },
    )


def _mb_source(
    name: str, kind: str, path: str, manifest: dict[str, Any], params: Any, controller: Any = None
) -> PolicySource:
    """``params``: every leaf with a leading axis of trained seeds."""
    spec = MBSpec.from_manifest(manifest, source=path, controller=controller)
    num_seeds = int(jax.tree.leaves(params)[0].shape[0])
    keys = ("checkpoint_iteration", "seed_index", "run_dir")
    return PolicySource(
        name=name,
        kind=kind,
        path=path,
        env_config=spec.env,
        agent=spec,
        params=jax.tree.map(jnp.asarray, params),
        num_trained_seeds=num_seeds,
        info={
            **{k: manifest[k] for k in keys if k in manifest},
            **({"num_seeds_trained": num_seeds} if kind == "mb" else {}),
            **spec.info(),
        },
    )


def load_mb_source(run_dir: str | Path, step: int | None = None) -> PolicySource:
    """A GrBAL / ReBAL run directory: the models of every trained seed at its checkpoint
    ``step`` (default: the newest), each under its MPC controller."""
    from faultquad.agents.mb import train as train_mb

    controller, params, manifest = train_mb.load_mb_models(run_dir, step)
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
    one = jax.tree.map(lambda x: jnp.asarray(x)[None], params)  # the one model: 1 seed
    return _mb_source(str(manifest.get("method") or d.name), "mb_export", str(d), manifest, one)


def with_mpc(source: PolicySource, **overrides: Any) -> PolicySource:
    """A GrBAL/ReBAL source with planner settings replaced (e.g. ``num_candidates=200``)."""
    spec = source.agent
    if not isinstance(spec, MBSpec):
        raise EvaluationError(f"{source.name}: MPC settings apply only to GrBAL/ReBAL sources")
    try:
        mpc = dataclasses.replace(spec.mpc, **overrides)
    except (TypeError, ValueError) as e:
        raise EvaluationError(f"{source.name}: bad MPC override {overrides}: {e}") from None
    spec = dataclasses.replace(spec, mpc=mpc, controller=None)
    info = {**source.info, **spec.info()}
    return dataclasses.replace(source, agent=spec, info=info)


def is_run_dir(spec: str) -> bool:
    """Whether a SOURCE names a training run directory (PEARL/SAC or GrBAL/ReBAL)."""
    return spec != REFERENCE and (Path(spec) / "config.json").is_file()


def load_source(spec: str, step: int | None = None) -> PolicySource:
    """``reference``, a run directory (PEARL/SAC or GrBAL/ReBAL; its checkpoint ``step``,
    default the newest) or an export directory (policy or dynamics model); EvaluationError
    otherwise."""
    if step is not None and not is_run_dir(spec):
        raise EvaluationError(f"source {spec!r}: a checkpoint step applies only to run directories")
    if spec == REFERENCE:
        return reference_source()
    path = Path(spec)
    if not path.exists():
        raise EvaluationError(f"source {spec!r} is neither 'reference' nor an existing directory")
    if is_run_dir(spec):
        from faultquad.agents.mb import train as train_mb

        try:
            if train_mb.is_mb_run(path):
                return load_mb_source(path, step)
            return load_run_source(path, step)
        except FileNotFoundError as e:
            if step is not None:
                raise EvaluationError(f"run directory {path}: {e}") from e
            raise EvaluationError(
                f"run directory {path} has no checkpoint to evaluate ({e})"
            ) from e
    if (path / "manifest.json").is_file() and (path / "params.npz").is_file():
        return load_export_source(path)
    raise EvaluationError(
        f"source {spec!r} is neither a run directory (config.json) nor an export "
        "(manifest.json + params.npz)"
    )
