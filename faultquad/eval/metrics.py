"""Table III metrics (paper §III-C; docs/method.md §6) and result tables.

Per-episode criteria of batched trajectories (:func:`episode_metrics`; numpy or JAX, jittable),
their mean ± std over seeds (:func:`summarize`), the Table III markdown and results files
(:func:`table3_markdown`, :func:`write_results`) and the paper's table
(:func:`load_paper_table3`). Definitions: docs/architecture.md ("Criteria").
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

V_D = 0.5  # m/s, commanded forward speed
EPISODE_DURATION = 5.0  # s, evaluation episode length (docs/method.md §6)

# The paper's lock order in Table III.
PAPER_LOCKS: tuple[str, ...] = (
    "FL_hip",
    "FL_knee",
    "FR_hip",
    "FR_knee",
    "HL_hip",
    "HL_knee",
    "HR_hip",
    "HR_knee",
)
# Criteria of Table III (the paper's three), then ours.
TABLE3_CRITERIA: tuple[str, ...] = ("x_distance", "cos_theta", "yaw")
CRITERIA: tuple[str, ...] = TABLE3_CRITERIA + ("fall_rate", "distance_ratio")
CRITERION_LABELS: dict[str, str] = {
    "x_distance": "x-distance (m) ↑",
    "cos_theta": "cos θ ↑",
    "yaw": "yaw (rad) ↓",
    "fall_rate": "fall rate ↓",
    "distance_ratio": "distance ratio ↑",
}

Array = Any  # np.ndarray or jax.Array


def _xp(*arrays: Array) -> Any:
    """``jnp`` if any input is a JAX array (tracers included), else ``np``."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _float(xp: Any, a: Array) -> Array:
    a = xp.asarray(a)
    return a if xp.issubdtype(a.dtype, xp.floating) else a.astype(xp.float32)


def x_distance(xy: Array) -> Array:
    """Forward distance ``x_end - x_start`` (m) of base xy positions ``(..., T, 2)``."""
    xp = _xp(xy)
    xy = _float(xp, xy)
    return xy[..., -1, 0] - xy[..., 0, 0]


def heading_cosine(xy: Array, eps: float = 1e-6) -> Array:
    """cos of the angle between the start->end vector and (1, 0); 0 if it is shorter than eps."""
    xp = _xp(xy)
    xy = _float(xp, xy)
    d = xy[..., -1, :] - xy[..., 0, :]
    sq = xp.sum(d * d, axis=-1)
    moved = sq > eps * eps
    norm = xp.sqrt(xp.where(moved, sq, xp.ones_like(sq)))  # no 0/0 nor sqrt'(0), also in grad
    return xp.where(moved, d[..., 0] / norm, xp.zeros_like(sq))


def wrap_angle(angle: Array) -> Array:
    """Wrap angles (rad) to (-pi, pi]."""
    xp = _xp(angle)
    angle = _float(xp, angle)
    return xp.arctan2(xp.sin(angle), xp.cos(angle))


def mean_abs_yaw(yaw: Array, target_yaw: float = 0.0) -> Array:
    """Mean over time of ``|wrap(yaw - target_yaw)|`` (rad) for yaw ``(..., T)``."""
    xp = _xp(yaw)
    return xp.mean(xp.abs(wrap_angle(_float(xp, yaw) - target_yaw)), axis=-1)


def fell(fallen: Array) -> Array:
    """Per-episode fall indicator (1.0 / 0.0) from per-step flags ``(..., T)``."""
    xp = _xp(fallen)
    return xp.any(xp.asarray(fallen) > 0, axis=-1).astype(xp.float32)


def fall_rate(fallen: Array, axis: int | tuple[int, ...] | None = None) -> Array:
    """Fraction of episodes that fell, from per-step flags ``(..., T)``.

    The fall indicator of each episode is averaged over ``axis`` of the batch (default: all
    episodes, a scalar); ``axis=()`` keeps the per-episode indicators.
    """
    xp = _xp(fallen)
    ind = fell(fallen)
    if axis == ():
        return ind
    return xp.mean(ind, axis=axis)


def distance_ratio(xy: Array, v_d: float = V_D, duration: float = EPISODE_DURATION) -> Array:
    """``x_distance / (v_d * duration)``: 1.0 for the ideal straight walk at speed v_d."""
    return x_distance(xy) / (v_d * duration)


def episode_metrics(
    xy: Array,
    yaw: Array,
    fallen: Array,
    v_d: float = V_D,
    duration: float = EPISODE_DURATION,
    target_yaw: float = 0.0,
) -> dict[str, Array]:
    """All criteria per episode: ``{criterion: (...)}`` for xy (..., T, 2), yaw/fallen (..., T).

    ``fall_rate`` here is the per-episode indicator, so averaging it gives the rate.
    """
    return {
        "x_distance": x_distance(xy),
        "cos_theta": heading_cosine(xy),
        "yaw": mean_abs_yaw(yaw, target_yaw),
        "fall_rate": fall_rate(fallen, axis=()),
        "distance_ratio": distance_ratio(xy, v_d, duration),
    }


