"""Where two training runs of one config part: per iteration, how many logged metrics differ and
by how much (timings left out), so that a run repeated from one snapshot, seed and card shows
whether the program is deterministic there; and what each run's iterations cost (the
first record's wall-clock, compilation included, and the median ``iteration_s`` from
``--timing-from`` on), so that one config run under two XLA settings on one card shows the
setting's price.

    python experiments/run_divergence.py DIR/run_det_a DIR/run_det_b --out DIR/divergence.md

Each argument is a run directory (its ``metrics.jsonl`` or the stored ``metrics.jsonl.gz``) or a
metrics file. Where both runs have ``config.json``, they must agree in everything but ``name``:
two configs are not a repeat of one run.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from faultquad.training import metrics_log
from faultquad.training.config import flatten_dict

sys.path.insert(0, str(Path(__file__).resolve().parent))
import seed_table  # noqa: E402

# Logged keys that measure the clock, not the computation.
TIMING_KEYS = frozenset({"time", "wall_s", "iteration_s"})


def is_timing(key: str) -> bool:
    return key in TIMING_KEYS or key.endswith("_per_s")


def config_differences(a: Path, b: Path) -> list[str]:
    """The top-level and nested keys (dotted) whose values differ between two runs'
    ``config.json``, ``name`` left out; ``[]`` when either run has none."""
    files = [p / "config.json" for p in (a, b)]
    if not all(f.is_file() for f in files):
        return []
    fa, fb = (flatten_dict(json.loads(f.read_text())) for f in files)
    return sorted(k for k in set(fa) | set(fb) if k != "name" and fa.get(k) != fb.get(k))


def relative_difference(x: float, y: float) -> float:
    """|x − y| / max(|x|, |y|); 0 where both are 0, inf where exactly one is NaN."""
    if math.isnan(x) or math.isnan(y):
        return 0.0 if math.isnan(x) and math.isnan(y) else math.inf
    scale = max(abs(x), abs(y))
    return abs(x - y) / scale if scale > 0 else 0.0


def divergence(rows_a: Sequence[Mapping[str, Any]], rows_b: Sequence[Mapping[str, Any]]
               ) -> list[dict[str, Any]]:  # fmt: skip
    """Per iteration (the records both runs logged, in order): ``step``, ``differing`` (how many
    numeric, non-timing metrics differ), ``compared``, the largest relative difference
    ``max_rel`` and its ``key``, and each run's ``episode_return``."""
    out = []
    numeric = (int, float)
    for ra, rb in zip(rows_a, rows_b, strict=False):
        keys = [k for k in ra if k in rb and not is_timing(k)
                and isinstance(ra[k], numeric) and isinstance(rb[k], numeric)]  # fmt: skip
        rel = {k: relative_difference(float(ra[k]), float(rb[k])) for k in keys}
        worst = max(rel, key=rel.__getitem__) if rel and max(rel.values()) > 0 else "—"
        out.append({
            "step": ra.get("step"), "compared": len(keys),
            "differing": sum(v > 0 for v in rel.values()),
            "max_rel": rel.get(worst, 0.0), "key": worst,
            "return_a": ra.get("episode_return"), "return_b": rb.get("episode_return"),
        })  # fmt: skip
    return out


def timings(rows: Sequence[Mapping[str, Any]], timing_from: int) -> dict[str, float]:
    """One run's clock: ``first_wall_s`` (wall-clock at its first record: setup and
    compilation included), ``iteration_s`` (median over the records whose ``step`` is at least
    ``timing_from``; NaN where none is) and ``last_wall_s``."""
    late = [float(r["iteration_s"]) for r in rows
            if "iteration_s" in r and int(r.get("step", 0)) >= timing_from]  # fmt: skip
    median = statistics.median(late) if late else math.nan
    return {"first_wall_s": float(rows[0].get("wall_s", math.nan)), "iteration_s": median,
            "last_wall_s": float(rows[-1].get("wall_s", math.nan))}  # fmt: skip


def timing_markdown(clock_a: Mapping[str, float], clock_b: Mapping[str, float],
                    timing_from: int) -> list[str]:  # fmt: skip
    lines = ["", "## Timings", "",
             f"| | wall-clock at iteration 1 (s, compilation included) | median iteration_s from "
             f"iteration {timing_from} | wall-clock at the last iteration (s) |",
             "| --- | --- | --- | --- |"]  # fmt: skip
    for name, c in (("A", clock_a), ("B", clock_b)):
        lines.append(f"| {name} | {c['first_wall_s']:.1f} | {c['iteration_s']:.4f} | "
                     f"{c['last_wall_s']:.1f} |")  # fmt: skip
    ratio = clock_b["iteration_s"] / clock_a["iteration_s"]
    lines += ["", f"B / A per iteration: {ratio:.2f}×."]
    return lines


def markdown(rows: Sequence[Mapping[str, Any]], a: str, b: str,
             timing_lines: Sequence[str] = ()) -> str:  # fmt: skip
    first = next((r["step"] for r in rows if r["differing"]), None)
    verdict = ("identical in every logged metric (timings left out)" if first is None
               else f"first differ at iteration {first}")  # fmt: skip
    lines = [
        "# Two runs of one config, side by side",
        "",
        f"A: `{a}`; B: `{b}`. {len(rows)} iterations compared; the runs {verdict}. "
        "Relative difference |A − B| / max(|A|, |B|).",
        "",
        "| iteration | metrics differing | largest relative difference | in | return A | "
        "return B |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        ret = [f"{v:.7g}" if isinstance(v, (int, float)) else "—"
               for v in (r["return_a"], r["return_b"])]  # fmt: skip
        lines.append(f"| {r['step']} | {r['differing']}/{r['compared']} | {r['max_rel']:.1e} | "
                     f"{r['key']} | {ret[0]} | {ret[1]} |")  # fmt: skip
    return "\n".join([*lines, *timing_lines]) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("run_a", type=Path, help="run directory or metrics file")
    p.add_argument("run_b", type=Path, help="run directory or metrics file")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    p.add_argument("--timing-from", type=int, default=10,
                   help="first iteration of the median iteration_s (default 10: past the "
                        "random-action iterations of the GPU config)")  # fmt: skip
    args = p.parse_args(argv)
    if args.timing_from < 1:
        raise SystemExit(f"--timing-from: {args.timing_from}; must be an iteration >= 1")
    differ = config_differences(args.run_a, args.run_b)
    if differ:
        raise SystemExit(f"{args.run_a} and {args.run_b}: configs differ in {differ}; a repeat "
                         "of one run differs in its name only")  # fmt: skip
    rows_a, rows_b = (metrics_log.read_metrics(r) for r in (args.run_a, args.run_b))
    if not rows_a or not rows_b:
        raise SystemExit(f"{args.run_a if not rows_a else args.run_b}: no metric records")
    clocks = [timings(rows, args.timing_from) for rows in (rows_a, rows_b)]
    timing_lines = (timing_markdown(*clocks, args.timing_from)
                    if all(math.isfinite(c["iteration_s"]) for c in clocks) else [])  # fmt: skip
    seed_table.write_report(args.out, markdown(divergence(rows_a, rows_b), str(args.run_a),
                                               str(args.run_b), timing_lines))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
