"""A/B of training runs by their learning curves at equal wall-clock: per-seed training return
(``episode_return/seed<k>`` of ``metrics.jsonl``) averaged over a window around each time,
mean ± 95 % CI over the seeds, and the curves over wall-clock and env steps. An arm's seeds are
the vmapped seeds of its run, or several single-seed runs joined by commas (each seed on its own
clock).

    python experiments/curve_ab.py A=DIR/run_a/metrics.jsonl B=DIR/run_b/metrics.jsonl.gz \
        --at 60,120,180,240,290 --out DIR/ab
    python experiments/curve_ab.py A=runs/a_s0,runs/a_s1,runs/a_s2 B=runs/b_s0,runs/b_s1 ...

writes ``DIR/ab.md`` and ``DIR/ab_wall.png`` / ``DIR/ab_steps.png``. The training return is the
stochastic policy's on the run's own training locks, not an evaluation. ``--take-off R`` adds
each seed's take-off: the first iteration (and its wall-clock) at which its return, averaged
over the last ``--take-off-window`` logged iterations, exceeds R; a seed that never does within
its log is counted apart (a seed stuck in a low-return basin).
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
    return from_records(metrics_log.read_metrics(path), path)  # stored runs keep it gzipped


def from_records(rows: list[dict[str, Any]], path: Path) -> dict[str, Any]:
    """:func:`load`'s curves from a run's records already read (``path``: where they came
    from)."""
    seeds = metrics_log.seed_return_keys(rows)
    returns = np.array([[r.get(k, np.nan) for r in rows] for k in seeds], float)
    return {
        "iteration": np.array([r["step"] for r in rows], int),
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


def take_off(run: dict[str, Any], threshold: float, window: int) -> list[tuple[int, float] | None]:
    """Per seed of a run: (iteration, wall_s) of the first logged iteration whose mean return
    over the ``window`` logged iterations ending there exceeds ``threshold``; None where none
    does (the first ``window - 1`` iterations have no full window and never count)."""
    kernel = np.ones(window) / window
    out: list[tuple[int, float] | None] = []
    for returns in run["returns"]:
        smooth = np.convolve(returns, kernel, mode="valid")  # smooth[i] ends at i + window - 1
        above = np.flatnonzero(smooth > threshold)
        if above.size == 0:
            out.append(None)
            continue
        i = int(above[0]) + window - 1
        out.append((int(run["iteration"][i]), float(run["wall_s"][i])))
    return out


def take_off_lines(
    runs: dict[str, list[dict[str, Any]]], threshold: float, window: int
) -> list[str]:
    """The markdown section of every arm's take-off per seed."""
    lines = [
        "",
        f"## Take-off: the first iteration whose return (mean of the last {window} logged "
        f"iterations) exceeds {threshold:g}",
        "",
        "| run | seeds | median iteration | latest | never (within the log) | per seed: iteration "
        "(wall s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, arm in runs.items():
        seeds = [t for run in arm for t in take_off(run, threshold, window)]
        reached = [t[0] for t in seeds if t is not None]
        cells = ", ".join("never" if t is None else f"{t[0]} ({t[1]:.0f})" for t in seeds)
        median = f"{np.median(reached):g}" if reached else "—"
        latest = f"{max(reached)}" if reached else "—"
        never = len(seeds) - len(reached)
        lines.append(f"| {name} | {len(seeds)} | {median} | {latest} | {never} | {cells} |")
    return lines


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
    p.add_argument("--take-off", type=float, default=None,
                   help="add each seed's take-off iteration: the return to exceed")  # fmt: skip
    p.add_argument("--take-off-window", type=int, default=10,
                   help="logged iterations the take-off return is averaged over")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output prefix")
    args = p.parse_args(argv)
    if args.take_off_window < 1:
        p.error(f"--take-off-window {args.take_off_window}: must be >= 1")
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
    if args.take_off is not None:
        per_seed += take_off_lines(runs, args.take_off, args.take_off_window)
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