class Stat(NamedTuple):
    """One table cell: mean and std over seeds, and the number of seeds."""

    mean: float
    std: float
    n_seeds: int


def summarize_values(values: Array, ddof: int = 0) -> Stat:
    """Mean ± std over seeds of ``(S, E)`` per-episode values (episodes averaged per seed).

    A 1-D input is taken as one value per seed, ``(S,)``.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 2:
        v = v.mean(axis=1)
    elif v.ndim != 1:
        raise ValueError(f"expected (seeds, episodes) or (seeds,) values, got shape {v.shape}")
    if v.size == 0:
        raise ValueError("no seeds to summarize")
    std = float(v.std(ddof=ddof)) if v.size > ddof else float("nan")
    return Stat(float(v.mean()), std, int(v.size))


# Two-sided 95 % quantiles of Student's t for 1..30 degrees of freedom (beyond: the normal's).
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


def confidence_interval95(values: Array) -> tuple[float, float]:
    """(mean, half-width) of the 95 % Student-t confidence interval of the mean of per-seed
    values ``(S,)`` (or ``(S, E)`` per-episode values, averaged per seed first); the half-width
    is NaN for a single seed."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 2:
        v = v.mean(axis=1)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"expected (seeds,) or (seeds, episodes) values, got shape {v.shape}")
    n = v.size
    if n == 1:
        return float(v[0]), float("nan")
    return float(v.mean()), float(_t975(n - 1) * v.std(ddof=1) / np.sqrt(n))


def _t975(df: float) -> float:
    """Two-sided 95 % Student-t quantile; a fractional df is rounded down (a wider interval),
    after a 1e-9 tolerance, so that a Welch df that is an integer in exact arithmetic (4 from
    3 + 3 seeds of equal variance) is not lost to rounding (3.9999999999999996)."""
    k = int(np.floor(df + 1e-9))
    if k < 1:
        raise ValueError(f"degrees of freedom must be at least 1, got {df}")
    return _T975[k - 1] if k <= len(_T975) else 1.960


def difference_interval95(a: Array, b: Array) -> tuple[float, float]:
    """(mean(a) − mean(b), half-width) of the Welch 95 % confidence interval of the difference
    of two groups' means, from per-seed values ``(S,)`` (or ``(S, E)``, averaged per seed
    first). The Welch-Satterthwaite degrees of freedom are rounded down; the half-width is NaN
    when either group has a single seed, 0 when both groups are constant."""
    va, vb = (np.asarray(x, dtype=np.float64) for x in (a, b))
    va, vb = (v.mean(axis=1) if v.ndim == 2 else v for v in (va, vb))
    if va.ndim != 1 or vb.ndim != 1 or va.size == 0 or vb.size == 0:
        raise ValueError(
            f"expected (seeds,) or (seeds, episodes) values, got {va.shape} and {vb.shape}"
        )
    diff = float(va.mean() - vb.mean())
    if va.size == 1 or vb.size == 1:
        return diff, float("nan")
    qa, qb = va.var(ddof=1) / va.size, vb.var(ddof=1) / vb.size
    if qa + qb == 0.0:
        return diff, 0.0
    df = (qa + qb) ** 2 / (qa**2 / (va.size - 1) + qb**2 / (vb.size - 1))
    return diff, float(_t975(df) * np.sqrt(qa + qb))


def summarize(
    per_episode: Mapping[str, Mapping[str, Array]], ddof: int = 0
) -> dict[str, dict[str, Stat]]:
    """``{lock: {criterion: (S, E) values}}`` -> ``{lock: {criterion: Stat(mean, std, n)}}``.

    Episodes are averaged within each seed first; mean and std (``ddof``) are then taken over
    the seeds.
    """
    return {
        lock: {crit: summarize_values(v, ddof) for crit, v in crits.items()}
        for lock, crits in per_episode.items()
    }


def _cell(value: Any, decimals: int) -> str:
    if value is None:
        return "—"
    mean, std = float(value[0]), float(value[1])
    if not math.isfinite(mean):
        return "—"
    if not math.isfinite(std):
        return f"{mean:.{decimals}f}"
    return f"{mean:.{decimals}f} ± {std:.{decimals}f}"


def _collect(results: Mapping[str, Mapping[str, Mapping[str, Any]]], level: int) -> list[str]:
    seen: dict[str, None] = {}
    for locks in results.values():
        for lock, crits in locks.items():
            if level == 0:
                seen[lock] = None
            else:
                for crit in crits:
                    seen[crit] = None
    return list(seen)


