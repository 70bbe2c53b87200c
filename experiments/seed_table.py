"""Per-seed statistics of evaluation sweeps: mean ± 95 % CI over trained seeds, every seed's
numbers, and the walking bar checked per seed.

    python experiments/seed_table.py DIR/jobs/ref_metarl/eval DIR/jobs/ref_sac_train/eval \
        --out DIR/seeds.md

Reads each folder's ``episodes.npz`` (``faultquad.evaluate``: keys ``method/lock/criterion``,
arrays (seeds, episodes)); ``NAME=DIR`` loads a folder's one method as NAME, so that two jobs
of one method stand side by side. Runs trained one seed each (separate ``--seed`` runs,
evaluated as methods A, B, C) become the trained seeds of one row with ``--pool ARM=A,B,C``:
each method's evaluation streams and episodes are pooled into that seed's episodes. Vmapped
multi-seed runs of one arm trained from different ``--seed`` roots join with ``--join
ARM=A,B``: ARM's trained seeds are A's, then B's. ``--versus BASE,ARM`` adds, per lock and
criterion, ARM − BASE with a Welch 95 % CI over the two arms' trained seeds, marked where it
excludes zero; ``--paired BASE,ARM`` does the same for one arm's trained seeds under two
evaluations (e.g. two adaptation protocols), with a paired t interval over the per-seed
differences and the cells at the bar that one evaluation meets and the other misses. The bar
(one trained seed, one lock, means over its episodes): x-distance 2.2-2.75 m, cos θ ≥ 0.995,
mean |yaw| ≤ 0.08 rad, no falls; "Cells at the bar" counts, per method or arm, the seed × lock
cells that meet it (in all, per seed, on the hind-leg locks and on the hind hips).

    python experiments/seed_table.py DIR/jobs/ref_metarl_pose03/eval \
        DIR/jobs/ref_metarl_pose03_seed1/eval DIR/jobs/ref_metarl_ytq4/eval \
        DIR/jobs/ref_metarl_ytq4_seed1/eval \
        --join pose03=ref_metarl_pose03,ref_metarl_pose03_seed1 \
        --join ytq4=ref_metarl_ytq4,ref_metarl_ytq4_seed1 --versus pose03,ytq4 --out DIR/x.md
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from faultquad.eval import metrics

CRITERIA = ("x_distance", "cos_theta", "yaw", "fall_rate", "distance_ratio")
HEADS = {"x_distance": "x (m)", "cos_theta": "cos θ", "yaw": "yaw (rad)",
         "fall_rate": "falls", "distance_ratio": "ratio"}  # fmt: skip
DECIMALS = {"x_distance": 2, "cos_theta": 4, "yaw": 3, "fall_rate": 2, "distance_ratio": 2}


# The bar's x-distance range (m) in a 5 s episode at the commanded 0.5 m/s (ideal 2.5 m): a
# distance ratio of 0.88-1.10; its cos θ floor and mean |yaw| ceiling (rad); and the bar in
# words, as every report states it.
BAR_X_M = (2.2, 2.75)
BAR_COS_MIN = 0.995
BAR_YAW_MAX_RAD = 0.08
BAR_TEXT = (
    f"x {BAR_X_M[0]}-{BAR_X_M[1]} m, cos θ ≥ {BAR_COS_MIN}, mean |yaw| ≤ {BAR_YAW_MAX_RAD} rad, "
    "no falls"
)


def meets_bar(seed: dict[str, float]) -> bool:
    """The bar on one seed's means (``BAR_TEXT``)."""
    return (
        BAR_X_M[0] <= seed["x_distance"] <= BAR_X_M[1]
        and seed["cos_theta"] >= BAR_COS_MIN
        and seed["yaw"] <= BAR_YAW_MAX_RAD
        and seed["fall_rate"] == 0.0
    )


def seed_means(crits: dict[str, np.ndarray]) -> list[dict[str, float]]:
    """Each trained seed's mean over its episodes of every criterion, from one method and lock's
    ``{criterion: (seeds, episodes)}``."""
    seeds = crits["x_distance"].shape[0]
    return [{c: float(np.mean(crits[c][s])) for c in CRITERIA} for s in range(seeds)]


def bar_met(by_lock: Mapping[str, Mapping[str, np.ndarray]], locks: Sequence[str]) -> np.ndarray:
    """``(locks, seeds)`` bools: whether each trained seed's means meet the bar at each lock."""
    return np.asarray(
        [[meets_bar(m) for m in seed_means(by_lock[lock])] for lock in locks], dtype=bool
    )


