"""A/B of training runs by their learning curves at equal wall-clock: per-seed training return
(``episode_return/seed<k>`` of ``metrics.jsonl``) averaged over a window around each time,
mean ± 95 % CI over the seeds, and the curves over wall-clock and env steps. An arm's seeds are
the vmapped seeds of its run, or several single-seed runs joined by commas (each seed on its own
clock).

    python experiments/curve_ab.py A=DIR/run_a/metrics.jsonl B=DIR/run_b/metrics.jsonl.gz \
        --at 60,120,180,240,290 --out DIR/ab
    python experiments/curve_ab.py A=runs/a_s0,runs/a_s1,runs/a_s2 B=runs/b_s0,runs/b_s1 ...

writes ``DIR/ab.md`` and ``DIR/ab_wall.png`` / ``DIR/ab_steps.png``. The training return is the
stochastic policy's on the run's own training locks, not an evaluation.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.common.cli import comma_floats
from faultquad.eval import figures, metrics
from faultquad.training import metrics_log


def load(path: Path) -> dict[str, Any]:
    """wall_s (N,), env_steps per seed (N,) and returns (seeds, N) of a run's metrics.jsonl, and
    the ``path`` it came from."""
    rows = metrics_log.read_metrics(path)  # stored runs keep it gzipped
    seeds = metrics_log.seed_return_keys(rows)
    returns = np.array([[r.get(k, np.nan) for r in rows] for k in seeds], float)
    return {
        "wall_s": np.array([r["wall_s"] for r in rows], float),
        "env_steps": np.array([r["env_steps"] for r in rows], float) / len(seeds),
        "returns": returns,
        "fall_rate": np.array([r.get("fall_rate", np.nan) for r in rows], float),
        "path": str(path),
    }


def at_time(runs: list[dict[str, Any]], t: float, window_s: float) -> np.ndarray:
    """Per-seed mean return over the iterations with wall_s in [t - window_s, t], the seeds of
    every run of an arm in turn."""
    out = []
    for run in runs:
        sel = (run["wall_s"] <= t) & (run["wall_s"] >= t - window_s)
        if not sel.any():
            wall = run["wall_s"]
            raise SystemExit(
                f"{run['path']}: no iteration logged in [{t - window_s:g}, {t:g}] s (its log "
                f"covers {wall.min():.0f}-{wall.max():.0f} s); pass --at times inside every run "
                "or a wider --window-s"
            )
        out.append(np.nanmean(run["returns"][:, sel], axis=1))
    return np.concatenate(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("runs", nargs="+",
                   help="NAME=PATH[,PATH...]: a run's metrics.jsonl(.gz) or run folder; several "
                   "single-seed runs joined by commas are one arm's seeds")  # fmt: skip
    p.add_argument(
        "--at", type=comma_floats, default="60,120,180,240,290", help="wall-clock times (s)"
    )
    p.add_argument("--window-s", type=float, default=20.0, help="averaging window (s)")
    p.add_argument("--out", type=Path, required=True, help="output prefix")
    args = p.parse_args(argv)
    runs = {}
    for spec in args.runs:
        name, sep, path = spec.partition("=")
        if not sep:
            p.error(f"run {spec!r}: expected NAME=path/to/metrics.jsonl")
        runs[name] = [load(Path(one)) for one in path.split(",")]
    times = args.at
    lines = [
        f"# Training return at equal wall-clock (mean over the {args.window_s:g} s before each "
        "time, per seed; mean ± 95 % CI over seeds)",
        "",
        "| run | seeds | " + " | ".join(f"{t:g} s" for t in times) + " |",
        "| --- | --- | " + " | ".join("---" for _ in times) + " |",
    ]
    per_seed = ["", "Per seed at the last time:", ""]
    for name, run in runs.items():
        cells = []
        for t in times:
            mean, half = metrics.confidence_interval95(at_time(run, t, args.window_s))
            cells.append(f"{mean:.1f} ± {half:.1f}")
        seeds = sum(r["returns"].shape[0] for r in run)
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + " |")
        last = at_time(run, times[-1], args.window_s)
        per_seed.append(f"- {name}: " + ", ".join(f"{v:.1f}" for v in last))
    text = "\n".join(lines + per_seed) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text, encoding="utf-8")
    for x, suffix, label in (("wall_s", "wall", "wall-clock (s, compilation included)"),
                             ("env_steps", "steps", "environment steps per seed")):  # fmt: skip
        curves = {n: [(r[x], ys) for r in arm for ys in r["returns"]] for n, arm in runs.items()}
        figures.plot_reward_curves(curves, f"{args.out}_{suffix}.png", xlabel=label,
                                   ylabel="training return")  # fmt: skip
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
