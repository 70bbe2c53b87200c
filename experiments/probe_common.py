"""What the probes of one exported context policy share (``z_substitution.py``,
``yaw_torque_probe.py``, ``locked_obs_masking.py``, ``residual_by_lock.py``;
``lock_angle_sweep.py`` uses the output helpers): the command line, the actor with its
observation normalisation and a sweep's mean posterior z per lock, the batch of episodes every
probe runs, one row's criteria and the markdown file."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.agents.pearl import networks as nets
from faultquad.envs import env as fq_env
from faultquad.eval import metrics
from faultquad.eval.agents import run_episode
from faultquad.eval.sources import PolicySource, load_export_source

#: The seed of the episode keys every probe runs: rows of different probes and of one probe
#: are the same episodes (same reset poses, same noise) wherever their inputs agree.
PROBE_KEY_SEED = 7


def probe_parser(doc: str | None, default_locks: str) -> argparse.ArgumentParser:
    """The probes' shared arguments: EXPORT LATENTS --seed-index --method --locks --episodes
    --out."""
    p = argparse.ArgumentParser(description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("export", help="a policy export (faultquad.export) of a context method")
    p.add_argument("latents", type=Path, help="latents.npz of a sweep that evaluated this seed")
    p.add_argument(
        "--seed-index", type=int, default=0,
        help="the trained seed's slot in LATENTS (the seed EXPORT was exported from)",
    )  # fmt: skip
    p.add_argument(
        "--method", default=None,
        help="the method whose z to read from LATENTS (default: the first it holds)",
    )  # fmt: skip
    p.add_argument("--locks", default=default_locks, help="single locks to run, comma-separated")
    p.add_argument("--episodes", type=int, default=16, help="episodes per row")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    return p


@dataclass(frozen=True)
class ContextPolicy:
    """One exported seed's deterministic actor and the mean posterior z of every lock a sweep
    evaluated it on (``mean_z[lock]``, from ``latents.npz``, whose method is ``method``), with
    the spread of that lock's episodes around it (``z_spread[lock]``: RMS distance, z's units)."""

    source: PolicySource
    env: fq_env.FaultQuadEnv
    actor: Any
    obs_offset: jax.Array
    obs_scale: jax.Array
    mean_z: Mapping[str, np.ndarray]
    z_spread: Mapping[str, float]
    method: str

    def act(self, obs: jax.Array, z: jax.Array) -> jax.Array:
        """The deterministic action for a raw observation and a given z."""
        normalised = (obs - self.obs_offset) * self.obs_scale
        return nets.policy_deterministic(self.source.agent.networks, self.actor, normalised, z)

    def z(self, name: str, lock: str) -> jax.Array:
        """z for a row: ``zero`` (the prior mean), ``own`` (``lock``'s mean z) or another
        lock's mean z."""
        if name == "zero":
            return jnp.zeros(self.source.latent_size)
        return jnp.asarray(self.mean_z[lock if name == "own" else name])


def load_context_policy(parser: argparse.ArgumentParser, args: argparse.Namespace) -> ContextPolicy:
    """The export and latents named by ``args``; a clear parser error when the export has no
    encoder, the seed slot is not in the latents, or a lock was not in their sweep."""
    src = load_export_source(args.export)
    if src.latent_size == 0:
        parser.error(f"export {args.export}: no encoder (latent size 0); a context method's "
                     "export is needed")  # fmt: skip
    with np.load(args.latents) as lat:
        methods = list(dict.fromkeys(k.split("/", 1)[0] for k in lat.files))
        if not methods:
            parser.error(f"latents {args.latents}: empty")
        method = args.method or methods[0]
        if method not in methods:
            parser.error(f"--method {method}: not in {args.latents} (it has {methods})")
        keys = [k for k in lat.files if k.startswith(f"{method}/")]
        seeds = lat[keys[0]].shape[0]
        if not 0 <= args.seed_index < seeds:
            parser.error(
                f"--seed-index {args.seed_index}: {method} in {args.latents} holds seeds "
                f"0..{seeds - 1}"
            )
        episodes_z = {k.split("/", 1)[1]: lat[k][args.seed_index] for k in keys}  # (E, latent)
    mean_z = {lock: z.mean(0) for lock, z in episodes_z.items()}
    z_spread = {
        lock: float(np.sqrt(np.mean(np.sum((z - mean_z[lock]) ** 2, axis=-1))))
        for lock, z in episodes_z.items()
    }
    missing = [lock for lock in args.locks.split(",") if lock not in mean_z]
    if missing:
        parser.error(f"--locks {args.locks}: {missing} not in {args.latents} "
                     f"(it has {sorted(mean_z)})")  # fmt: skip
    return ContextPolicy(
        source=src,
        env=fq_env.FaultQuadEnv(src.env_config),
        actor=jax.tree.map(lambda x: x[0], src.params.actor),
        obs_offset=jnp.asarray(src.params.obs_offset),
        obs_scale=jnp.asarray(src.params.obs_scale),
        mean_z=mean_z,
        z_spread=z_spread,
        method=method,
    )


def episode_batch(
    episode: Callable[..., dict[str, Any]], episodes: int
) -> Callable[..., dict[str, Any]]:
    """``run(*args)``: ``episode(*args, key)`` over the probes' ``episodes`` shared keys, vmapped
    and jitted; returns the records stacked over episodes."""
    keys = jax.random.split(jax.random.PRNGKey(PROBE_KEY_SEED), episodes)

    @jax.jit
    def run(*args: Any) -> dict[str, Any]:
        return jax.vmap(lambda key: episode(*args, key))(keys)

    return run


def policy_episode(
    env: fq_env.FaultQuadEnv,
    state0: fq_env.State,
    act: Callable[[fq_env.State], jax.Array],
    key: jax.Array,
) -> dict[str, Any]:
    """One episode from ``state0`` acting ``act(state) -> action``, nothing observed along the
    way: ``run_episode``'s record."""

    def no_observe(carry, state, action, stepped, valid):
        return carry, None

    rec, _ = run_episode(
        env, state0, env.episode_steps, lambda c, state, k: act(state), no_observe, None, key
    )
    return rec


def criteria(per_episode: Mapping[str, np.ndarray], sep: str = " | ") -> str:
    """Mean fall rate, x-distance (m), cos θ of the path and mean |yaw| (rad) over episodes (the
    bar's four criteria), joined by ``sep``."""
    return sep.join((
        f"{np.mean(per_episode['fall_rate']):.2f}",
        f"{np.mean(per_episode['x_distance']):.2f}",
        f"{np.mean(per_episode['cos_theta']):.4f}",
        f"{np.mean(per_episode['yaw']):.3f}",
    ))  # fmt: skip


def record_criteria(rec: Mapping[str, np.ndarray]) -> str:
    """:func:`criteria` of a batch of ``run_episode`` records (``xy``, ``yaw``, ``fallen``)."""
    return criteria(metrics.episode_metrics(rec["xy"], rec["yaw"], rec["fallen"]))


def write_markdown(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
