"""Is it the inference of z or the actor? Run one exported seed's actor on a lock with its z
replaced by other locks' mean posterior z (from a sweep's ``latents.npz``), the zero z and its
own; deterministic policy, no exploration (z is given). ``--prior-steps K`` acts with the
prior mean (zero z) for the first K control steps and with the row's z after them: the shape of
the `explore` collection in training, where an episode's first second runs on a prior z.

    python experiments/z_substitution.py EXPORT EVAL_DIR/latents.npz --seed-index 0 \
        --locks HL_hip,HR_hip --episodes 16 [--prior-steps 50] --out OUT.md

If some substituted z walks the lock while its own does not, the encoder's inference is what
fails; if none does, the actor has no behaviour for that lock. ``|z - own|`` is the row's z's
distance from the lock's own mean z (z's units), beside the spread of the lock's own episodes'
z around that mean (RMS distance) under each lock's rows; the last column gives the control
steps at which the falling episodes fell (median [min, max]).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from faultquad.envs import faults
from faultquad.eval import metrics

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
    parser = probe_parser(__doc__, default_locks="HL_hip,HR_hip")
    parser.add_argument(
        "--prior-steps", type=int, default=0,
        help="control steps acted with the prior mean (zero z) before the row's z (default 0)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    policy = load_context_policy(parser, args)
    env = policy.env
    if not 0 <= args.prior_steps <= env.episode_steps:
        parser.error(f"--prior-steps {args.prior_steps}: must be in 0..{env.episode_steps} "
                     "(the episode's control steps)")  # fmt: skip

    def episode(fault, z, key):
        def act(state):
            prior = state.info["step"] < args.prior_steps
            return policy.act(state.obs, jnp.where(prior, jnp.zeros_like(z), z))

        return policy_episode(env, env.reset(key, fault), act, key)

    run = episode_batch(episode, args.episodes)
    lines = [
        f"# z substitution: {args.export} (seed slot {args.seed_index}), z from "
        f"{args.latents} ({policy.method})",
        "",
        f"{args.episodes} episodes of {env.episode_steps * env.config.ctrl_dt:g} s per row; "
        "z = the named lock's mean posterior z (own: this lock's), or zero (the prior mean)"
        + (
            f", after {args.prior_steps} control steps with the zero z."
            if args.prior_steps
            else "."
        ),
        "",
    ]
    header = [
        "| lock | z of | \\|z − own\\| | falls | x (m) | cos θ | yaw (rad) "
        "| fall step: median [min, max] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for lock in args.locks.split(","):
        _, fault = faults.parse_fault(lock)
        own = policy.z("own", lock)
        lines += header
        for name in ["own", *[k for k in policy.mean_z if k != lock], "zero"]:
            z = policy.z(name, lock)
            rec = jax.device_get(run(fault, z))
            distance = float(jnp.linalg.norm(z - own))
            lines.append(
                f"| {lock} | {name} | {distance:.2f} | {record_criteria(rec)} | {fall_steps(rec)} |"
            )
            print(lines[-1], flush=True)
        lines += ["", f"{lock}'s own episodes' z spread {policy.z_spread[lock]:.2f} around their "
                  "mean (RMS distance).", ""]  # fmt: skip
    write_markdown(args.out, lines)
    return 0


def fall_steps(rec: dict) -> str:
    """Median [min, max] of the control step at which each falling episode fell; — if none
    fell (``rec["fallen"]`` (E, T+1) is 1 at the falling step, its index 0 the reset)."""
    fallen = np.asarray(rec["fallen"])
    steps = np.argmax(fallen > 0, axis=1)[metrics.fell(fallen) > 0]
    if steps.size == 0:
        return "—"
    return f"{np.median(steps):g} [{steps.min()}, {steps.max()}]"


if __name__ == "__main__":
    raise SystemExit(main())
