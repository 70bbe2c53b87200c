"""Wall-clock from the start of training (compilation included) to the first checkpoint that
meets the walking bar, per trained seed and for all seeds together.

    python -m faultquad.evaluate RUN --checkpoints all --locks none,train --seeds 5 \
        --episodes 32 --out EVAL
    python experiments/time_to_bar.py EVAL RUN/metrics.jsonl [--out FILE.md]

``EVAL`` holds one method ``NAME@STEP`` per checkpoint (``episodes.npz``); ``metrics.jsonl``
gives each step's ``wall_s`` (seconds since the start, compilation included). A checkpoint meets
the bar for a seed when that seed's means meet it on every lock of the sweep
(``seed_table.bar_met``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from faultquad.training import metrics_log

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seed_table import BAR_TEXT, bar_met, load  # noqa: E402


def checkpoint_table(eval_dir: Path) -> tuple[list[int], list[str], np.ndarray]:
    """(steps ascending, locks, at_bar (checkpoints, seeds, locks) bool) of a --checkpoints
    sweep."""
    data = load([eval_dir])
    by_step = {int(m.rsplit("@", 1)[1]): m for m in data if "@" in m}
    if not by_step:
        raise SystemExit(f"{eval_dir}: no NAME@STEP methods (evaluate with --checkpoints)")
    steps = sorted(by_step)
    locks = sorted(data[by_step[steps[0]]])
    at_bar = np.stack([bar_met(data[by_step[step]], locks).T for step in steps])
    return steps, locks, at_bar


def wall_at_steps(metrics_jsonl: Path) -> dict[int, float]:
    """``{step: wall_s}`` of a run's metrics records (``metrics.jsonl`` or ``.jsonl.gz``)."""
    return {
        int(rec["step"]): float(rec["wall_s"])
        for rec in metrics_log.read_metrics(metrics_jsonl)
        if "wall_s" in rec
    }


def markdown(steps: list[int], locks: list[str], at_bar: np.ndarray, wall: dict[int, float]) -> str:
    n_seeds = at_bar.shape[1]
    every_lock = at_bar.all(axis=2)  # (checkpoints, seeds)

    def first(mask: np.ndarray) -> str:
        hit = np.flatnonzero(mask)
        if not hit.size:
            return "not reached"
        step = steps[hit[0]]
        return f"iteration {step}, {wall[step]:.0f} s" if step in wall else f"iteration {step}"

    lines = [
        "# Time to the walking bar",
        "",
        f"Locks: {', '.join(locks)}; checkpoints: {', '.join(map(str, steps))}. Bar (one seed's "
        f"means over its episodes, on every lock): {BAR_TEXT}. Wall-clock from the start of "
        "training, compilation included.",
        "",
        "| seed | first checkpoint at the bar | locks at the bar per checkpoint |",
        "| --- | --- | --- |",
    ]
    for s in range(n_seeds):
        per = " ".join(f"{int(at_bar[i, s].sum())}" for i in range(len(steps)))
        lines.append(f"| {s} | {first(every_lock[:, s])} | {per} (of {len(locks)}) |")
    lines.append(f"| all {n_seeds} | {first(every_lock.all(axis=1))} | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("eval_dir", type=Path, help="a faultquad.evaluate --checkpoints output")
    ap.add_argument("metrics", type=Path, help="the run's metrics.jsonl (wall_s per step)")
    ap.add_argument("--out", type=Path, help="write the table here too")
    args = ap.parse_args(argv)
    steps, locks, at_bar = checkpoint_table(args.eval_dir)
    text = markdown(steps, locks, at_bar, wall_at_steps(args.metrics))
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