def interval_cell(diff: float, half: float, decimals: int) -> str:
    """``"+d ± h"`` with ``decimals`` digits, **bold** where the interval excludes zero."""
    cell = f"{diff:+.{decimals}f} ± {half:.{decimals}f}"
    return f"**{cell}**" if abs(diff) > half else cell


def parse_eval_dir(spec: str) -> tuple[Path, str | None]:
    """``"DIR"`` -> ``(DIR, None)``; ``"NAME=DIR"`` -> ``(DIR, NAME)``: the folder's one method
    loads as NAME (two jobs of one method, e.g. ``ref_sac_train``, side by side)."""
    name, sep, path = spec.partition("=")
    if sep and name and path and "/" not in name:
        return Path(path), name
    return Path(spec), None


def load(
    eval_dirs: list[Path], labels: list[str | None] | None = None
) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``{method: {lock: {criterion: (seeds, episodes)}}}`` from the folders' episodes.npz;
    ``labels[i]``, where given, renames folder i's method (SystemExit unless it holds one)."""
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for d, label in zip(eval_dirs, labels or [None] * len(eval_dirs), strict=True):
        with np.load(d / "episodes.npz") as ep:
            methods = sorted({key.rsplit("/", 2)[0] for key in ep.files})
            if label is not None and len(methods) != 1:
                raise SystemExit(f"{label}={d}: NAME=DIR renames a folder of one method; "
                                 f"{d} holds {len(methods)} ({', '.join(methods)})")  # fmt: skip
            for key in ep.files:
                method, lock, crit = key.rsplit("/", 2)
                method = label or method
                if method in out and lock in out[method] and crit in out[method][lock]:
                    raise SystemExit(f"{method}/{lock}/{crit} appears in two folders; load "
                                     f"one as NAME=DIR")  # fmt: skip
                out.setdefault(method, {}).setdefault(lock, {})[crit] = np.asarray(ep[key])
    return out


