"""Sim-to-sim: an exported controller (numpy, ``faultquad.export.inference.Controller``) in plain
MuJoCo (C) under the training solver settings, MuJoCo's default solver settings, +20 % torso mass
and ground friction 0.5, next to the same export's MJX sweep.

    python experiments/sim2sim.py EXPORT --mjx EVAL_DIR --seed-index 0 --episodes 8 --out OUT.md

Every episode follows the paper's protocol as ``faultquad.evaluate`` does: a 1 s exploration
from its own reset with the prior-mean z (50 transitions of context), then the scored 5 s
episode from a fresh reset with the posterior-mean z, held. Reset keys differ from the MJX
sweep's (same distribution of initial joint noise), so rows compare distributions, not
episodes. ``--mjx``: a sweep of the same trained seed (``episodes.npz``, its ``--seed-index``
slot), shown as the first column.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

from faultquad import play
from faultquad.envs import faults


def train_solver(m: mujoco.MjModel) -> None:
    """The package's scene as trained: Newton, 4 iterations, 8 line-search, pyramidal, no
    eulerdamp."""


def default_solver(m: mujoco.MjModel) -> None:
    """MuJoCo's default iterations (100, line search 50) and eulerdamp, elliptic cones."""
    m.opt.iterations, m.opt.ls_iterations = 100, 50
    m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)


def heavier_torso(m: mujoco.MjModel) -> None:
    """+20 % torso mass (and inertia)."""
    b = m.body("torso").id
    m.body_mass[b] *= 1.2
    m.body_inertia[b] *= 1.2


def low_friction(m: mujoco.MjModel) -> None:
    """Sliding friction 0.5 at every foot-floor contact (the explicit pairs) and the floor."""
    m.pair_friction[:, 0:2] = 0.5
    m.geom_friction[m.geom("floor").id, 0] = 0.5


CONDITIONS: dict[str, Callable[[mujoco.MjModel], None]] = {
    "C, training solver": train_solver,
    "C, MuJoCo default solver": default_solver,
    "C, torso +20 %": heavier_torso,
    "C, friction 0.5": low_friction,
}


def run(
    export: str, locks: list[str], episodes: int
) -> tuple[dict[str, dict[str, dict[str, float]]], str]:
    """({condition: {lock: {criterion: mean over episodes}}} in MuJoCo C, the protocol in
    words: the export's exploration and scored episode lengths)."""
    controller, cfg = play.load(export, protocol="explore")
    explore_s = (controller.explore_steps + 1) * cfg.ctrl_dt  # +1: the step that infers z
    out: dict[str, dict[str, dict[str, float]]] = {}
    for cond, modify in CONDITIONS.items():
        out[cond] = {}
        for lock in locks:
            _, fault = faults.parse_fault(lock)
            sim = play.MujocoSim(cfg, fault)
            modify(sim.model)
            rows = []
            for e in range(episodes):
                play.rollout(controller, sim, explore_s, seed=2 * e)
                scored = play.rollout(controller, sim, cfg.episode_length_s, seed=2 * e + 1,
                                      keep_latent=True)  # fmt: skip
                rows.append(scored.metrics(cfg.target_velocity))
            out[cond][lock] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            print(cond, lock, {k: round(v, 3) for k, v in out[cond][lock].items()}, flush=True)
    protocol = (
        f"{explore_s:g} s exploration ({controller.explore_steps} transitions of context), then "
        f"the scored {cfg.episode_length_s:g} s episode with the posterior-mean z"
    )
    return out, protocol


def mjx_column(eval_dir: Path, method: str, seed: int, locks: list[str]) -> dict[str, dict]:
    with np.load(eval_dir / "episodes.npz") as ep:
        return {
            lock: {c: float(ep[f"{method}/{lock}/{c}"][seed].mean())
                   for c in ("x_distance", "cos_theta", "yaw", "fall_rate")}
            for lock in locks
        }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("export", help="a policy export directory")
    p.add_argument("--mjx", type=Path, default=None, help="MJX sweep of the same trained seed")
    p.add_argument("--method", default="ref_metarl", help="the export's name in that sweep")
    p.add_argument("--seed-index", type=int, default=0, help="its trained-seed slot there")
    p.add_argument("--locks", default="none,all8", help="fault spec (faults.py syntax)")
    p.add_argument("--episodes", type=int, default=8, help="episodes per lock and condition")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    locks = list(faults.parse_fault_set(args.locks).names)
    table, protocol = run(args.export, locks, args.episodes)
    if args.mjx is not None:
        mjx = mjx_column(args.mjx, args.method, args.seed_index, locks)
        table = {"MJX (its GPU sweep)": mjx, **table}
    lines = [
        f"# Sim-to-sim of {args.export}: x-distance (m) / falls / mean |yaw| (rad)",
        "",
        f"{args.episodes} episodes per cell in MuJoCo C (paper protocol: {protocol}); "
        "`python experiments/sim2sim.py` (module docstring).",
        "",
        "| lock | " + " | ".join(table) + " |",
        "| --- | " + " | ".join("---" for _ in table) + " |",
    ]
    for lock in locks:
        cells = [f"{t[lock]['x_distance']:.2f} / {t[lock]['fall_rate']:.2f} / {t[lock]['yaw']:.3f}"
                 for t in table.values()]  # fmt: skip
        lines.append(f"| {lock} | " + " | ".join(cells) + " |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
