"""Does a trained actor hold its heading against a steady yaw moment? Run one exported seed with
a constant torque about the world z axis on the torso (N·m, positive turns the nose left), the
lock's own mean posterior z from a sweep's ``latents.npz``; deterministic policy. A hind-hip
lock acts on the body much like such a moment: an actor that holds its heading here has the
reflex the hind-hip locks need; one that turns with the torque lacks it.

    python experiments/yaw_torque_probe.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks none --torques=-4,-2,0,2,4 --episodes 16 --out OUT.md

Per lock and torque: falls, x-distance (m), mean |yaw| (rad) and the mean signed yaw (rad) over
all control steps of all episodes. Torque 0 runs the episodes of ``z_substitution.py``'s
"own" row (same keys).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.common.cli import comma_floats
from faultquad.envs import faults

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import (  # noqa: E402
    episode_batch,
    load_context_policy,
    policy_episode,
    probe_parser,
    record_criteria,
    write_markdown,
)


def main(argv: list[str] | None = None) -> int:
    parser = probe_parser(__doc__, default_locks="none")
    parser.add_argument(
        "--torques", type=comma_floats, default="-4,-2,0,2,4",
        help="torques about the world z axis on the torso, N·m, comma-separated",
    )  # fmt: skip
    args = parser.parse_args(argv)
    torques = args.torques
    policy = load_context_policy(parser, args)
    env = policy.env

    def episode(fault, z, torque, key):
        state0 = env.reset(key, fault)
        state0 = state0.replace(data=env.with_yaw_torque(state0.data, torque))
        return policy_episode(env, state0, lambda state: policy.act(state.obs, z), key)

    run = episode_batch(episode, args.episodes)
    lines = [
        f"# Yaw torque probe: {args.export} (seed slot {args.seed_index}), z from "
        f"{args.latents} ({policy.method})",
        "",
        f"{args.episodes} episodes of {env.episode_steps * env.config.ctrl_dt:g} s per row; a "
        "constant torque about the world z axis on the torso (positive turns the nose left); "
        "z = the lock's mean posterior z; signed yaw averaged over every control step.",
        "",
        "| lock | torque (N·m) | falls | x (m) | yaw (rad) | signed yaw (rad) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        for torque in torques:
            rec = jax.device_get(run(fault, policy.z("own", lock), jnp.float32(torque)))
            signed = float(np.mean(rec["yaw"]))
            lines.append(f"| {lock} | {torque:g} | {record_criteria(rec)} | {signed:+.3f} |")
            print(lines[-1], flush=True)
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
