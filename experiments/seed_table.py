"""Per-seed statistics of evaluation sweeps: mean ± 95 % CI over trained seeds, every seed's
numbers, and the walking bar checked per seed.

    python experiments/seed_table.py DIR/jobs/ref_metarl/eval DIR/jobs/ref_sac_train/eval \
        --out DIR/seeds.md

Reads each folder's ``episodes.npz`` (``faultquad.evaluate``: keys ``method/lock/criterion``,
arrays (seeds, episodes)). Runs trained one seed each (separate ``--seed`` runs, evaluated as
methods A, B, C) become the trained seeds of one row with ``--pool ARM=A,B,C``: each method's
evaluation streams and episodes are pooled into that seed's episodes. The bar (one trained
seed, one lock, means over its episodes): x-distance 2.2-2.75 m, cos θ ≥ 0.995, mean |yaw| ≤
0.08 rad, no falls.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from faultquad.eval import metrics

CRITERIA = ("x_distance", "cos_theta", "yaw", "fall_rate", "distance_ratio")
HEADS = {"x_distance": "x (m)", "cos_theta": "cos θ", "yaw": "yaw (rad)",
         "fall_rate": "falls", "distance_ratio": "ratio"}  # fmt: skip
DECIMALS = {"x_distance": 2, "cos_theta": 4, "yaw": 3, "fall_rate": 2, "distance_ratio": 2}


def meets_bar(seed: dict[str, float]) -> bool:
    """The bar on one seed's means: x in [2.2, 2.75] m, cos ≥ 0.995, yaw ≤ 0.08 rad, no fall."""
    return (
        2.2 <= seed["x_distance"] <= 2.75
        and seed["cos_theta"] >= 0.995
        and seed["yaw"] <= 0.08
        and seed["fall_rate"] == 0.0
    )


def seed_means(crits: dict[str, np.ndarray]) -> list[dict[str, float]]:
    """Each trained seed's mean over its episodes of every criterion, from one method and lock's
    ``{criterion: (seeds, episodes)}``."""
    seeds = crits["x_distance"].shape[0]
    return [{c: float(np.mean(crits[c][s])) for c in CRITERIA} for s in range(seeds)]


def load(eval_dirs: list[Path]) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``{method: {lock: {criterion: (seeds, episodes)}}}`` from the folders' episodes.npz."""
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for d in eval_dirs:
        with np.load(d / "episodes.npz") as ep:
            for key in ep.files:
                method, lock, crit = key.rsplit("/", 2)
                if method in out and lock in out[method] and crit in out[method][lock]:
                    raise SystemExit(f"{key} appears in two folders")
                out.setdefault(method, {}).setdefault(lock, {})[crit] = np.asarray(ep[key])
    return out


def add_pool_argument(p: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable ``--pool ARM=A,B,...`` option (read back with `parse_pool`)."""
    p.add_argument("--pool", action="append", default=[], metavar="ARM=A,B,...", help=help_text)


def parse_pool(spec: str) -> tuple[str, list[str]]:
    """``"ARM=A,B,C"`` -> ``("ARM", ["A", "B", "C"])``; SystemExit on another shape."""
    arm, sep, names = spec.partition("=")
    if not sep or not arm or not names:
        raise SystemExit(f"--pool {spec!r}: expected ARM=METHOD,METHOD,...")
    return arm, names.split(",")


def pool(data: dict[str, dict[str, dict[str, np.ndarray]]], arm: str, methods: list[str]) -> None:
    """Replace ``methods`` (one trained seed each) in ``data`` by ``arm``, whose seed k is
    ``methods[k]`` with its (streams, episodes) flattened to one row of episodes."""
    missing = [m for m in methods if m not in data]
    if missing or len(methods) < 2 or arm in data:
        raise SystemExit(
            f"--pool {arm}={','.join(methods)}: needs two or more of the loaded methods "
            f"({', '.join(data)}) and a new name; missing {missing or 'none'}"
        )
    runs = [data.pop(m) for m in methods]
    data[arm] = {
        lock: {c: np.stack([r[lock][c].reshape(-1) for r in runs]) for c in crits}
        for lock, crits in runs[0].items()
    }


def select(data: dict[str, dict[str, dict[str, np.ndarray]]], names: list[str]) -> None:
    """Keep only the methods or arms ``names`` of ``data``, in that order (``--only``)."""
    missing = [n for n in names if n not in data]
    if missing or not names:
        raise SystemExit(f"--only {','.join(names)}: {missing or 'nothing'} not among the "
                         f"loaded methods and arms ({', '.join(data)})")  # fmt: skip
    kept = {n: data[n] for n in names}
    data.clear()
    data.update(kept)


def markdown(data: dict[str, dict[str, dict[str, np.ndarray]]]) -> str:
    lines = [
        "# Per trained seed: mean ± 95 % CI (Student t over seeds), the bar per seed",
        "",
        "Bar (one seed's means over its episodes): x 2.2-2.75 m, cos θ ≥ 0.995, mean |yaw| ≤ "
        "0.08 rad, no falls.",
        "",
        "| method | lock | " + " | ".join(HEADS[c] for c in CRITERIA) + " | seeds at bar |",
        "| --- | --- | " + " | ".join("---" for _ in CRITERIA) + " | --- |",
    ]
    per_seed_lines = ["", "## Every seed", "",
                      "| method | lock | seed | " + " | ".join(HEADS[c] for c in CRITERIA)
                      + " | bar |", "| --- | --- | --- | " + " | ".join("---" for _ in CRITERIA)
                      + " | --- |"]  # fmt: skip
    for method, by_lock in data.items():
        for lock, crits in by_lock.items():
            cells = []
            for c in CRITERIA:
                mean, half = metrics.confidence_interval95(crits[c])
                cells.append(f"{mean:.{DECIMALS[c]}f} ± {half:.{DECIMALS[c]}f}")
            means = seed_means(crits)
            seeds = len(means)
            ok = [meets_bar(m) for m in means]
            lines.append(f"| {method} | {lock} | " + " | ".join(cells) + f" | {sum(ok)}/{seeds} |")
            for s, m in enumerate(means):
                vals = " | ".join(f"{m[c]:.{DECIMALS[c]}f}" for c in CRITERIA)
                per_seed_lines.append(
                    f"| {method} | {lock} | {s} | {vals} | {'met' if ok[s] else 'no'} |"
                )
    return "\n".join(lines + per_seed_lines) + "\n"


def write_report(path: Path, text: str) -> None:
    """Write the markdown ``text`` to ``path`` (its folder made) and print it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    print(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("eval_dirs", nargs="+", type=Path, help="faultquad.evaluate output folders")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    add_pool_argument(p, "treat the single-seed methods A, B, ... as trained seeds of ARM")
    p.add_argument("--only", metavar="NAME,...", help="report only these methods or arms, "
                   "in this order (after pooling); default: every one loaded")  # fmt: skip
    args = p.parse_args(argv)
    data = load(args.eval_dirs)
    for spec in args.pool:
        pool(data, *parse_pool(spec))
    if args.only is not None:
        select(data, args.only.split(","))
    write_report(args.out, markdown(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
