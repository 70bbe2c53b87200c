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

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.eval.agents import run_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import (  # noqa: E402
    episode_batch,
    load_context_policy,
    probe_parser,
    record_criteria,
    write_markdown,
)


def main(argv: list[str] | None = None) -> int:
    parser = probe_parser(__doc__, default_locks="HL_hip,HR_hip,FL_hip")
    args = parser.parse_args(argv)
    policy = load_context_policy(parser, args)
    env = policy.env
    pos, vel = fq_env.OBS_SLICES["joint_pos"], fq_env.OBS_SLICES["joint_vel"]
    dt = env.config.ctrl_dt

    def episode(fault, z, mask_on, key):
        masked = fault.lock_mask & mask_on

        def act(prev_ref, state, k):  # info["q_ref"]: the reference of the step just taken
            ref = state.info["q_ref"]
            obs = state.obs.at[pos].set(jnp.where(masked, ref, state.obs[pos]))
            obs = obs.at[vel].set(jnp.where(masked, (ref - prev_ref) / dt, obs[vel]))
            return policy.act(obs, z)

        def observe(prev_ref, state, action, stepped, valid):
            return state.info["q_ref"], None

        state0 = env.reset(key, fault)
        rec, _ = run_episode(
            env, state0, env.episode_steps, act, observe, state0.info["q_ref"], key
        )
        return rec

    run = episode_batch(episode, args.episodes)
    lines = [
        f"# Locked-joint observation replaced by the reference's: {args.export} (seed slot "
        f"{args.seed_index}), z from {args.latents}",
        "",
        f"{args.episodes} episodes of {env.episode_steps * dt:g} s per row, deterministic "
        "policy, z given (no exploration). `measured`: the env's observation; `reference`: the "
        "locked joint's angle and velocity replaced by the generator's.",
        "",
        "| lock | locked joint's obs | z of | falls | x (m) | cos θ | yaw (rad) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        twin = ("FL_" if lock[1] == "L" else "FR_") + lock.split("_", 1)[1]  # same side, front
        twins = [twin] if twin != lock and twin in policy.mean_z else []
        for mask_on in (False, True):
            for name in ["own", *twins, "zero"]:
                rec = jax.device_get(run(fault, policy.z(name, lock), jnp.bool_(mask_on)))
                shown = "reference" if mask_on else "measured"
                lines.append(f"| {lock} | {shown} | {name} | {record_criteria(rec)} |")
                print(lines[-1], flush=True)
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
