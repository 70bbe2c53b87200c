"""How large is the residual under each lock? Run one exported seed's actor on each lock with
that lock's own mean posterior z (from a sweep's ``latents.npz``; deterministic policy, the
episodes of ``z_substitution.py``'s "own" rows) and report the mean |action| over the steps
before each episode ended, in units of the action bound (the trained ``policy/action_abs``
without the exploration noise): over all 12 joints, per leg and per joint kind.

    python experiments/residual_by_lock.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks none,FL_hip,HL_hip,HR_hip --episodes 16 --out OUT.md

A residual that stays as small under an unseen lock as on the healthy robot, where the walk
falls short, is a policy that does not correct for that lock; one that grows shows the
correction and which leg carries it. A second table gives the signed mean action per joint
(where the policy holds each joint's target off the generator's, as a fraction of the bound;
abduction turns about +x, so +1 moves a foot to the left).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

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

LEGS = ("FL", "FR", "HL", "HR")
KINDS = ("abd", "hip", "knee")


def mean_over_valid(out: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(A,) mean per action dimension over the valid steps of a batch of episodes (``out`` (E,
    T, A) is 0 at the steps that are not valid)."""
    return np.asarray(out, np.float64).sum((0, 1)) / max(np.asarray(valid, np.float64).sum(), 1.0)


def main(argv: list[str] | None = None) -> int:
    parser = probe_parser(__doc__, default_locks="none,HL_hip,HR_hip")
    args = parser.parse_args(argv)
    policy = load_context_policy(parser, args)
    env = policy.env
    names = [env.mj_model.actuator(i).name for i in range(env.mj_model.nu)]
    if sorted(names) != sorted(f"{leg}_{kind}" for leg in LEGS for kind in KINDS):
        parser.error(f"export {args.export}: actuators {names}, expected {LEGS} × {KINDS}")
    column = {name: i for i, name in enumerate(names)}

    def episode(fault, z, key):
        def act(carry, state, k):
            return policy.act(state.obs, z)

        def observe(carry, state, action, stepped, valid):
            return carry, (jnp.abs(action) * valid, action * valid)

        rec, _ = run_episode(env, env.reset(key, fault), env.episode_steps, act, observe, None,
                             key)  # fmt: skip
        return rec

    run = episode_batch(episode, args.episodes)
    lines = [
        f"# Residual size per lock: {args.export} (seed slot {args.seed_index}), z from "
        f"{args.latents} ({policy.method})",
        "",
        f"{args.episodes} episodes of {env.episode_steps * env.config.ctrl_dt:g} s per lock, each "
        "with the lock's own mean posterior z, deterministic policy. Mean |action| over the steps "
        "before the episode ended, in units of the action bound: all 12 joints, per leg (its 3 "
        "joints), per joint kind (its 4 joints).",
        "",
        "| lock | falls | x (m) | cos θ | yaw (rad) | all | " + " | ".join(LEGS) + " | "
        + " | ".join(KINDS) + " |",
        "| --- |" + " --- |" * (5 + len(LEGS) + len(KINDS)),
    ]  # fmt: skip
    signed_rows = []
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        rec = jax.device_get(run(fault, policy.z("own", lock)))
        abs_out, signed_out = rec["out"]
        per_dim = mean_over_valid(abs_out, rec["valid"])
        legs = [per_dim[[column[f"{leg}_{k}"] for k in KINDS]].mean() for leg in LEGS]
        kinds = [per_dim[[column[f"{leg}_{k}"] for leg in LEGS]].mean() for k in KINDS]
        cells = [f"{v:.3f}" for v in (per_dim.mean(), *legs, *kinds)]
        lines.append(f"| {lock} | {record_criteria(rec)} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
        signed = mean_over_valid(signed_out, rec["valid"])
        signed_rows.append(f"| {lock} | " + " | ".join(f"{v:+.2f}" for v in signed) + " |")
    lines += ["", "Signed mean action per joint (fraction of the bound; the steps as above):", "",
              "| lock | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names),
              *signed_rows]  # fmt: skip
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
