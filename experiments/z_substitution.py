"""Is it the inference of z or the actor? Run one exported seed's actor on a lock with its z
replaced by other locks' mean posterior z (from a sweep's ``latents.npz``), the zero z and its
own; deterministic policy, no exploration (z is given).

    python experiments/z_substitution.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks HL_hip,HR_hip --episodes 16 --out OUT.md

If some substituted z walks the lock while its own does not, the encoder's inference is what
fails; if none does, the actor has no behaviour for that lock.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.agents.pearl import networks as nets
from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.eval import metrics
from faultquad.eval.agents import run_episode
from faultquad.eval.sources import load_export_source


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("export", help="a policy export (faultquad.export) of a context method")
    p.add_argument("latents", type=Path, help="latents.npz of a sweep that evaluated this seed")
    p.add_argument("--seed-index", type=int, default=0, help="the export's trained seed slot")
    p.add_argument("--locks", default="HL_hip,HR_hip", help="locks to run")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    src = load_export_source(args.export)
    if src.latent_size == 0:
        p.error(f"{args.export}: no encoder (latent size 0)")
    env = fq_env.FaultQuadEnv(src.env_config)
    networks = src.agent.networks
    actor = jax.tree.map(lambda x: x[0], src.params.actor)
    offset, scale = jnp.asarray(src.params.obs_offset), jnp.asarray(src.params.obs_scale)
    with np.load(args.latents) as lat:
        method = lat.files[0].split("/")[0]
        means = {k.split("/", 1)[1]: lat[k][args.seed_index].mean(0) for k in lat.files}

    def no_observe(carry, state, action, stepped, valid):
        return carry, None

    def episode(fault, z, key):
        def act(carry, state, k):
            return nets.policy_deterministic(networks, actor, (state.obs - offset) * scale, z)

        state0 = env.reset(key, fault)
        rec, _ = run_episode(env, state0, env.episode_steps, act, no_observe, None, key)
        return rec

    run = jax.jit(jax.vmap(episode, in_axes=(None, None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(7), args.episodes)
    lines = [
        f"# z substitution: {args.export} (seed slot {args.seed_index}), z from "
        f"{args.latents} ({method})",
        "",
        f"{args.episodes} episodes of 5 s per row; z = the named lock's mean posterior z "
        "(own: this lock's), or zero (the prior mean).",
        "",
        "| lock | z of | falls | x (m) | yaw (rad) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        for name in ["own", *[k for k in means if k != lock], "zero"]:
            z = jnp.zeros(src.latent_size) if name == "zero" else jnp.asarray(
                means[lock if name == "own" else name])  # fmt: skip
            rec = jax.device_get(run(fault, z, keys))
            m = metrics.episode_metrics(rec["xy"], rec["yaw"], rec["fallen"])
            lines.append(
                f"| {lock} | {name} | {np.mean(m['fall_rate']):.2f} | "
                f"{np.mean(m['x_distance']):.2f} | {np.mean(m['yaw']):.3f} |"
            )
            print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
