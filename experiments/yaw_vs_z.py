"""Is a lock's yaw a property of the episode's inferred z or of the trained seed? From sweeps
that stored both (``episodes.npz`` and ``latents.npz`` of ``faultquad.evaluate``), per method
and lock:

* yaw between and within seeds: the SD of the per-seed mean |yaw| over seeds, the mean SD over
  a seed's episodes, and the share of the yaw variance that lies between seeds
  (var(seed means) / (var(seed means) + mean within-seed var));
* does the episode's z predict its yaw: per seed, the Spearman rank correlation over its
  episodes between the yaw and the distance of the episode's z to the nearest training lock's
  mean z (in the seed's latent unit, ``figures.latent_means``), median and range over seeds;
* which training lock's mean z each episode's z lies nearest to (episodes over all seeds).

    python experiments/yaw_vs_z.py results/ab_hindhip/jobs/ref_metarl_pose03/eval \
        --locks HL_hip,HR_hip,HL_knee,HR_knee --out results/ab_hindhip/yaw_vs_z.md

A yaw mostly between seeds that the episode's z does not predict is learnt by the actor, not
missed by the inference of z.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.envs import faults
from faultquad.eval import figures

sys.path.insert(0, str(Path(__file__).resolve().parent))
import seed_table  # noqa: E402


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rho of two 1-D samples (ranks by order; continuous data, so no ties)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def lock_rows(
    z_by_lock: dict[str, np.ndarray], yaw: np.ndarray, lock: str, train_locks: list[str]
) -> dict[str, Any]:
    """The statistics of one method's ``lock`` (module docstring). ``z_by_lock``: ``{lock:
    (seeds, episodes, L) z}`` with the training locks; ``yaw``: (seeds, episodes) |yaw|."""
    seeds = yaw.shape[0]
    seed_means = yaw.mean(axis=1)
    within_var = float(yaw.var(axis=1, ddof=1).mean())
    between_var = float(seed_means.var(ddof=1)) if seeds > 1 else float("nan")
    rhos, nearest = [], Counter()
    names = [t for t in train_locks if t != lock]  # a training lock is not its own neighbour
    for s in range(seeds):
        means, unit = figures.latent_means({k: v[s] for k, v in z_by_lock.items()}, train_locks)
        train = np.stack([means[t] for t in names])
        dist = np.linalg.norm(z_by_lock[lock][s][:, None, :] - train[None], axis=-1) / unit
        rhos.append(rank_correlation(dist.min(axis=1), yaw[s]))
        nearest.update(names[i] for i in dist.argmin(axis=1))
    return {
        "seed_means": seed_means,
        "between_sd": float(np.sqrt(between_var)),
        "within_sd": float(np.sqrt(within_var)),
        "between_share": between_var / (between_var + within_var),
        "rho": np.array(rhos),
        "nearest": nearest,
    }


def load(eval_dir: Path) -> dict[str, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
    """``{method: ({lock: z}, {lock: yaw})}`` of a sweep's latents.npz and episodes.npz (the
    methods with a latent)."""
    out: dict[str, tuple[dict[str, np.ndarray], dict[str, np.ndarray]]] = {}
    for name in ("episodes.npz", "latents.npz"):
        if not (eval_dir / name).is_file():
            raise SystemExit(f"{eval_dir}: no {name} (a faultquad.evaluate sweep of a context "
                             "method has both)")  # fmt: skip
    episodes = seed_table.load([eval_dir])
    with np.load(eval_dir / "latents.npz") as zs:
        for key in zs.files:
            method, lock = key.rsplit("/", 1)
            z, yaw = out.setdefault(method, ({}, {}))
            z[lock] = zs[key]
            yaw[lock] = episodes[method][lock]["yaw"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("evals", nargs="+", type=Path, help="sweep folders (episodes.npz, latents.npz)")
    p.add_argument("--locks", default="HL_hip,HR_hip", help="the locks to report")
    p.add_argument("--train-locks", default="train", help="the methods' training locks")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    locks = list(faults.parse_fault_set(args.locks).names)
    train_locks = list(faults.parse_fault_set(args.train_locks).names)
    lines = [
        "# Yaw between and within trained seeds, and whether the episode's z predicts it",
        "",
        f"`python experiments/yaw_vs_z.py {' '.join(map(str, args.evals))} --locks "
        f"{args.locks}` (module docstring). Yaw: mean |yaw| (rad) per episode. ρ: per seed, "
        "Spearman's rank correlation over its episodes between the yaw and the distance of the "
        "episode's z to the nearest training lock's mean z; median [min, max] over seeds. "
        "Nearest: the training lock whose mean z each episode's z lies nearest to, episodes of "
        "all seeds.",
        "",
        "| method | lock | seeds × episodes | per-seed mean yaw | SD between seeds | SD within a "
        "seed | share between | ρ(z distance, yaw) | nearest training lock |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for eval_dir in args.evals:
        for method, (z, yaw) in load(eval_dir).items():
            missing = [k for k in (*locks, *train_locks) if k not in z]
            if missing:
                raise SystemExit(f"{eval_dir}: {method} has no episodes of {missing}")
            for lock in locks:
                r = lock_rows(z, yaw[lock], lock, train_locks)
                per_seed = " ".join(f"{v:.3f}" for v in r["seed_means"])
                rho = r["rho"]
                near = ", ".join(f"{k} {n}" for k, n in r["nearest"].most_common())
                lines.append(
                    f"| {method} | {lock} | {yaw[lock].shape[0]} × {yaw[lock].shape[1]} | "
                    f"{per_seed} | {r['between_sd']:.3f} | {r['within_sd']:.3f} | "
                    f"{r['between_share']:.2f} | {np.nanmedian(rho):+.2f} "
                    f"[{np.nanmin(rho):+.2f}, {np.nanmax(rho):+.2f}] | {near} |"
                )
    seed_table.write_report(args.out, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
