"""Each trained seed's early training, metric by metric: which moves first in a seed that takes
off late? The per-seed metrics of vmapped runs (``metrics_log.PER_SEED_METRICS``: return,
falls, α, policy entropy and log-std, critic TD error, residual |action|), read at chosen
iterations beside each seed's take-off, and drawn over the first iterations.

    J=results/ab_hindhip/jobs
    python experiments/seed_curves.py $J/ref_metarl_it1000_0/run_ref_metarl_it1000_0 \
        $J/ref_metarl_it1000_1/run_ref_metarl_it1000_1 --at 20,50,80,110,150,200 \
        --out results/ab_hindhip/it1000/seed_curves

Writes ``OUT.md``: per metric that every run logs per seed, a row per seed with its take-off
(``curve_ab.py``'s: the first iteration whose return, averaged over the last
``--take-off-window`` logged iterations, exceeds ``--take-off``) and the metric's mean over the
``--window`` logged iterations up to each ``--at``, the seeds in order of take-off (never:
last); and ``OUT.png``: a panel per metric over iterations 0-``--until``, a line per seed, the
seeds taking off after ``--late`` (or never) drawn bold. Runs that log a metric for no seed
(runs from before it was logged per seed) leave that metric out, named in the report.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from faultquad.common.cli import comma_floats  # noqa: E402
from faultquad.training import metrics_log  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import curve_ab  # noqa: E402


def seed_series(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """A run's iterations (N,) and, per metric of ``PER_SEED_METRICS`` its records log per seed
    for every seed, the (seeds, N) values (NaN at an iteration that lacks it)."""
    seeds = len(metrics_log.seed_return_keys(rows))
    out: dict[str, Any] = {"iteration": np.array([r["step"] for r in rows], int), "series": {}}
    for metric in metrics_log.PER_SEED_METRICS:
        keys = [f"{metric}/seed{k}" for k in range(seeds)]
        if seeds > 1 and all(any(k in r for r in rows) for k in keys):
            out["series"][metric] = np.array([[r.get(k, np.nan) for r in rows] for k in keys])
    return out


def window_mean(iteration: np.ndarray, values: np.ndarray, at: float, window: int) -> np.ndarray:
    """Per seed, the NaN-ignoring mean of ``values`` (seeds, N) over the last ``window`` logged
    iterations up to ``at``; NaN where none is logged by then."""
    upto = np.flatnonzero(iteration <= at)[-window:]
    if not len(upto):
        return np.full(values.shape[0], np.nan)
    with warnings.catch_warnings():  # a seed with nothing logged in the window: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(values[:, upto], axis=1)


def markdown(seeds: list[dict[str, Any]], metrics: list[str], left_out: list[str],
             at: list[float], window: int, threshold: float,
             take_off_window: int) -> str:  # fmt: skip
    """The report: a table per metric, a row per seed in order of take-off."""
    lines = [
        "# Each seed's early training, metric by metric",
        "",
        f"Take-off: the first iteration whose training return (mean of the last "
        f"{take_off_window} logged iterations) exceeds {threshold:g}. Each cell: the metric's "
        f"mean over the last {window} logged iterations up to that iteration. Seeds in order "
        "of take-off.",
    ]
    if left_out:
        lines += ["", f"Not logged per seed by every run, left out: {', '.join(left_out)}."]
    for metric in metrics:
        lines += [
            "",
            f"## {metric}",
            "",
            "| run | seed | take-off | " + " | ".join(f"it {a:g}" for a in at) + " |",
            "| --- | --- | --- | " + " | ".join("---" for _ in at) + " |",
        ]
        for s in seeds:
            off = "never" if s["take_off"] is None else str(s["take_off"])
            cells = " | ".join("—" if np.isnan(v) else f"{v:.3g}" for v in s["at"][metric])
            lines.append(f"| {s['run']} | {s['seed']} | {off} | {cells} |")
    return "\n".join(lines) + "\n"


def plot(seeds: list[dict[str, Any]], metrics: list[str], until: int, late: int,
         path: Path) -> Path:  # fmt: skip
    """A panel per metric, a line per seed over iterations 0-``until``; late seeds bold."""
    cols = min(3, len(metrics))
    rows = -(-len(metrics) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, metric in zip(axes.flat, metrics, strict=False):
        for s in seeds:
            keep = s["iteration"] <= until
            is_late = s["take_off"] is None or s["take_off"] > late
            ax.plot(s["iteration"][keep], s["series"][metric][keep],
                    lw=2.0 if is_late else 0.7, alpha=1.0 if is_late else 0.6,
                    label=f"{s['run']} s{s['seed']} ({s['take_off'] or 'never'})")  # fmt: skip
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel("iteration", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(metrics) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=5, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument(
        "runs",
        nargs="+",
        type=Path,
        help="run folders or their metrics.jsonl(.gz), each of several vmapped seeds",
    )
    p.add_argument("--at", type=comma_floats, default="20,50,80,110,150,200",
                   help="iterations at which each metric is read")  # fmt: skip
    p.add_argument("--window", type=int, default=10,
                   help="logged iterations up to each --at that a cell averages")  # fmt: skip
    p.add_argument("--take-off", type=float, default=100.0, help="take-off return")
    p.add_argument("--take-off-window", type=int, default=10,
                   help="logged iterations the take-off return is averaged over")  # fmt: skip
    p.add_argument(
        "--late",
        type=int,
        default=150,
        help="seeds taking off after this iteration (or never) are drawn bold",
    )
    p.add_argument("--until", type=int, default=400, help="last iteration drawn")
    p.add_argument("--out", type=Path, required=True, help="output prefix (OUT.md, OUT.png)")
    args = p.parse_args(argv)
    for name in ("window", "take_off_window", "until"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    labels = [(r.parent.name if r.is_file() else r.name) for r in args.runs]
    if len(set(labels)) < len(labels):
        p.error(f"runs {labels}: two runs of one name; pass distinct run folders")
    records = [metrics_log.read_metrics(r) for r in args.runs]
    loaded = [seed_series(rows) for rows in records]
    for run, data in zip(args.runs, loaded, strict=True):
        if "episode_return" not in data["series"]:
            p.error(f"{run}: logs one seed's return only; a vmapped run of several seeds is needed")
    metrics = [m for m in metrics_log.PER_SEED_METRICS if all(m in d["series"] for d in loaded)]
    left_out = [m for m in metrics_log.PER_SEED_METRICS if m not in metrics]
    seeds = []
    for label, run, rows, data in zip(labels, args.runs, records, loaded, strict=True):
        curve = curve_ab.from_records(rows, run)
        offs = curve_ab.take_off(curve, args.take_off, args.take_off_window)
        at = {  # metric: (len(--at), seeds)
            m: np.array(
                [window_mean(data["iteration"], data["series"][m], a, args.window) for a in args.at]
            )
            for m in metrics
        }
        for k, off in enumerate(offs):
            seeds.append({
                "run": label, "seed": k, "take_off": None if off is None else off[0],
                "iteration": data["iteration"],
                "series": {m: data["series"][m][k] for m in metrics},
                "at": {m: at[m][:, k] for m in metrics},
            })  # fmt: skip
    seeds.sort(key=lambda s: np.inf if s["take_off"] is None else s["take_off"])
    text = markdown(seeds, metrics, left_out, args.at, args.window, args.take_off,
                    args.take_off_window)  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text, encoding="utf-8")
    plot(seeds, metrics, args.until, args.late, args.out.with_suffix(".png"))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
