"""Do the seeds that miss the bar show it in training? Each trained seed's evaluation against its
own training curve.

    python experiments/seed_training_vs_bar.py results/ab_hindhip/jobs/ref_metarl_abs05_h100 \
        results/ab_hindhip/jobs/ref_metarl_abs05_h100_seed1 --out seeds_vs_training.md

Each JOB folder is one GPU job as landed (``eval/episodes.npz`` of one method and its one
``run_*/metrics.jsonl(.gz)``); seed k of the sweep is seed k of the run. Per trained seed: its
take-off (the first iteration whose training return, averaged over the last
``--take-off-window`` logged iterations, exceeds ``--take-off``; curve_ab.py's), its final
training return (mean over the last ``--final-window`` logged iterations), its rise over the
last ``--rise-over`` logged iterations (the final return minus the same window's mean that many
iterations earlier: a seed still learning at the end), its cells at the walking bar and the
locks it misses, and its fall rate on each hind hip, and its entropy weight α early in training
(the mean of its logged ``alpha/seed<k>`` over the last ``--alpha-window`` logged iterations up
to ``--alpha-at``, ``seed_curves.py``'s reading; runs that log α per seed only). Then the seeds
that miss the bar on a lock of ``--locks`` (default the hind-leg locks) against the others, on
the take-off, the final return, the rise and α: each group's median and values, and a two-sided
permutation test of the difference of the groups' mean ranks (exact over every split of the
seeds up to ``EXACT_MAX_SPLITS``, else ``MONTE_CARLO_SPLITS`` random splits from a fixed seed).
A seed that never takes off ranks last (a median over such a seed reads "never"). Last, over
the seeds that log α, Spearman's rank correlation of the take-off with that early α and its
two-sided permutation p (exact up to ``EXACT_MAX_SPLITS`` orderings, else random ones). The
training return is the stochastic policy's on the run's own training locks.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from faultquad.envs import faults
from faultquad.training import metrics_log

sys.path.insert(0, str(Path(__file__).resolve().parent))
import curve_ab  # noqa: E402
import seed_curves  # noqa: E402
import seed_table  # noqa: E402

CONDITIONS = (faults.HEALTHY, *faults.ALL8_LOCKS)
HIND = faults.TEST_LOCKS
HIND_HIPS = ("HL_hip", "HR_hip")
EXACT_MAX_SPLITS = 500_000
MONTE_CARLO_SPLITS = 200_000


def early_alpha(rows: list[dict[str, Any]], seeds: int, at: int, window: int) -> list[float | None]:
    """Per seed, the mean of its logged ``alpha/seed<k>`` over the last ``window`` logged
    iterations up to ``at`` (``seed_curves.window_mean``); None for every seed where the run's
    records do not log α per seed (older runs), or a seed none by then."""
    data = seed_curves.seed_series(rows)
    if "alpha" not in data["series"]:
        return [None] * seeds
    means = seed_curves.window_mean(data["iteration"], data["series"]["alpha"], at, window)
    return [None if np.isnan(v) else float(v) for v in means]


def job_seeds(job: Path, threshold: float, take_off_window: int, final_window: int,
              rise_over: int = 200, label: str | None = None, alpha_at: int = 110,
              alpha_window: int = 10) -> list[dict[str, Any]]:  # fmt: skip
    """One record per trained seed of ``job`` (named ``label``, default the folder's name): its
    take-off, final return, its rise over the last ``rise_over`` logged iterations (the final
    return minus the mean of the same window that many iterations earlier; None where the log
    is shorter than both), its α around iteration ``alpha_at`` (:func:`early_alpha`), bar per
    condition and hind-hip fall rates."""
    runs = sorted(job.glob("run_*"))
    if len(runs) != 1:
        raise SystemExit(f"{job}: expected one run_* folder beside eval/, found {len(runs)}")
    data = seed_table.load([job / "eval"])
    if len(data) != 1:
        raise SystemExit(f"{job}/eval: expected the sweep of one method, found {sorted(data)}")
    (by_lock,) = data.values()
    missing = [c for c in CONDITIONS if c not in by_lock]
    if missing:
        raise SystemExit(f"{job}/eval: conditions {missing} were not evaluated")
    met = seed_table.bar_met(by_lock, CONDITIONS)  # (conditions, seeds)
    records = metrics_log.read_metrics(runs[0])
    run = curve_ab.from_records(records, runs[0])
    seeds = met.shape[1]
    if run["returns"].shape[0] != seeds:
        raise SystemExit(f"{runs[0]}: logs {run['returns'].shape[0]} seeds' returns, its sweep "
                         f"evaluated {seeds}")  # fmt: skip
    offs = curve_ab.take_off(run, threshold, take_off_window)
    final = np.nanmean(run["returns"][:, -final_window:], axis=1)
    logged = run["returns"].shape[1]
    rise: list[float | None] = [None] * seeds
    if logged >= final_window + rise_over:
        earlier = run["returns"][:, logged - final_window - rise_over : logged - rise_over]
        rise = [float(v) for v in final - np.nanmean(earlier, axis=1)]
    alpha = early_alpha(records, seeds, alpha_at, alpha_window)
    return [
        {
            "job": label or job.name,
            "seed": k,
            "take_off": None if offs[k] is None else offs[k][0],
            "final_return": float(final[k]),
            "rise": rise[k],
            "alpha": alpha[k],
            "missed": [c for i, c in enumerate(CONDITIONS) if not met[i, k]],
            "falls": {h: float(np.mean(by_lock[h]["fall_rate"][k])) for h in HIND_HIPS},
        }
        for k in range(seeds)
    ]


def mid_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, ties given the mean of the ranks they span."""
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(1, len(values) + 1)
    for v in np.unique(values):
        tied = values == v
        ranks[tied] = ranks[tied].mean()
    return ranks


def rank_test(a: np.ndarray, b: np.ndarray) -> tuple[float, str]:
    """Two-sided permutation p-value of the difference of mean ranks of ``a`` and ``b`` (pooled
    mid-ranks), and how it was computed."""
    ranks = mid_ranks(np.concatenate([a, b]))
    n, k = len(ranks), len(a)
    total = ranks.sum()

    def gap(sum_a: np.ndarray | float) -> np.ndarray | float:
        return np.abs(sum_a / k - (total - sum_a) / (n - k))

    observed = gap(ranks[:k].sum())
    splits = math.comb(n, k)
    if splits <= EXACT_MAX_SPLITS:
        sums = np.array([ranks[list(c)].sum() for c in itertools.combinations(range(n), k)])
        how = f"exact, {splits} splits"
    else:
        rng = np.random.default_rng(0)
        picks = np.argsort(rng.random((MONTE_CARLO_SPLITS, n)), axis=1)[:, :k]
        sums = ranks[picks].sum(axis=1)
        how = f"{MONTE_CARLO_SPLITS} random splits"
    return float(np.mean(gap(sums) >= observed - 1e-9)), how


def spearman_test(a: np.ndarray, b: np.ndarray) -> tuple[float, float, str]:
    """Spearman's ρ of ``a`` and ``b`` (Pearson's on their mid-ranks), its two-sided
    permutation p-value (``b``'s ranks reordered) and how that was computed."""
    ra, rb = mid_ranks(a), mid_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    norm = float(np.sqrt((ra**2).sum() * (rb**2).sum()))
    if norm == 0.0:
        raise SystemExit("Spearman's ρ: one of the two series is constant")
    rho = float(ra @ rb) / norm
    n = len(a)
    if math.factorial(n) <= EXACT_MAX_SPLITS:
        orders = np.array(list(itertools.permutations(range(n))))
        how = f"exact, {len(orders)} orderings"
    else:
        rng = np.random.default_rng(0)
        orders = np.argsort(rng.random((MONTE_CARLO_SPLITS, n)), axis=1)
        how = f"{MONTE_CARLO_SPLITS} random orderings"
    null = (rb[orders] @ ra) / norm
    return rho, float(np.mean(np.abs(null) >= abs(rho) - 1e-9)), how


def markdown(seeds: list[dict[str, Any]], locks: tuple[str, ...], threshold: float,
             take_off_window: int, final_window: int, rise_over: int = 200,
             alpha_at: int = 110, alpha_window: int = 10) -> str:  # fmt: skip
    """The report: every seed's row, the missing seeds against the others, and the take-off
    against the early α."""
    lines = [
        "# The seeds that miss the bar, against their training curves",
        "",
        f"Take-off: the first iteration whose training return (mean of the last "
        f"{take_off_window} logged iterations) exceeds {threshold:g}; final return: the mean "
        f"of the last {final_window} logged iterations; rise: the final return minus the "
        f"mean of the same {final_window} iterations {rise_over} logged iterations earlier "
        f"(still learning at the end where it is large); α: the seed's entropy weight, the "
        f"mean over the last {alpha_window} logged iterations up to {alpha_at} (— where the "
        f"run does not log it per seed). Bar per seed and condition: {seed_table.BAR_TEXT}.",
        "",
        f"| job | seed | take-off (iteration) | final return | rise over the last {rise_over} "
        f"iterations | α at iteration {alpha_at} | cells at the bar | missed | falls HL_hip / "
        "HR_hip |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in seeds:
        off = "never" if s["take_off"] is None else str(s["take_off"])
        missed = ", ".join(s["missed"]) or "—"
        cells = len(CONDITIONS) - len(s["missed"])
        falls = " / ".join(f"{s['falls'][h]:.2f}" for h in HIND_HIPS)
        rise = "—" if s["rise"] is None else f"{s['rise']:+.1f}"
        alpha = "—" if s["alpha"] is None else f"{s['alpha']:.3f}"
        lines.append(f"| {s['job']} | {s['seed']} | {off} | {s['final_return']:.1f} | {rise} | "
                     f"{alpha} | {cells}/{len(CONDITIONS)} | {missed} | {falls} |")  # fmt: skip
    missing = [s for s in seeds if set(s["missed"]) & set(locks)]
    others = [s for s in seeds if not set(s["missed"]) & set(locks)]
    lines += ["", f"## Seeds missing the bar on {', '.join(locks)} ({len(missing)}) against the "
              f"others ({len(others)})", ""]  # fmt: skip
    if not missing or not others:
        lines.append("One group is empty: nothing to compare.")
        return "\n".join(lines + _take_off_vs_alpha(seeds, alpha_at)) + "\n"

    # a seed that never takes off ranks after every one that does (and ties with the others)
    def value(s: dict[str, Any], key: str) -> float:
        return np.inf if s[key] is None else float(s[key])

    def shown(v: float, fmt: str) -> str:
        return "never" if np.isinf(v) else fmt.format(v)

    lines += [
        "| criterion | missing: median | missing: per seed | others: median | two-sided p "
        "(mean ranks) |",
        "| --- | --- | --- | --- | --- |",
    ]
    criteria = [("take_off", "take-off (iteration)", "{:g}"),
                ("final_return", "final return", "{:.1f}")]  # fmt: skip
    if all(s["rise"] is not None for s in seeds):
        criteria.append(("rise", f"rise over the last {rise_over} iterations", "{:+.1f}"))
    if all(s["alpha"] is not None for s in seeds):
        criteria.append(("alpha", f"α at iteration {alpha_at}", "{:.3f}"))
    for key, label, fmt in criteria:
        a = np.array([value(s, key) for s in missing])
        b = np.array([value(s, key) for s in others])
        p, how = rank_test(a, b)
        per_seed = ", ".join(shown(v, fmt) for v in a)
        lines.append(f"| {label} | {shown(np.median(a), fmt)} | {per_seed} | "
                     f"{shown(np.median(b), fmt)} | {p:.3f} ({how}) |")  # fmt: skip
    return "\n".join(lines + _take_off_vs_alpha(seeds, alpha_at)) + "\n"


def _take_off_vs_alpha(seeds: list[dict[str, Any]], alpha_at: int) -> list[str]:
    """The report's last section: Spearman's ρ of the take-off (never: last) and the early α
    over the seeds that log α per seed; nothing where fewer than 4 do."""
    logged = [s for s in seeds if s["alpha"] is not None]
    if len(logged) < 4:
        return []
    off = np.array([np.inf if s["take_off"] is None else float(s["take_off"]) for s in logged])
    alpha = np.array([s["alpha"] for s in logged])
    head = ["", f"## Take-off against α at iteration {alpha_at} ({len(logged)} seeds that log it)"]
    if np.ptp(alpha) == 0 or len(set(off.tolist())) == 1:  # a fixed α (no --agent.learn-alpha)
        return [*head, "", "No rank correlation: the α or the take-off is the same for every seed."]
    rho, p, how = spearman_test(off, alpha)
    return [*head, "", f"Spearman's ρ = {rho:+.2f}, two-sided permutation p = {p:.4f} ({how})."]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("jobs", nargs="+", type=Path,
                   help="landed GPU job folders, each with eval/ and one run_*/")  # fmt: skip
    p.add_argument("--locks", default="hind",
                   help="the locks whose misses split the seeds: 'hind' (the four hind-leg "
                   "locks), 'hind_hips', 'all' (every condition) or a comma list")  # fmt: skip
    p.add_argument("--take-off", type=float, default=100.0, help="take-off return")
    p.add_argument("--take-off-window", type=int, default=10,
                   help="logged iterations the take-off return is averaged over")  # fmt: skip
    p.add_argument("--final-window", type=int, default=20,
                   help="last logged iterations the final return is averaged over")  # fmt: skip
    p.add_argument("--rise-over", type=int, default=200,
                   help="logged iterations the late rise of the return spans")  # fmt: skip
    p.add_argument("--alpha-at", type=int, default=110,
                   help="iteration at which each seed's entropy weight α is read")  # fmt: skip
    p.add_argument("--alpha-window", type=int, default=10,
                   help="logged iterations up to --alpha-at that α is averaged over")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="markdown report to write")
    args = p.parse_args(argv)
    named = {"hind": HIND, "hind_hips": HIND_HIPS, "all": CONDITIONS}
    locks = named.get(args.locks) or tuple(args.locks.split(","))
    unknown = [lock for lock in locks if lock not in CONDITIONS]
    if unknown:
        p.error(f"--locks {args.locks!r}: unknown {unknown}; allowed: {', '.join(named)} or a "
                f"comma list of {', '.join(CONDITIONS)}")  # fmt: skip
    for name in ("take_off_window", "final_window", "rise_over", "alpha_at", "alpha_window"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be >= 1")
    windows = (args.take_off, args.take_off_window, args.final_window, args.rise_over)
    alpha = {"alpha_at": args.alpha_at, "alpha_window": args.alpha_window}
    labels = [job.name for job in args.jobs]
    if len(set(labels)) < len(labels):  # two jobs of one name: matrix/ref_metarl, ...
        labels = [f"{job.parent.name}/{job.name}" for job in args.jobs]
    seeds = [s for job, label in zip(args.jobs, labels, strict=True)
             for s in job_seeds(job, *windows, label=label, **alpha)]  # fmt: skip
    text = markdown(seeds, locks, *windows, **alpha)
    seed_table.write_report(args.out, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
