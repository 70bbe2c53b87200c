"""The reference generator alone (zero residual) walks the robot forward.

Runs the pure trot reference pi_G (``residual`` action mode, zero action) in the MJX env for
``--episodes`` episodes per condition — the healthy robot and each of the 8 hip/knee locks
(``faults.ALL8_LOCKS``) — and prints a Markdown table of the Table III criteria per condition
(mean ± std over episodes): x-distance (m), cos θ, mean |yaw| (rad), fall rate.

All conditions and episodes form one batch, rolled out by :func:`faultquad.eval.sweep.
evaluate_source` with the ``reference`` source: ``jax.vmap`` over (fault, episode rng) of a
``lax.scan`` over control steps calling ``FaultQuadEnv.step`` directly (no VecEnv, so no
auto-reset). Each episode is frozen at its first ``done`` (the state and the recorded base
position / yaw stay at that step's values), so a fall never lets a fresh episode pollute the
metrics. The trajectory includes the reset pose as its first point. Episode e uses the key
``fold_in(fold_in(PRNGKey(seed), 0), e)`` (evaluate's key scheme).

    python experiments/reference_gait.py --episodes 8 --seed 0 --out results/reference_gait.md

Bar, healthy robot: x-distance >= 1.5 m over 5 s at v_d = 0.5 m/s (ideal 2.5 m),
cos θ >= 0.95, no fall.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax

from faultquad.envs import env as fq_env
from faultquad.envs import faults, gait
from faultquad.eval import metrics
from faultquad.eval.sources import reference_source
from faultquad.eval.sweep import evaluate_source

CONDITIONS: tuple[str, ...] = ("none",) + faults.ALL8_LOCKS


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=8, help="episodes per condition")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (initial joint noise)")
    p.add_argument("--episode-length", type=float, default=5.0, help="episode length (s)")
    p.add_argument("--out", type=str, default=None, help="write the Markdown table here")
    p.add_argument(
        "--yaw-stride-gain",
        type=float,
        default=0.0,
        help="heading feedback of the generator, 1/rad (GaitConfig.yaw_stride_gain; 0 = paper)",
    )
    p.add_argument(
        "--yaw-torque-max",
        type=float,
        default=0.0,
        help="a yaw torque (N·m) on the torso drawn per episode in [-max, max] "
        "(EnvConfig.yaw_torque_max; 0 = none): what the generator does under the disturbance",
    )
    p.add_argument(
        "--conditions",
        type=str,
        default=",".join(CONDITIONS),
        help="comma-separated fault specs ('none' = healthy)",
    )
    return p.parse_args(argv)


def markdown_table(names, stats, episodes: int) -> str:
    cols = [
        ("x_distance", "x-distance (m) ↑", 3),
        ("cos_theta", "cos θ ↑", 4),
        ("yaw", "mean abs yaw (rad) ↓", 3),
        ("fall_rate", "fall rate ↓", 2),
    ]
    lines = [
        "| condition | " + " | ".join(c[1] for c in cols) + " |",
        "| --- | " + " | ".join("---" for _ in cols) + " |",
    ]
    for name in names:
        cells = []
        for key, _, dec in cols:
            st = stats[name][key]
            cells.append(f"{st.mean:.{dec}f} ± {st.std:.{dec}f}")
        label = "healthy" if name == "none" else name
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(f"mean ± std over {episodes} episodes per condition (population std).")
    return "\n".join(lines) + "\n"


def main(argv=None) -> str:
    args = parse_args(argv)
    cfg = fq_env.EnvConfig(
        episode_length_s=args.episode_length,
        gait=gait.GaitConfig(yaw_stride_gain=args.yaw_stride_gain),
    )
    fault_set = faults.parse_fault_set(args.conditions)
    # One rollout implementation: faultquad.eval.sweep's batched, frozen-at-done sweep. Its one
    # "seed" slot holds all episodes, so the stats below are over episodes.
    source = reference_source(cfg)
    if args.yaw_torque_max:  # a training-only perturbation, which sources drop: put it back,
        # since the disturbance itself is what this probe measures
        source.env_config = dataclasses.replace(
            source.env_config, yaw_torque_max=args.yaw_torque_max
        )
    res = evaluate_source(source, fault_set, seeds=1, episodes=args.episodes, seed=args.seed)
    names = list(res.locks)
    stats = {
        name: {k: metrics.summarize_values(v[0]) for k, v in res.per_episode[name].items()}
        for name in names
    }
    table = markdown_table(names, stats, args.episodes)
    header = (
        f"Reference generator alone (zero residual), {res.duration:g} s episodes, "
        f"v_d = {res.v_d} m/s, seed {args.seed}, heading feedback {args.yaw_stride_gain:g} "
        f"1/rad, yaw torque in ±{args.yaw_torque_max:g} N·m; wall time {res.wall_s:.0f} s "
        f"(incl. compile) on {jax.devices()[0].platform}.\n\n"
    )
    text = header + table
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    return text


if __name__ == "__main__":
    main()
