"""Is a lock hard for the actor because the locked joint's *observation* is new to it? Run an
exported context policy on a lock with the locked joint's observed angle and velocity replaced
by the reference generator's (what a joint that follows the reference would show), with z =
the lock's own mean posterior, another lock's, or zero (from a sweep's ``latents.npz``).

    python experiments/locked_obs_masking.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks HL_hip,HR_hip,FL_hip --episodes 16 --out OUT.md

If the falls vanish with the reference's angles, the observation is what the actor cannot
handle; if not, the physical lock is.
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
    p.add_argument("--locks", default="HL_hip,HR_hip,FL_hip", help="single locks to run")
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
        means = {k.split("/", 1)[1]: lat[k][args.seed_index].mean(0) for k in lat.files}
    pos, vel = fq_env.OBS_SLICES["joint_pos"], fq_env.OBS_SLICES["joint_vel"]
    dt = src.env_config.ctrl_dt

    def episode(fault, z, mask_on, key):
        masked = fault.lock_mask & mask_on

        def act(prev_ref, state, k):  # info["q_ref"]: the reference of the step just taken
            ref = state.info["q_ref"]
            obs = state.obs.at[pos].set(jnp.where(masked, ref, state.obs[pos]))
            obs = obs.at[vel].set(jnp.where(masked, (ref - prev_ref) / dt, obs[vel]))
            return nets.policy_deterministic(networks, actor, (obs - offset) * scale, z)

        def observe(prev_ref, state, action, stepped, valid):
            return state.info["q_ref"], None

        state0 = env.reset(key, fault)
        rec, _ = run_episode(
            env, state0, env.episode_steps, act, observe, state0.info["q_ref"], key
        )
        return rec

    run = jax.jit(jax.vmap(episode, in_axes=(None, None, None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(7), args.episodes)
    lines = [
        f"# Locked-joint observation replaced by the reference's: {args.export} (seed slot "
        f"{args.seed_index}), z from {args.latents}",
        "",
        f"{args.episodes} episodes of 5 s per row, deterministic policy, z given (no "
        "exploration). `measured`: the env's observation; `reference`: the locked joint's "
        "angle and velocity replaced by the generator's.",
        "",
        "| lock | locked joint's obs | z of | falls | x (m) | yaw (rad) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        twin = ("FL_" if lock[1] == "L" else "FR_") + lock.split("_", 1)[1]  # same side, front
        for mask_on in (False, True):
            for name in ["own", *([twin] if twin != lock else []), "zero"]:
                z = jnp.zeros(src.latent_size) if name == "zero" else jnp.asarray(
                    means[lock if name == "own" else name])  # fmt: skip
                rec = jax.device_get(run(fault, z, jnp.bool_(mask_on), keys))
                m = metrics.episode_metrics(rec["xy"], rec["yaw"], rec["fallen"])
                lines.append(
                    f"| {lock} | {'reference' if mask_on else 'measured'} | {name} | "
                    f"{np.mean(m['fall_rate']):.2f} | {np.mean(m['x_distance']):.2f} | "
                    f"{np.mean(m['yaw']):.3f} |"
                )
                print(lines[-1], flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
