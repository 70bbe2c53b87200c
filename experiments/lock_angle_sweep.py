"""Does a policy fail on a lock because of *where* the joint is locked? For each source (export,
run directory or ``reference``): its own posture (mean measured angle of each named joint while
walking healthy) and its Table III criteria with that joint locked at a grid of angles (the
paper's protocol).

    python experiments/lock_angle_sweep.py SOURCE [SOURCE ...] --joints HL_hip,HR_hip \
        --angles=-1.5,-1.2,-0.9,-0.6 --episodes 16 --out OUT.md

A policy whose falls vanish once the lock angle is near its own posture fails on the posture
mismatch, not on the lock as such.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from faultquad.common.cli import comma_floats
from faultquad.envs import faults, robot
from faultquad.eval.sources import PolicySource, load_source
from faultquad.eval.sweep import evaluate_source

sys.path.insert(0, str(Path(__file__).resolve().parent))
from probe_common import criteria, write_markdown  # noqa: E402
from seed_table import CRITERIA, meets_bar  # noqa: E402


def cell(per_episode: Mapping[str, np.ndarray]) -> str:
    """One lock angle's falls / x / cos θ / |yaw| over its episodes, **bold** where their
    means meet the walking bar (``seed_table.meets_bar``)."""
    text = criteria(per_episode, sep=" / ")
    means = {c: float(np.mean(per_episode[c])) for c in CRITERIA if c in per_episode}
    return f"**{text}**" if meets_bar(means) else text


def posture(
    source: PolicySource, joints: list[str], episodes: int
) -> tuple[dict[str, float], float]:
    """Mean measured angle (rad) of each joint over the healthy episodes' steps, and the mean
    of sum_j (q_j - J_init_j)^2 (rad^2, the unweighted ``pose`` reward term, negated)."""
    res = evaluate_source(
        source, faults.parse_fault_set("none"), seeds=1, episodes=episodes, record_qpos=True
    )
    q = res.records["qpos"][0, 0, :, 1:, 7:]  # (E, T, 12), steps after the reset
    pose = float(((q - robot.J_INIT) ** 2).sum(-1).mean())
    return {j: float(q[..., robot.JOINT_NAMES.index(j)].mean()) for j in joints}, pose


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("exports", nargs="+", help="exports, run directories or 'reference'")
    p.add_argument("--joints", default="HL_hip,HR_hip", help="motors to lock, one at a time")
    p.add_argument(
        "--angles", type=comma_floats, default="-1.5,-1.2,-0.9,-0.6", help="lock angles (rad)"
    )
    p.add_argument("--episodes", type=int, default=16, help="episodes per cell")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    joints = args.joints.split(",")
    angles = args.angles
    angle_list = ",".join(f"{a:g}" for a in angles)
    specs = [f"{j}@{a:g}" for j in joints for a in angles]
    fault_set = faults.parse_fault_set(specs)  # checks names and ranges before any rollout
    sources = [load_source(export) for export in args.exports]
    lengths = " / ".join(sorted({f"{s.env_config.episode_length_s:g}" for s in sources}))
    lines = [
        "# Lock angle against the policy's posture",
        "",
        f"`python experiments/lock_angle_sweep.py {' '.join(args.exports)} --joints "
        f"{args.joints} --angles={angle_list} --episodes {args.episodes}`; {args.episodes} "
        "episodes per cell, the paper's protocol (an exploration for the context, then the "
        f"scored {lengths} s episode). Posture: the joint's mean measured angle while walking "
        "healthy; Σ(q − J_init)²: the whole posture's distance from the standing pose (rad², "
        "mean over those steps). Cells: falls / x (m) / cos θ / mean |yaw| (rad), **bold** "
        "where the means meet the walking bar (x 2.2-2.75 m, cos θ ≥ 0.995, |yaw| ≤ 0.08 rad, "
        "no falls).",
        "",
        "| source | Σ(q − J_init)² (rad²) | joint | posture (rad) | "
        + " | ".join(f"@{a:g}" for a in angles)
        + " |",
        "| --- | --- | --- | --- | " + " | ".join("---" for _ in angles) + " |",
    ]
    for export, source in zip(args.exports, sources, strict=True):
        own, pose = posture(source, joints, args.episodes)
        res = evaluate_source(source, fault_set, seeds=1, episodes=args.episodes)
        for j in joints:
            cells = [cell(res.per_episode[f"{j}@{a:g}"]) for a in angles]
            lines.append(
                f"| {export} | {pose:.2f} | {j} | {own[j]:.2f} | " + " | ".join(cells) + " |"
            )
            print(lines[-1], flush=True)
    write_markdown(args.out, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
