"""Wall-clock of one training iteration per config variant, measured one after the other.

Each variant is a short ``python -m faultquad.train`` run (the common flags, then the variant's);
the table gives the mean and min of ``iteration_s`` over the iterations after ``--skip`` (the
warm-up's iterations take no gradient steps) and the ratio of the means to the first variant.

    python experiments/bench_iteration.py --iterations 30 --skip 10 \\
        --variant train="--train-locks train" --variant all8="--train-locks all8" \\
        --variant all8_mb4="--train-locks all8 --meta-batch 4" --out bench_iteration.md \\
        -- --config experiments/configs/gpu_ref_metarl.toml --method ref_sac --num-envs 2048
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from faultquad.training import metrics_log


def run_variant(common: list[str], flags: list[str], iterations: int, root: Path, name: str
                ) -> list[dict]:  # fmt: skip
    """The metrics records of one short training run."""
    cmd = [sys.executable, "-m", "faultquad.train", *common, *flags,
           "--iterations", str(iterations), "--run-root", str(root), "--name", name,
           "--no-tensorboard", "--quiet"]  # fmt: skip
    subprocess.run(cmd, check=True)
    return metrics_log.read_metrics(root / name)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--variant", action="append", required=True,
                   help='NAME="FLAGS": a variant (repeat; the first is the reference)')  # fmt: skip
    p.add_argument("--iterations", type=int, default=30, help="training iterations per variant")
    p.add_argument("--skip", type=int, default=10, help="first iterations left out of the mean")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    p.add_argument("common", nargs=argparse.REMAINDER, help="-- then flags every variant gets")
    args = p.parse_args(argv)
    if args.skip >= args.iterations:
        p.error(f"--skip {args.skip} must be below --iterations {args.iterations}")
    common = args.common[1:] if args.common[:1] == ["--"] else args.common
    variants = []
    for spec in args.variant:
        name, sep, flags = spec.partition("=")
        if not sep or not name:
            p.error(f'--variant {spec!r}: expected NAME="FLAGS"')
        variants.append((name, shlex.split(flags)))
    lines = [f"Common flags: `{' '.join(common)}`; {args.iterations} iterations per variant, "
             f"iterations {args.skip + 1}-{args.iterations} timed.", "",
             "| variant | flags | mean iteration (s) | min iteration (s) | ratio of means |",
             "| --- | --- | ---: | ---: | ---: |"]  # fmt: skip
    print("\n".join(lines), flush=True)
    ref = None
    with tempfile.TemporaryDirectory() as tmp:
        for name, flags in variants:
            recs = run_variant(common, flags, args.iterations, Path(tmp), name)
            times = np.array([r["iteration_s"] for r in recs if r["iteration"] > args.skip])
            ref = ref or float(times.mean())
            lines.append(f"| {name} | `{' '.join(flags)}` | {times.mean():.4f} | "
                         f"{times.min():.4f} | {times.mean() / ref:.2f} |")  # fmt: skip
            print(lines[-1], flush=True)
            if args.out:  # after every variant: a job cut short keeps what it measured
                args.out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