def add_pool_argument(p: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable ``--pool ARM=A,B,...`` option (read back with `parse_pool`)."""
    p.add_argument("--pool", action="append", default=[], metavar="ARM=A,B,...", help=help_text)


def parse_pool(spec: str, option: str = "--pool") -> tuple[str, list[str]]:
    """``"ARM=A,B,C"`` -> ``("ARM", ["A", "B", "C"])``; SystemExit naming ``option`` on
    another shape."""
    arm, sep, names = spec.partition("=")
    if not sep or not arm or not names:
        raise SystemExit(f"{option} {spec!r}: expected ARM=METHOD,METHOD,...")
    return arm, names.split(",")


def _take(data: dict[str, dict[str, dict[str, np.ndarray]]], option: str, arm: str,
          methods: list[str]) -> list[dict[str, dict[str, np.ndarray]]]:  # fmt: skip
    """Remove ``methods`` (two or more loaded ones, with the same locks and criteria) from
    ``data`` for the new ``arm``; SystemExit naming ``option`` otherwise, ``data`` untouched."""
    missing = [m for m in methods if m not in data]
    if missing or len(methods) < 2 or arm in data:
        raise SystemExit(
            f"{option} {arm}={','.join(methods)}: needs two or more of the loaded methods "
            f"({', '.join(data)}) and a new name; missing {missing or 'none'}"
        )
    shapes = {m: sorted((lock, sorted(c)) for lock, c in data[m].items()) for m in methods}
    if any(shape != shapes[methods[0]] for shape in shapes.values()):
        raise SystemExit(f"{option} {arm}={','.join(methods)}: the methods were evaluated on "
                         f"different locks or criteria")  # fmt: skip
    return [data.pop(m) for m in methods]


def pool(data: dict[str, dict[str, dict[str, np.ndarray]]], arm: str, methods: list[str]) -> None:
    """Replace ``methods`` (one trained seed each) in ``data`` by ``arm``, whose seed k is
    ``methods[k]`` with its (streams, episodes) flattened to one row of episodes."""
    runs = _take(data, "--pool", arm, methods)
    data[arm] = {
        lock: {c: np.stack([r[lock][c].reshape(-1) for r in runs]) for c in crits}
        for lock, crits in runs[0].items()
    }


def join(data: dict[str, dict[str, dict[str, np.ndarray]]], arm: str, methods: list[str]) -> None:
    """Replace ``methods`` (each with its own trained seeds, the same episodes per seed) in
    ``data`` by ``arm``, whose trained seeds are theirs in that order."""
    runs = _take(data, "--join", arm, methods)
    episodes = {m: {a.shape[1] for by_crit in r.values() for a in by_crit.values()}
                for m, r in zip(methods, runs, strict=True)}  # fmt: skip
    if len(set().union(*episodes.values())) > 1:
        raise SystemExit(f"--join {arm}={','.join(methods)}: the methods have different "
                         f"episodes per seed ({episodes}); join runs of one protocol")  # fmt: skip
    data[arm] = {
        lock: {c: np.concatenate([r[lock][c] for r in runs]) for c in crits}
        for lock, crits in runs[0].items()
    }


def parse_versus(spec: str, option: str = "--versus") -> tuple[str, str]:
    """``"BASE,ARM"`` -> ``("BASE", "ARM")``; SystemExit on another shape."""
    names = spec.split(",")
    if len(names) != 2 or not all(names) or names[0] == names[1]:
        raise SystemExit(f"{option} {spec!r}: expected BASE,ARM (two different methods or arms)")
    return names[0], names[1]


def versus_markdown(data: dict[str, dict[str, dict[str, np.ndarray]]], base: str, arm: str,
                    paired: bool = False) -> str:  # fmt: skip
    """Per lock the difference ARM − BASE of each criterion's per-seed means, with its Welch
    95 % CI over the two arms' trained seeds; **bold** where the interval excludes zero.

    ``paired``: ARM and BASE are the same trained seeds, in the same order, under two
    evaluations (``--paired``): the CI is Student's t over the per-seed differences, and the
    table ends with the seed × lock cells at the bar that each evaluation has and the cells
    that one meets and the other misses."""
    option = "--paired" if paired else "--versus"
    missing = [n for n in (base, arm) if n not in data]
    if missing:
        raise SystemExit(f"{option} {base},{arm}: {missing} not among the loaded methods and "
                         f"arms ({', '.join(data)})")  # fmt: skip
    seeds = {n: next(iter(data[n].values()))["x_distance"].shape[0] for n in (base, arm)}
    locks = [lock for lock in data[base] if lock in data[arm]]
    if paired and seeds[base] != seeds[arm]:
        raise SystemExit(f"--paired {base},{arm}: pairs need equal trained seeds, got "
                         f"{seeds[base]} and {seeds[arm]}")  # fmt: skip
    interval = (
        f"Student's t 95 % CI over the {seeds[arm]} per-seed differences (the same "
        "trained seeds under both)"
        if paired
        else f"Welch 95 % CI over the trained seeds ({seeds[arm]} against {seeds[base]})"
    )
    lines = [
        "",
        f"## {arm} − {base}" + (" (paired)" if paired else ""),
        "",
        f"Per lock, {arm} minus {base} of each criterion's per-seed means, with the {interval}; "
        "**bold** where the interval excludes zero (beyond the seed spread).",
        "",
        "| lock | " + " | ".join(HEADS[c] for c in CRITERIA) + " |",
        "| --- | " + " | ".join("---" for _ in CRITERIA) + " |",
    ]
    for lock in locks:
        cells = []
        for c in CRITERIA:
            if paired:
                d = np.mean(data[arm][lock][c], axis=1) - np.mean(data[base][lock][c], axis=1)
                diff, half = metrics.confidence_interval95(d)
            else:
                diff, half = metrics.difference_interval95(data[arm][lock][c],
                                                           data[base][lock][c])  # fmt: skip
            cells.append(interval_cell(diff, half, DECIMALS[c]))
        lines.append(f"| {lock} | " + " | ".join(cells) + " |")
    if paired:
        met = {n: bar_met(data[n], locks) for n in (base, arm)}

        def only(a: str, b: str) -> str:
            """The cells that evaluation ``a`` meets and ``b`` misses."""
            cells = []
            for lock, oka, okb in zip(locks, met[a], met[b], strict=True):
                cells += [f"{lock} seed {k}" for k, (x, y) in enumerate(zip(oka, okb, strict=True))
                          if x and not y]  # fmt: skip
            return ", ".join(cells) or "none"

        lines += [
            "",
            f"Cells at the bar: {base} {_count(met[base])}, {arm} {_count(met[arm])}; "
            f"met by {arm} only: {only(arm, base)}; by {base} only: {only(base, arm)}.",
        ]
    return "\n".join(lines) + "\n"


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
        f"Bar (one seed's means over its episodes): {BAR_TEXT}.",
        "",
        "| method | lock | " + " | ".join(HEADS[c] for c in CRITERIA) + " | seeds at bar |",
        "| --- | --- | " + " | ".join("---" for _ in CRITERIA) + " | --- |",
    ]
    per_seed_lines = ["", "## Every seed", "",
                      "| method | lock | seed | " + " | ".join(HEADS[c] for c in CRITERIA)
                      + " | bar |", "| --- | --- | --- | " + " | ".join("---" for _ in CRITERIA)
                      + " | --- |"]  # fmt: skip
    summary = ["", "## Cells at the bar", "",
               "Seed × lock cells whose means meet the bar, per method or arm; the hind-leg "
               "locks are the paper's unseen test locks.", "",
               "| method | cells at the bar | per seed | hind-leg locks | hind hips |",
               "| --- | --- | --- | --- | --- |"]  # fmt: skip
    for method, by_lock in data.items():
        met: dict[str, list[bool]] = {}  # lock -> the bar per seed
        for lock, crits in by_lock.items():
            cells = []
            for c in CRITERIA:
                mean, half = metrics.confidence_interval95(crits[c])
                cells.append(f"{mean:.{DECIMALS[c]}f} ± {half:.{DECIMALS[c]}f}")
            means = seed_means(crits)
            ok = met[lock] = [meets_bar(m) for m in means]
            cells.append(f"{sum(ok)}/{len(ok)}")
            lines.append(f"| {method} | {lock} | " + " | ".join(cells) + " |")
            for s, m in enumerate(means):
                vals = " | ".join(f"{m[c]:.{DECIMALS[c]}f}" for c in CRITERIA)
                per_seed_lines.append(
                    f"| {method} | {lock} | {s} | {vals} | {'met' if ok[s] else 'no'} |"
                )
        per_seed = np.sum(list(met.values()), axis=0)
        hind = [ok for lock, ok in met.items() if lock.startswith(("HL_", "HR_"))]
        hips = [ok for lock, ok in met.items() if lock in ("HL_hip", "HR_hip")]
        summary.append(
            f"| {method} | {_count(list(met.values()))} | {' '.join(map(str, per_seed))} | "
            f"{_count(hind)} | {_count(hips)} |"
        )
    return "\n".join(lines + summary + per_seed_lines) + "\n"


def _count(cells: list[list[bool]]) -> str:
    """``met/total`` of a list of per-lock, per-seed bar results; ``—`` when there are none."""
    total = sum(len(ok) for ok in cells)
    return f"{sum(sum(ok) for ok in cells)}/{total}" if total else "—"


def write_report(path: Path, text: str) -> None:
    """Write the markdown ``text`` to ``path`` (its folder made) and print it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    print(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("eval_dirs", nargs="+", type=parse_eval_dir, metavar="[NAME=]DIR",
                   help="faultquad.evaluate output folders; NAME= renames a folder's one "
                   "method")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    add_pool_argument(p, "treat the single-seed methods A, B, ... as trained seeds of ARM")
    p.add_argument(
        "--join",
        action="append",
        default=[],
        metavar="ARM=A,B,...",
        help="make the trained seeds of the methods A, B, ... those of one ARM",
    )
    p.add_argument(
        "--versus",
        action="append",
        default=[],
        metavar="BASE,ARM",
        help="add ARM − BASE per lock with a Welch 95 %% CI (after --pool/--join)",
    )
    p.add_argument(
        "--paired",
        action="append",
        default=[],
        metavar="BASE,ARM",
        help="add ARM − BASE per lock for the same trained seeds under two evaluations, with "
        "a paired t 95 %% CI, and the cells at the bar each meets (after --pool/--join)",
    )
    p.add_argument("--only", metavar="NAME,...", help="report only these methods or arms, "
                   "in this order (after pooling); default: every one loaded")  # fmt: skip
    args = p.parse_args(argv)
    data = load([d for d, _ in args.eval_dirs], [name for _, name in args.eval_dirs])
    for spec in args.pool:
        pool(data, *parse_pool(spec))
    for spec in args.join:
        join(data, *parse_pool(spec, "--join"))
    comparisons = [versus_markdown(data, *parse_versus(spec)) for spec in args.versus]
    comparisons += [versus_markdown(data, *parse_versus(spec, "--paired"), paired=True)
                    for spec in args.paired]  # fmt: skip
    if args.only is not None:
        select(data, args.only.split(","))
    write_report(args.out, markdown(data) + "".join(comparisons))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