def _ordered(found: list[str], preferred: Sequence[str]) -> list[str]:
    return [c for c in preferred if c in found] + [c for c in found if c not in preferred]


def table3_markdown(
    results: Mapping[str, Mapping[str, Mapping[str, Any]]],
    locks: Sequence[str] | None = None,
    criteria: Sequence[str] | None = None,
    decimals: int = 4,
) -> str:
    """Markdown table in the paper's Table III layout.

    ``results``: ``{method: {lock: {criterion: (mean, std[, n_seeds])}}}``. Columns are the
    locks (default: the paper's order, then any others found); rows are grouped by criterion
    (default: the paper's three, then any others found), one row per method; cells
    ``mean ± std``, ``—`` where missing.
    """
    if locks is None:
        locks = _ordered(_collect(results, 0), PAPER_LOCKS)
    if criteria is None:
        criteria = _ordered(_collect(results, 1), CRITERIA)
    header = "| Criterion | Method | " + " | ".join(locks) + " |"
    sep = "| --- | --- | " + " | ".join("---" for _ in locks) + " |"
    lines = [header, sep]
    for crit in criteria:
        label = CRITERION_LABELS.get(crit, crit)
        for i, (method, by_lock) in enumerate(results.items()):
            cells = [_cell(by_lock.get(lock, {}).get(crit), decimals) for lock in locks]
            lines.append(f"| {label if i == 0 else ''} | {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def write_results(
    results: Mapping[str, Mapping[str, Mapping[str, Any]]],
    out_dir: str | os.PathLike[str],
    locks: Sequence[str] | None = None,
    criteria: Sequence[str] | None = None,
) -> dict[str, Path]:
    """Write ``table.md``, ``results.csv`` (long format) and ``results.json`` into out_dir.

    CSV columns: method, lock, criterion, mean, std, n_seeds (empty where unknown). JSON:
    ``{method: {lock: {criterion: {"mean", "std", "n_seeds"}}}}``, non-finite numbers as null.
    Returns the paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"table": out / "table.md", "csv": out / "results.csv", "json": out / "results.json"}
    paths["table"].write_text(table3_markdown(results, locks, criteria), encoding="utf-8")
    tree: dict[str, dict[str, dict[str, dict[str, Any]]]] = {}
    with paths["csv"].open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["method", "lock", "criterion", "mean", "std", "n_seeds"])
        for method, by_lock in results.items():
            for lock, crits in by_lock.items():
                for crit, value in crits.items():
                    n = int(value[2]) if len(value) > 2 else None
                    w.writerow(
                        [
                            method,
                            lock,
                            crit,
                            repr(float(value[0])),
                            repr(float(value[1])),
                            "" if n is None else n,
                        ]
                    )
                    tree.setdefault(method, {}).setdefault(lock, {})[crit] = {
                        "mean": _num(value[0]),
                        "std": _num(value[1]),
                        "n_seeds": n,
                    }
    paths["json"].write_text(json.dumps(tree, indent=2) + "\n", encoding="utf-8")
    return paths


def load_paper_table3(
    path: str | os.PathLike[str],
) -> dict[str, dict[str, dict[str, tuple[float, float]]]]:
    """Parse the paper's Table III CSV (``criterion,method,<locks...>`` with ``*_mean``/``*_std``
    criterion rows) into ``{method: {lock: {criterion: (mean, std)}}}``.
    """
    raw: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    with Path(path).open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or reader.fieldnames[:2] != ["criterion", "method"]:
            raise ValueError(f"{path}: expected a header starting with 'criterion,method'")
        locks = reader.fieldnames[2:]
        for row in reader:
            crit, _, stat = row["criterion"].rpartition("_")
            if stat not in ("mean", "std") or not crit:
                raise ValueError(f"{path}: bad criterion {row['criterion']!r}")
            for lock in locks:
                raw.setdefault(row["method"], {}).setdefault(lock, {}).setdefault(crit, {})[
                    stat
                ] = float(row[lock])
    out: dict[str, dict[str, dict[str, tuple[float, float]]]] = {}
    for method, by_lock in raw.items():
        for lock, crits in by_lock.items():
            for crit, s in crits.items():
                out.setdefault(method, {}).setdefault(lock, {})[crit] = (
                    s.get("mean", float("nan")),
                    s.get("std", float("nan")),
                )
    return out


def merge_results(
    ours: Mapping[str, Mapping[str, Mapping[str, Any]]],
    paper: Mapping[str, Mapping[str, Mapping[str, Any]]],
    suffix: str = " (paper)",
) -> dict[str, Mapping[str, Mapping[str, Any]]]:
    """Both result sets in one mapping for a side-by-side table; paper methods get ``suffix``."""
    merged: dict[str, Mapping[str, Mapping[str, Any]]] = dict(ours)
    for method, by_lock in paper.items():
        merged[f"{method}{suffix}"] = by_lock
    return merged
