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

STEP = re.compile(r"step ([\d,]+)\b")
ELAPSED = re.compile(r"(?:(\d+)d )?(\d+):(\d+):(\d+)")
SUFFIX = {"k": 1e3, "M": 1e6}  # the progress line's number format (metrics_log._fmt_num)


def number(token: str) -> str:
    """A progress line's number as the CSV writes it: as printed, or expanded where it has the
    k / M suffix of large values."""
    if token[-1:] in SUFFIX:
        return f"{float(token[:-1]) * SUFFIX[token[-1]]:.6g}"
    return token


def parse_line(line: str) -> dict[str, str] | None:
    """``{"iteration", "elapsed_s", key: value ...}`` of one progress line (``step N/... | ...
    | key value | ... | elapsed HH:MM:SS | eta ...``), values as :func:`number` writes them;
    None for any other line."""
    parts = line.rstrip("\n").split(" | ")
    m = STEP.match(parts[0])
    if not m:
        return None
    out = {"iteration": m.group(1).replace(",", "")}
    for part in parts[1:]:
        if part.startswith("elapsed "):
            t = ELAPSED.fullmatch(part.removeprefix("elapsed "))
            if t is None:
                return None
            d, h, mi, sec = (int(g or 0) for g in t.groups())
            out["elapsed_s"] = str(((d * 24 + h) * 60 + mi) * 60 + sec)
            continue
        key, _, value = part.rpartition(" ")
        if key and value:
            out[key] = number(value)
    return out if "elapsed_s" in out else None


COLUMNS = ("loss/critic", "kl")  # PEARL/SAC losses, empty for the other trainers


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
            rec = parse_line(line)
            if rec is None or "episode_return" not in rec:
                continue
            it = int(rec["iteration"])
            if it % args.every and it > 30:
                continue
            sps = float(rec.get("env steps/s", rec.get("sps", "nan")))
            rows.append(
                (it, rec["elapsed_s"], it * args.envs_per_iteration, f"{sps:.0f}",
                 rec["episode_return"], rec.get("fall_rate", ""),
                 *(rec.get(k, "") for k in COLUMNS))
            )  # fmt: skip
    if not rows:
        raise SystemExit(
            f"{args.log}: no progress line with an episode_return (expected the trainer's "
            "'step N/... | env steps/s ... | episode_return ... | elapsed HH:MM:SS' lines)"
        )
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
