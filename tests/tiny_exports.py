"""Tiny policy exports with random parameters (no training) and a logging controller, shared by
the export, controller and play tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tiny_configs import TINY_AGENT

from faultquad.agents.pearl import networks as pn
from faultquad.agents.pearl import train
from faultquad.envs import env as fq_env
from faultquad.export import export, inference

OBS, ACT = 37, 12


def random_params(module: Any, *example: jax.Array, seed: int = 0, out_scale: float = 1.0) -> Any:
    """Random parameters in the module's own flax tree (structure via ``jax.eval_shape``, no
    compile): kernels N(0, 1/fan_in), biases N(0, 0.1^2), so outputs are O(1) (the real init's
    3e-3 output layer would make any parity check trivially pass); the output layer (``out``)
    is scaled by ``out_scale``."""
    shapes = jax.eval_shape(module.init, jax.random.PRNGKey(seed), *example)
    rng = np.random.default_rng(seed)

    def draw(path: Any, x: jax.ShapeDtypeStruct) -> np.ndarray:
        scale = 1.0 / np.sqrt(x.shape[0]) if len(x.shape) == 2 else 0.1
        if "'out'" in jax.tree_util.keystr(path):
            scale *= out_scale
        return rng.normal(0.0, scale, x.shape).astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def tiny_policy_export(
    out: Path, env: fq_env.EnvConfig | None = None, out_scale: float = 0.5, seed: int = 0
) -> tuple[Path, pn.PearlNetworks, Any, Any]:
    """A ref_metarl export of 16-unit random networks with the manifest a training run writes
    (``train.manifest_for``); the actor's output layer is scaled by ``out_scale`` (0.5: residual
    actions of O(0.3), the robot still walks). Returns (export dir, networks, actor, encoder)."""
    cfg = train.TrainConfig(env=env or fq_env.EnvConfig(), agent=TINY_AGENT)
    nets = pn.make_networks(
        OBS,
        ACT,
        latent_size=cfg.agent.latent_size,
        encoder_hidden=TINY_AGENT.encoder_hidden,
        actor_hidden=TINY_AGENT.actor_hidden,
    )
    z = jnp.zeros((1, nets.latent_size))
    actor = random_params(nets.actor, jnp.zeros((1, OBS)), z, seed=seed, out_scale=out_scale)
    encoder = random_params(nets.encoder, jnp.zeros((1, nets.context_dim)), seed=seed + 1)
    manifest = train.manifest_for(cfg)
    manifest["networks"] = {"encoder": {"context_size": TINY_AGENT.context_size}}
    return export.export_policy(out, actor, encoder, manifest), nets, actor, encoder


def tiny_sac_export(out: Path, seed: int = 2) -> tuple[Path, pn.PearlNetworks, Any]:
    """A latent-0 (ref_sac) export of a 16-unit random actor with the manifest a training run
    writes (observation normalisation included). Returns (export dir, networks, actor)."""
    nets = pn.make_networks(OBS, ACT, latent_size=0, actor_hidden=TINY_AGENT.actor_hidden)
    actor = random_params(nets.actor, jnp.zeros((1, OBS)), seed=seed)
    manifest = {**train.manifest_for(train.TrainConfig(agent=TINY_AGENT)), "method": "ref_sac"}
    return export.export_policy(out, actor, None, manifest), nets, actor


class RecordingController(inference.Controller):
    """A controller that logs every step: its inputs (obs, force, reward), the locks it assumed,
    and what it computed (q, q_ref, z, action)."""

    def reset(self, lock_hint: Any = None, keep_latent: bool = False) -> None:
        super().reset(lock_hint, keep_latent)
        self.log: list[dict[str, Any]] = []

    def step(self, obs: Any, foot_force: Any, reward: float | None = None) -> np.ndarray:
        q = super().step(obs, foot_force, reward)
        self.log.append(
            dict(obs=np.array(obs), force=np.array(foot_force), reward=reward, lock=self.locks,
                 q=q, q_ref=np.array(self.q_ref), a=self.action.copy(),
                 z=None if self.z is None else self.z.copy())
        )  # fmt: skip
        return q
