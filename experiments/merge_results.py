"""Merge the sweeps of several GPU jobs into one results directory.

Each GPU job (``experiments/reproduce.sh``) evaluates what it trained into its own folder
(``results/jobs/<job>/eval``: ``results.json`` with ``_meta``, ``trajectories.npz``) and brings
its runs' training curves back (``results/jobs/<job>/run_<method>/metrics.jsonl``). This script
puts them together:

    python experiments/merge_results.py results/jobs --out results \
        --paper docs/paper_table3.csv

writes ``table.md`` (ours, Table III layout, mean ± std over seeds as the paper gives it),
``seeds.md`` (mean ± 95 % CI over the trained seeds, every seed's row and the walking bar per
seed: ``seed_table.py`` on the jobs' ``episodes.npz``), ``ordering.md`` (``ordering.py``: each
method over the test and the training locks, the paper's claimed orderings checked with a Welch
CI, and how each run was trained: locks, seeds, wall-clock, env steps, reward weights),
``comparison.md`` (ours next to the paper's),
``results.csv`` / ``results.json`` (``_meta``: every job's protocol and sources),
``fig2_trajectories.png`` (from the jobs' ``trajectories.npz``) and the training curves of
every run (its ``metrics.jsonl``, mean and min-max band over its seeds) over env steps per seed,
``fig3_rewards.png``, and over wall-clock, ``fig3_rewards_wall.png``; with ``--snapshots
EXPORT`` also ``fig4_snapshots.png`` (one episode of that policy under ``--snapshot-lock``,
rendered with MuJoCo's off-screen renderer, the jobs' protocol and episode length). Every job
must have used the same locks and episode length; a method found in two jobs is refused (name
the jobs to merge instead).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.eval import figures, metrics, report

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ordering  # noqa: E402
import seed_table  # noqa: E402

PAPER_NAMES = ordering.PAPER_NAMES  # the paper's method names for ours
ORDER = ("reference", "noref_sac", "noref_metarl", "ref_sac", "ref_metarl", "grbal", "rebal")


def _as_stats(by_lock: dict[str, Any]) -> dict[str, dict[str, tuple[float, float, int | None]]]:
    nan = float("nan")
    return {
        lock: {
            c: (
                nan if v["mean"] is None else v["mean"],
                nan if v["std"] is None else v["std"],
                v.get("n_seeds"),
            )
            for c, v in crits.items()
        }
        for lock, crits in by_lock.items()
    }


def collect(job_dirs: list[Path]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """(results {method: {lock: {crit: (mean, std, n)}}}, meta {method: job meta},
    trajectories {method: {lock: (N, T, 2)}}) of every ``<job>/eval`` folder."""
    results: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    trajs: dict[str, Any] = {}
    shape: tuple[Any, ...] | None = None
    for job in job_dirs:
        path = job / "eval" / "results.json"
        if not path.is_file():
            continue
        tree = json.loads(path.read_text(encoding="utf-8"))
        m = tree.pop("_meta", {})
        this = (tuple(m.get("locks", ())), m.get("episode_length_s"), m.get("control_steps"))
        if shape is not None and this != shape:
            raise SystemExit(f"{path}: locks/episode length {this} differ from {shape}")
        shape = this
        for method, by_lock in tree.items():
            if method in results:
                first = meta[method]["job"]
                raise SystemExit(f"{path}: method {method!r} already came from job {first}")
            results[method] = _as_stats(by_lock)
            meta[method] = {
                "job": job.name,
                **{k: v for k, v in m.items() if k != "methods"},
                **m.get("methods", {}).get(method, {}),
            }
        tpath = job / "eval" / "trajectories.npz"
        if tpath.is_file():
            with np.load(tpath) as npz:
                for key in npz.files:
                    method, lock = key.split("/", 1)
                    trajs.setdefault(method, {})[lock] = npz[key]
    if not results:
        raise SystemExit(f"no <job>/eval/results.json under {[str(j) for j in job_dirs]}")
    order = [m for m in ORDER if m in results] + [m for m in results if m not in ORDER]
    return {m: results[m] for m in order}, meta, trajs


def curves(
    job_dirs: list[Path], x: str = "env_steps"
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Training-return curves of every run, per seed (``report.reward_curves``; ``x``:
    ``env_steps`` or ``wall_s``). Every method logs the mean return of the training episodes
    that ended in the iteration (whole episodes of the one env reward: GrBAL/ReBAL carry an
    episode's return across their collection rows), so the curves share one axis."""
    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for job in job_dirs:
        for run in sorted(job.glob("run_*")):
            if any((run / f).is_file() for f in ("metrics.jsonl", "metrics.jsonl.gz")):
                out[run.name.removeprefix("run_")] = report.reward_curves(run, x)
    return out


