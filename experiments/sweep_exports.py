"""Sweep a landed GPU job's per-seed exports on this machine, as the job's GPU sweep would.

A job run with ``SWEEP=cpu`` (``reproduce.sh ab``: training and exports only, so that more
training iterations fit the device's 10 minutes) comes back with one export per trained seed,
``export_NAME``, ``export_NAME_seed1``, ... (and ``export_NAME_itSTEP...`` for ``EXPORT_AT``).
This evaluates them in one ``faultquad.evaluate`` call (one trained seed per export, the
paper's protocol, ``none`` + the 8 single locks, 32 episodes each by default) and writes the
sweep where the GPU's would be, so every reader of landed jobs (``read_arm.sh``,
``seed_table.py``, ``seed_training_vs_bar.py``) takes it as is:

    python experiments/sweep_exports.py results/ab_hindhip/jobs/ref_metarl_it1100_h200_0
    python experiments/sweep_exports.py results/ab_hindhip/jobs/ref_metarl_it1100_h200_0 --step 730

``JOB/eval/episodes.npz`` (``--step N``: ``JOB/eval_itN/``; ``--out DIR``: DIR, e.g. to set a
CPU sweep beside a job's GPU sweep) holds the method NAME (``NAME@N``)
with the exports as its trained seeds 0, 1, ... in order; the sweep's own files (one method
per export) are kept in its ``per_export/`` folder, and ``SWEPT_ON.md`` says where and how it
ran. On the 2-core CPU the sweep of 5 exports took 267-293 s; it reproduces the GPU sweep of the
same exports (``results/ab_hindhip/initstd15_h200/cpu_versus_gpu_sweep.md``: the same 40 of 45
cells at the bar, every per-seed mean within 0.02 m and 0.006 rad).
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import seed_table  # noqa: E402

LOCKS = "none,all8"
EPISODES = 32


def job_exports(job: Path, step: int | None) -> tuple[str, list[Path]]:
    """(method name, its exports by trained seed) of a landed job: ``export_NAME[_itN]`` is seed
    0, ``..._seed<k>`` seed k, contiguous from 0; SystemExit naming what is missing."""
    name = job.name
    stem = f"export_{name}" + (f"_it{step}" if step is not None else "")
    if not (job / stem).is_dir():
        found = sorted(p.name for p in job.glob("export_*") if p.is_dir())
        raise SystemExit(f"{job}: no {stem}/ (the job's exports: {', '.join(found) or 'none'})")
    seeds = {0: job / stem}
    pattern = re.compile(re.escape(stem) + r"_seed(\d+)")
    for p in job.iterdir():
        m = pattern.fullmatch(p.name)
        if m and p.is_dir():
            seeds[int(m.group(1))] = p
    if sorted(seeds) != list(range(len(seeds))):
        raise SystemExit(f"{job}: the exports of {stem} are not seeds 0..k: {sorted(seeds)}")
    return (name if step is None else f"{name}@{step}"), [seeds[k] for k in sorted(seeds)]


def pooled_episodes(per_export: Path, method: str, count: int) -> dict[str, np.ndarray]:
    """``episodes.npz`` arrays with the per-export methods ``s0..s<count-1>`` of ``per_export``
    pooled into the trained seeds of ``method``."""
    data = seed_table.load([per_export])
    names = [f"s{k}" for k in range(count)]
    if count == 1:
        data = {method: data[names[0]]}
    else:
        seed_table.pool(data, method, names)
    return {
        f"{method}/{lock}/{crit}": values
        for lock, crits in data[method].items()
        for crit, values in crits.items()
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("job", type=Path, help="a landed GPU job folder with its exports")
    p.add_argument("--step", type=int, default=None,
                   help="sweep the exports of checkpoint STEP (export_NAME_itSTEP...)")  # fmt: skip
    p.add_argument("--locks", default=LOCKS, help=f"fault spec list (default {LOCKS})")
    p.add_argument("--episodes", type=int, default=EPISODES, help="episodes per lock and seed")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="where to write (default JOB/eval; JOB/eval_itSTEP with --step)",
    )
    p.add_argument("--evaluate-flags", default="",
                   help="extra faultquad.evaluate flags (tests: a short episode)")  # fmt: skip
    given = list(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(given)
    if not args.job.is_dir():
        p.error(f"JOB {args.job} is not a directory")
    method, exports = job_exports(args.job, args.step)
    out = args.out or args.job / ("eval" if args.step is None else f"eval_it{args.step}")
    if out.exists():
        raise SystemExit(f"{out} exists: a job's sweep is written once (remove it to redo it)")
    import jax

    from faultquad import evaluate

    names = ",".join(f"s{k}" for k in range(len(exports)))
    per_export = out / "per_export"
    cmd = [*map(str, exports), "--names", names, "--locks", args.locks, "--seeds", "1"]
    cmd += ["--episodes", str(args.episodes), *args.evaluate_flags.split(), "--quiet"]
    start = time.monotonic()
    rc = evaluate.main([*cmd, "--out", str(per_export)])
    if rc != 0:
        raise SystemExit(f"faultquad.evaluate exited {rc}; {out} left as it stands")
    wall_s = time.monotonic() - start
    np.savez_compressed(out / "episodes.npz", **pooled_episodes(per_export, method, len(exports)))
    lines = [
        f"# The sweep of {method}, on this machine",
        "",
        f"{len(exports)} exports as the trained seeds 0-{len(exports) - 1} of `{method}` "
        f"(`episodes.npz`), each swept as one method (`per_export/`, methods {names}): locks "
        f"{args.locks}, {args.episodes} episodes per lock and seed, the paper's protocol.",
        "",
        f"- machine: {os.cpu_count()}-core CPU ({platform.machine()}), JAX backend "
        f"{jax.default_backend()} ({jax.devices()[0].device_kind}), sweep wall-clock "
        f"{wall_s:.0f} s",
        f"- command: `python experiments/sweep_exports.py {shlex.join(given)}`",
        "- exports: " + ", ".join(f"`{e.name}`" for e in exports),
    ]
    (out / "SWEPT_ON.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"swept {len(exports)} exports of {method} in {wall_s:.0f} s -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
