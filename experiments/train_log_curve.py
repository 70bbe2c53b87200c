"""Learning curve (CSV + PNG) from the progress lines of a ``faultquad.train`` log.

For a job whose run directory did not come back (e.g. killed by the GPU job's time limit):

    python experiments/train_log_curve.py benchmarks/gpu_h100_ref_metarl_1seed/train.log.gz \
        --envs-per-iteration 20480 --every 25 --label "ref_metarl (1 seed, H100)" \
        --out benchmarks/gpu_h100_ref_metarl_1seed/learning_curve
"""

from __future__ import annotations

import argparse
import gzip
import re

import numpy as np

from faultquad.eval import figures

LINE = re.compile(
    r"step ([\d,]+)/.*?\| (?:sps|env steps/s) ([\d.]+)(k?) \| episode_return (\S+) \| "
    r"fall_rate (\S+)"
    r"(?: \| loss/critic (\S+) \| kl (\S+))? \| elapsed (\d+):(\d+):(\d+)"
)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("log", help="training log (plain or .gz)")
    p.add_argument("--envs-per-iteration", type=int, required=True, help="env steps/iteration")
    p.add_argument("--every", type=int, default=25, help="keep every N-th iteration (+ first 30)")
    p.add_argument("--label", default="training run")
    p.add_argument("--out", required=True, help="output path without extension")
    args = p.parse_args(argv)
    opener = gzip.open if args.log.endswith(".gz") else open
    rows = []
    with opener(args.log, "rt") as f:
        for line in f:
            m = LINE.match(line)
            if not m:
                continue
            it = int(m.group(1).replace(",", ""))
            if it % args.every and it > 30:
                continue
            sps = float(m.group(2)) * (1000 if m.group(3) else 1)
            elapsed = int(m.group(8)) * 3600 + int(m.group(9)) * 60 + int(m.group(10))
            rows.append(
                (it, elapsed, it * args.envs_per_iteration, f"{sps:.0f}", m.group(4), m.group(5),
                 m.group(6) or "", m.group(7) or "")
            )  # fmt: skip
    with open(args.out + ".csv", "w") as f:
        f.write("iteration,elapsed_s,env_steps,env_steps_per_s,episode_return,fall_rate,"
                "loss_critic,kl\n")  # fmt: skip
        for r in rows:
            f.write(",".join(str(x) for x in r) + "\n")
    x = np.array([r[2] for r in rows], float)
    y = np.array([float(r[4]) for r in rows])
    figures.plot_reward_curves(
        {args.label: [(x, y)]}, args.out + ".png", title=f"{args.label}: training episode return"
    )
    print(f"{len(rows)} rows -> {args.out}.csv, .png")


if __name__ == "__main__":
    main()