def snapshots(source: str, lock: str, job_meta: dict[str, Any], path: Path) -> Path:
    """fig4: one episode of ``source`` (a policy export or run directory; evaluation rng
    stream 0, its first trained seed) under ``lock``, with the jobs' adaptation protocol and
    episode length, rendered as a strip of frames (``report.render_snapshot_strip``)."""
    from faultquad import evaluate
    from faultquad.eval.agents import Protocol

    name = Path(source).name.removeprefix("export_")
    results = evaluate.evaluate(
        [source], locks=lock, seeds=1, episodes=1, names=[name], snapshots=True,
        protocol=Protocol(**job_meta.get("protocol", {})),
        episode_length=job_meta.get("episode_length_s"),
    )  # fmt: skip
    return report.render_snapshot_strip(results, lock, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("jobs", help="folder holding one sub-folder per GPU job")
    p.add_argument("--out", required=True, help="results directory to write")
    p.add_argument("--paper", default=None, help="the paper's Table III CSV (comparison.md)")
    p.add_argument("--snapshots", metavar="EXPORT", default=None,
                   help="write fig4_snapshots.png: one episode of this policy export (or run "
                   "directory) under --snapshot-lock")  # fmt: skip
    p.add_argument(
        "--snapshot-lock",
        default="HL_hip",
        help="the lock of fig4 (default HL_hip, an unseen hind-leg lock)",
    )
    args = p.parse_args(argv)
    job_dirs = sorted(d for d in Path(args.jobs).iterdir() if d.is_dir())
    results, meta, trajs = collect(job_dirs)
    out = Path(args.out)
    locks = list(next(iter(meta.values())).get("locks") or [])
    if args.snapshots is not None:  # the cheap checks before anything is written
        if locks and args.snapshot_lock not in locks:
            raise SystemExit(f"--snapshot-lock {args.snapshot_lock!r}: not among the jobs' "
                             f"locks {locks}")  # fmt: skip
        if not Path(args.snapshots).is_dir():
            raise SystemExit(f"--snapshots {args.snapshots}: no such export or run directory")
        try:
            figures.gl_backend()
        except RuntimeError as e:
            raise SystemExit(f"--snapshots needs off-screen rendering: {e}") from e
    paths = metrics.write_results(results, out, locks=locks or None)
    tree = json.loads(paths["json"].read_text(encoding="utf-8"))
    tree["_meta"] = meta
    paths["json"].write_text(json.dumps(tree, indent=2) + "\n", encoding="utf-8")
    paper = metrics.load_paper_table3(args.paper) if args.paper else None
    if paper is not None:
        ours = {PAPER_NAMES.get(m, m): v for m, v in results.items()}
        merged = metrics.merge_results(ours, paper)
        order = [n for pair in ((k, f"{k} (paper)") for k in ours) for n in pair] + [
            k for k in merged if k not in ours and k.removesuffix(" (paper)") not in ours
        ]
        merged = {k: merged[k] for k in order if k in merged}
        (out / "comparison.md").write_text(
            metrics.table3_markdown(merged, locks=locks or None), encoding="utf-8"
        )
    if trajs:
        first = next(iter(meta.values()))
        figures.plot_trajectories(
            trajs, out / "fig2_trajectories.png", locks=locks or None,
            v_d=float(first.get("v_d", 0.5)), duration=float(first.get("episode_length_s", 5.0)),
            layout="grid",
        )  # fmt: skip
    episodes = [j / "eval" for j in job_dirs if (j / "eval" / "episodes.npz").is_file()]
    if episodes:
        per_seed = seed_table.load(episodes)
        per_seed = {m: per_seed[m] for m in results if m in per_seed}  # the tables' order
        axes = "; ".join(f"{m}: {meta[m].get('seed_axis', '?')}" for m in per_seed)
        title, rest = seed_table.markdown(per_seed).split("\n", 1)
        text = f"{title}\n\nThe seeds of each method: {axes}.\n{rest}"
        (out / "seeds.md").write_text(text, encoding="utf-8")
        budgets = ordering.training_budgets([j / "eval" for j in job_dirs])
        (out / "ordering.md").write_text(
            ordering.markdown(per_seed, paper, budgets), encoding="utf-8"
        )
    for x, name, label in (
        ("env_steps", "fig3_rewards.png", "environment steps per seed"),
        ("wall_s", "fig3_rewards_wall.png", "wall-clock (s, compilation included)"),
    ):
        c = curves(job_dirs, x)
        if c:
            figures.plot_reward_curves(c, out / name, xlabel=label)
    if args.snapshots is not None:
        snapshots(args.snapshots, args.snapshot_lock, next(iter(meta.values())),
                  out / "fig4_snapshots.png")  # fmt: skip
    print(f"merged {list(results)} from {[j.name for j in job_dirs]} -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
