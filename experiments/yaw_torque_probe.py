"""Does a trained actor hold its heading against a steady yaw moment, and its path against a
steady sideways push? Run one exported seed with a constant torque about the world z axis on
the torso (N·m, positive turns the nose left) and a constant force along the world y axis at
its CoM (N, positive pushes it to the left), the lock's own mean posterior z from a sweep's
``latents.npz``; deterministic policy. A hind-hip lock acts on the body much like such a
moment: an actor that holds its heading here has the reflex the hind-hip locks need; one that
turns with the torque lacks it. A lock that makes the robot walk sideways is read the same way
against the force.

    python experiments/yaw_torque_probe.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks none --torques=-4,-2,0,2,4 --episodes 16 --out OUT.md
    python experiments/yaw_torque_probe.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks HR_knee --torques 0 --lateral-forces=-20,0,20 --episodes 16 --out OUT.md

Per lock, torque and force: falls, x-distance (m), cos θ of the start-to-end path, mean |yaw|
(rad), the mean signed yaw (rad) over all control steps of all episodes and the path's mean
signed angle (deg, positive: to the left). Torque and force 0 run the episodes of
``z_substitution.py``'s "own" row (same keys).
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.common.cli import comma_floats
from faultquad.envs import faults
from faultquad.eval import metrics

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import (  # noqa: E402
    criteria,
    episode_batch,
    load_context_policy,
    policy_episode,
    probe_parser,
    write_markdown,
)


def main(argv: list[str] | None = None) -> int:
    parser = probe_parser(__doc__, default_locks="none")
    parser.add_argument(
        "--torques", type=comma_floats, default="-4,-2,0,2,4",
        help="torques about the world z axis on the torso, N·m, comma-separated",
    )  # fmt: skip
    parser.add_argument(
        "--lateral-forces", type=comma_floats, default="0",
        help="forces along the world y axis at the torso's CoM, N (positive: to the left), "
        "comma-separated; each runs with every torque",
    )  # fmt: skip
    args = parser.parse_args(argv)
    policy = load_context_policy(parser, args)
    env = policy.env

    def episode(fault, z, torque, force, key):
        state0 = env.reset(key, fault)
        state0 = state0.replace(data=env.with_torso_push(state0.data, torque, force))
        return policy_episode(env, state0, lambda state: policy.act(state.obs, z), key)

    run = episode_batch(episode, args.episodes)
    lines = [
        f"# Yaw torque and lateral force probe: {args.export} (seed slot {args.seed_index}), "
        f"z from {args.latents} ({policy.method})",
        "",
        f"{args.episodes} episodes of {env.episode_steps * env.config.ctrl_dt:g} s per row; a "
        "constant torque about the world z axis on the torso (positive turns the nose left) "
        "and a constant force along the world y axis at its CoM (positive pushes it left); "
        "z = the lock's mean posterior z; signed yaw averaged over every control step; path "
        "angle: the signed angle of the start-to-end vector, mean over episodes.",
        "",
        "| lock | torque (N·m) | lateral force (N) | falls | x (m) | cos θ | yaw (rad) | signed "
        "yaw (rad) | path angle (deg) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        for torque, force in itertools.product(args.torques, args.lateral_forces):
            rec = jax.device_get(
                run(fault, policy.z("own", lock), jnp.float32(torque), jnp.float32(force))
            )
            per_episode = metrics.episode_metrics(rec["xy"], rec["yaw"], rec["fallen"])
            signed = float(np.mean(rec["yaw"]))
            path = rec["xy"][:, -1] - rec["xy"][:, 0]
            angle = float(np.mean(np.degrees(np.arctan2(path[:, 1], path[:, 0]))))
            lines.append(f"| {lock} | {torque:g} | {force:g} | {criteria(per_episode)} | "
                         f"{signed:+.3f} | {angle:+.1f} |")  # fmt: skip
            print(lines[-1], flush=True)
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
