"""What the reward pays a policy under each lock: the scored episodes of the paper's protocol
(as ``faultquad.evaluate`` runs them), with the env's weighted reward terms recorded.

Per source and lock: the fall rate, the steps before the episode ended, the reward per step
(over those steps), the return, the reward per step of the episodes that fell, and every
term with a nonzero weight per step. A per-step reward at or below 0 makes ending the episode
as good as walking on: the diagnosis of "falls are free" under a lock.

    python experiments/reward_by_lock.py /tmp/cpu_runs/m01_s1 /tmp/cpu_runs/x2m01_s1 \
        --names 80it,160it --out /tmp/reward_by_lock.md
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from faultquad.envs import env as fq_env
from faultquad.envs import faults
from faultquad.eval import metrics, sweep
from faultquad.eval.agents import EvaluationError
from faultquad.eval.sources import PolicySource, load_source


def reward_records(
    source: PolicySource, fault_set: faults.FaultSet, seeds: int, episodes: int, seed: int = 0
) -> dict[str, np.ndarray]:
    """The scored episodes' records with the reward terms, ``(L, S, E, ...)``: ``fallen``
    (T+1,), ``valid`` (T,) and ``reward/<term>`` (T,) (weighted, 0 after the episode ended);
    the sweep of ``faultquad.evaluate`` (same keys, seeds and protocol), compiled once per
    program."""
    result = sweep.evaluate_source(
        source, fault_set, seeds=seeds, episodes=episodes, seed=seed, record_reward=True
    )
    return {k: v for k, v in result.records.items() if k in ("fallen", "valid") or "/" in k}


def lock_rows(
    records: dict[str, np.ndarray], lock_names: tuple[str, ...], terms: list[str]
) -> list[dict[str, float]]:
    """One row per lock: ``falls``, ``steps``, ``per_step``, ``return``, ``per_step_fallen``
    (NaN without a fall) and each term of ``terms`` per step, pooled over seeds and episodes."""
    rows = []
    for i, lock in enumerate(lock_names):
        valid = records["valid"][i].astype(np.float64)  # (S, E, T)
        steps = valid.sum(-1)
        fell = metrics.fell(records["fallen"][i]) > 0
        per_term = {t: records[f"reward/{t}"][i].astype(np.float64) for t in terms}
        ret = sum(v.sum(-1) for v in per_term.values())
        per_step = ret / np.maximum(steps, 1)
        row = {
            "lock": lock,
            "falls": float(fell.mean()),
            "steps": float(steps.mean()),
            "per_step": float(ret.sum() / steps.sum()),
            "return": float(ret.mean()),
            "per_step_fallen": float(per_step[fell].mean()) if fell.any() else float("nan"),
        }
        row.update({t: float(v.sum() / steps.sum()) for t, v in per_term.items()})
        rows.append(row)
    return rows


def weighted_terms(env_config: fq_env.EnvConfig) -> list[str]:
    """The reward terms with a nonzero weight, in :data:`REWARD_TERMS` order."""
    return [t for t in fq_env.REWARD_TERMS if getattr(env_config.reward, t) != 0]


def _signed(x: float) -> str:
    return "—" if np.isnan(x) else f"{x:+.3f}"


def markdown(name: str, source: PolicySource, rows: list[dict[str, float]], seeds: int,
             episodes: int, terms: list[str]) -> list[str]:  # fmt: skip
    """One source's table."""
    head = ["lock", "falls", "steps", "reward/step", "return", "reward/step (fell)", *terms]
    lines = [
        f"## {name}",
        "",
        f"{source.num_trained_seeds} trained seed(s), {seeds} seed(s) x {episodes} episodes per "
        "lock; reward per step over the steps before the episode ended; terms weighted, per "
        "step.",
        "",
        "| " + " | ".join(head) + " |",
        "| " + " | ".join("---" for _ in head) + " |",
    ]
    for r in rows:
        cells = [r["lock"], f"{r['falls']:.2f}", f"{r['steps']:.0f}", f"{r['per_step']:+.3f}",
                 f"{r['return']:+.1f}", _signed(r["per_step_fallen"]),
                 *(f"{r[t]:+.3f}" for t in terms)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("sources", nargs="+", help="run directories, exports or 'reference'")
    p.add_argument("--names", default=None, help="comma-separated names, one per source")
    p.add_argument("--locks", default="none,all8", help="lock set (faultquad.evaluate's)")
    p.add_argument("--seeds", type=int, default=3, help="trained seeds (or rng streams)")
    p.add_argument("--episodes", type=int, default=8, help="episodes per seed and lock")
    p.add_argument("--out", type=Path, required=True, help="markdown file to write")
    args = p.parse_args(argv)
    names = args.names.split(",") if args.names else [Path(s).name for s in args.sources]
    if len(names) != len(args.sources):
        p.error(f"--names: {len(names)} names for {len(args.sources)} sources")
    if args.seeds < 1 or args.episodes < 1:
        p.error(f"--seeds and --episodes must be >= 1, got {args.seeds}, {args.episodes}")
    try:
        fault_set = faults.parse_fault_set(args.locks)
    except ValueError as e:
        p.error(f"--locks: {e}")
    loaded = []
    for spec in args.sources:  # every source loads before any rollout
        try:
            loaded.append(load_source(spec))
        except (EvaluationError, FileNotFoundError, ValueError) as e:
            p.error(f"source {spec}: {e}")
    lines = [f"# Reward per lock ({jax.devices()[0].device_kind})", ""]
    for name, source in zip(names, loaded, strict=True):
        t0 = time.time()
        terms = weighted_terms(source.env_config)
        records = reward_records(source, fault_set, args.seeds, args.episodes)
        n_seeds = records["valid"].shape[1]
        rows = lock_rows(records, tuple(fault_set.names), terms)
        lines += markdown(name, source, rows, n_seeds, args.episodes, terms)
        print(f"{name}: {time.time() - t0:.1f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
